"""Runtimes: separate Python environments for suites whose packages conflict with ours.

LIBERO needs robosuite 1.4 while the robosuite suite needs 1.5, so LIBERO's trials run in worker
processes of another interpreter (a simulator runtime; LeRobot's, `runtime.lerobot`, is a policy
runtime: the policy service runs there): a venv that ``evalharness runtime install libero`` creates,
with pinned packages. Only the workers run there (the simulator, and our own worker code loaded
from this package's directory, so both sides run the same evalharness); the CLI, the policy
(served to the workers by the policy service), the run file and the statistics stay in the main
environment.

Where: ``$EVALHARNESS_RUNTIMES/<name>``, by default ``<sys.prefix>/evalharness-runtimes/<name>``
(inside the main venv: removing the venv removes its runtimes).

The mechanism (create, pin, mark, find) is `runtime.base`; each recipe is a module of its own
(`runtime.libero`) registered in `RUNTIMES`.
"""

from __future__ import annotations

from collections.abc import Callable

from evalharness.errors import EvalHarnessError, did_you_mean
from evalharness.runtime import lerobot, libero
from evalharness.runtime.base import MARKER, Runtime, RuntimeSpec, runtimes_root
from evalharness.runtime.base import install as install_runtime

RUNTIMES: dict[str, RuntimeSpec] = {"libero": libero.RECIPE, "lerobot": lerobot.RECIPE}

__all__ = ["MARKER", "RUNTIMES", "Runtime", "RuntimeSpec", "get_runtime", "install"]


def get_runtime(name: str) -> Runtime:
    if name not in RUNTIMES:
        raise EvalHarnessError(
            f"unknown runtime {name!r}{did_you_mean(name, RUNTIMES)};"
            f" runtimes: {', '.join(RUNTIMES)}"
        )
    return Runtime(RUNTIMES[name], runtimes_root() / name)


def install(name: str, force: bool = False, say: Callable[[str], None] = print) -> Runtime:
    """Create (or complete) runtime `name` and install its pinned packages."""
    return install_runtime(get_runtime(name), force, say)
