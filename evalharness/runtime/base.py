"""The runtime mechanism: where runtimes live, how one is created, pinned, marked and found.

A runtime is a venv of its own, made from a recipe (`RuntimeSpec`: packages, environment, setup)
that knows nothing of the mechanism's callers; `evalharness.runtime` registers the recipes
(LIBERO's specifics are in `runtime.libero`).

Where: ``$EVALHARNESS_RUNTIMES/<name>``, by default ``<sys.prefix>/evalharness-runtimes/<name>``
(inside the main venv: removing the venv removes its runtimes).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from evalharness.errors import EvalHarnessError

MARKER = "evalharness-runtime.json"


@dataclass(frozen=True)
class RuntimeSpec:
    """A runtime's recipe: what to install, and what its workers need besides."""

    name: str
    summary: str
    requirements: tuple[str, ...]  # installed with their dependencies
    no_deps: tuple[str, ...]  # installed without them (their declared ones are training extras)
    size: str  # roughly, on disk
    versions: tuple[str, ...] = ()  # distributions whose versions run files record
    # what `install` says it fetches and how long that takes here (measured, clean machine)
    fetches: str = ""
    # the environment variables its workers need (given the runtime), e.g. a config location
    environ: Callable[[Runtime], dict[str, str]] = lambda runtime: {}
    # run after the packages are installed; returns what the marker records (e.g. provenance)
    setup: Callable[[Runtime], dict[str, Any] | None] = lambda runtime: None
    # what `install` prints of the setup's result
    describe: Callable[[dict[str, Any]], str] | None = None


def runtimes_root() -> Path:
    env = os.environ.get("EVALHARNESS_RUNTIMES")
    return Path(env) if env else Path(sys.prefix) / "evalharness-runtimes"


class Runtime:
    def __init__(self, spec: RuntimeSpec, path: Path) -> None:
        self.spec, self.path = spec, path

    @property
    def python(self) -> Path:
        return self.path / "bin" / "python"

    @property
    def site_packages(self) -> Path:
        return (
            self.path
            / "lib"
            / f"python{sys.version_info.major}.{sys.version_info.minor}"
            / ("site-packages")
        )

    def marker(self) -> dict[str, Any] | None:
        try:
            return dict(json.loads((self.path / MARKER).read_text()))
        except (OSError, ValueError):
            return None

    def status(self) -> str:
        """'installed', 'missing', or 'outdated' (installed from another package list)."""
        marker = self.marker()
        if marker is None or not self.python.exists():
            return "missing"
        if marker.get("packages") != self.packages():
            return "outdated"
        return "installed"

    def packages(self) -> list[str]:
        return [*self.spec.requirements, *self.spec.no_deps]

    def require(self, why: str) -> Runtime:
        """This runtime, or EvalHarnessError saying how to install it."""
        status = self.status()
        if status != "installed":
            state = "is not installed" if status == "missing" else "is from another version"
            raise EvalHarnessError(
                f"{why} runs in its own Python environment ({self.spec.summary}), which"
                f" {state} at {self.path}: run `evalharness runtime install {self.spec.name}`"
                f" (~{self.spec.size}, from the package index)"
            )
        return self

    def environ(self) -> dict[str, str]:
        """The environment of a worker process in this runtime."""
        env = {
            k: v
            for k, v in os.environ.items()
            if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")
        }
        env.update(self.spec.environ(self))
        env.setdefault("MUJOCO_GL", "egl")
        env["PYTHONNOUSERSITE"] = "1"
        return env

    def versions(self) -> dict[str, str]:
        """Versions of the runtime's simulator packages (read from its metadata)."""
        from importlib.metadata import distributions

        found = {
            d.metadata["Name"].lower().replace("_", "-"): d.version
            for d in distributions(path=[str(self.site_packages)])
        }
        out = {name: found.get(name, "not installed") for name in sorted(self.spec.versions)}
        out["numpy (runtime)"] = found.get("numpy", "not installed")
        out["python (runtime)"] = str((self.marker() or {}).get("python", "?"))
        return out


def _pip(runtime: Runtime, args: list[str]) -> None:
    cmd = [str(runtime.python), "-m", "pip", "install", "--disable-pip-version-check", *args]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        lines = [
            line
            for line in (proc.stderr or proc.stdout).strip().splitlines()
            if line.strip() and not line.startswith("WARNING: Location")
        ]
        tail = lines[-1] if lines else f"exit code {proc.returncode}"
        raise EvalHarnessError(f"installing the {runtime.spec.name} runtime failed: {tail}")


def install(runtime: Runtime, force: bool = False, say: Callable[[str], None] = print) -> Runtime:
    """Create (or complete) the runtime's venv, install its pinned packages, run its recipe's
    setup, and mark it installed."""
    import time

    name = runtime.spec.name
    if runtime.status() == "installed" and not force:
        say(f"runtime {name} is installed at {runtime.path}")
        return runtime
    started = time.monotonic()
    if runtime.spec.fetches:
        say(f"runtime {name}: {runtime.spec.fetches}")

    def step(text: str) -> None:
        say(f"[{time.monotonic() - started:5.0f} s] {text}")

    if not runtime.python.exists():
        step(f"creating {runtime.path}")
        runtime.path.parent.mkdir(parents=True, exist_ok=True)
        proc = subprocess.run(
            [sys.executable, "-m", "venv", str(runtime.path)], capture_output=True, text=True
        )
        if proc.returncode != 0:
            raise EvalHarnessError(f"cannot create a venv at {runtime.path}: {proc.stderr.strip()}")
    (runtime.path / MARKER).unlink(missing_ok=True)
    wanted = runtime.spec.requirements
    step(f"installing {len(wanted)} packages and their dependencies: {', '.join(wanted)}")
    _pip(runtime, ["-q", *runtime.spec.requirements])
    if runtime.spec.no_deps:
        step(f"installing {', '.join(runtime.spec.no_deps)} (without their dependencies)")
        _pip(runtime, ["-q", "--no-deps", *runtime.spec.no_deps])
    step("setting up")
    provenance = runtime.spec.setup(runtime)
    if provenance is not None and runtime.spec.describe is not None:
        say(runtime.spec.describe(provenance))
    marker = {
        "name": name,
        "packages": runtime.packages(),
        "python": ".".join(map(str, sys.version_info[:3])),
        "provenance": provenance,
    }
    (runtime.path / MARKER).write_text(json.dumps(marker, indent=1) + "\n")
    say(f"runtime {name} is installed at {runtime.path} ({time.monotonic() - started:.0f} s)")
    return runtime


# `evalharness ...` in a runtime's interpreter, from this package's own directory (both sides
# run the same evalharness; the runtime holds only its dependencies)
CLI_BOOT = """\
import importlib.util, sys
package = sys.argv.pop(1)
spec = importlib.util.spec_from_file_location(
    "evalharness", package + "/__init__.py", submodule_search_locations=[package]
)
module = importlib.util.module_from_spec(spec)
sys.modules["evalharness"] = module
spec.loader.exec_module(module)
sys.argv[0] = "evalharness"
from evalharness.cli import main
main()
"""


def _package_dir() -> str:
    import evalharness

    return str(Path(evalharness.__file__).resolve().parent)


def cli_command(runtime: Runtime, args: list[str]) -> list[str]:
    """The command line of `evalharness ARGS` run by the runtime's interpreter."""
    return [str(runtime.python), "-I", "-c", CLI_BOOT, _package_dir(), *args]


MODULE_BOOT = CLI_BOOT.replace(
    'sys.argv[0] = "evalharness"\nfrom evalharness.cli import main\nmain()\n',
    'module, _, function = sys.argv.pop(1).partition(":")\n'
    "getattr(importlib.import_module(module), function)(sys.argv[1:])\n",
)


def module_command(runtime: Runtime, entry: str, args: list[str]) -> list[str]:
    """The command line of `module:function(args)` in the runtime's interpreter (this package
    loaded from its own directory, as `cli_command`)."""
    return [str(runtime.python), "-I", "-c", MODULE_BOOT, _package_dir(), entry, *args]
