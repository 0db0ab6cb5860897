"""Resolve a policy spec to a factory, without importing anything it does not name.

Specs:
* ``plugin:NAME`` -> entry point NAME in group ``evalharness.policies`` (built-ins included);
* ``package.module:attr`` -> an importable attribute;
* ``path/to/file.py:attr`` -> an attribute of a Python file that is not packaged. The file's
  directory is put first on ``sys.path`` (as ``python path/to/file.py`` does), so the file can
  import the modules next to it, at import time and later; worker processes do the same.

A plugin that fails to import is reported as broken with its error; it never breaks the CLI.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import inspect
import json
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any

from evalharness.errors import EvalHarnessError, did_you_mean

GROUP = "evalharness.policies"

PolicyFactory = Callable[..., Any]


@dataclass(frozen=True)
class PluginInfo:
    name: str
    target: str  # "module:attr"
    distribution: str  # the installed package that registers it
    status: str  # "ok" | "broken" | "unavailable"
    detail: str = ""  # the import error, or the install hint


def _entry_points() -> dict[str, Any]:
    return {ep.name: ep for ep in entry_points(group=GROUP)}


def list_plugins(check: bool = True) -> list[PluginInfo]:
    """Every registered policy plugin; with check=True each is imported to report its status."""
    infos = []
    for name, ep in sorted(_entry_points().items()):
        dist = ep.dist.name if ep.dist is not None else "?"
        status, detail = "ok", ""
        if check:
            try:
                factory = ep.load()
                hint = getattr(factory, "unavailable_reason", None)
                reason = hint() if callable(hint) else None
                if reason:
                    status, detail = "unavailable", reason
            except Exception as exc:  # a broken plugin is reported, never raised
                status, detail = "broken", f"{type(exc).__name__}: {exc}"
        infos.append(PluginInfo(name, ep.value, dist, status, detail))
    return infos


def _load_file_attr(path_text: str, attr: str) -> Any:
    path = Path(path_text)
    if not path.is_file():
        raise EvalHarnessError(f"policy file not found: {path_text}")
    digest = hashlib.sha1(str(path.resolve()).encode()).hexdigest()[:12]
    module_name = f"evalharness_user_policy_{digest}"
    spec = importlib.util.spec_from_file_location(module_name, path)
    if spec is None or spec.loader is None:
        raise EvalHarnessError(f"cannot import policy file {path_text}")
    module = importlib.util.module_from_spec(spec)
    sys.modules[module_name] = module
    directory = str(path.resolve().parent)
    if directory not in sys.path:
        sys.path.insert(0, directory)
    try:
        spec.loader.exec_module(module)
    except Exception as exc:
        raise EvalHarnessError(
            f"policy file {path_text} failed to import: {type(exc).__name__}: {exc}"
        ) from None
    return _get_attr(module, attr, path_text)


def _get_attr(module: Any, attr: str, where: str) -> Any:
    obj = module
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise EvalHarnessError(f"{where} has no attribute {attr!r}")
        obj = getattr(obj, part)
    return obj


def resolve_policy(spec: str) -> PolicyFactory:
    """Turn a policy spec into its factory. Raises EvalHarnessError with a one-line reason."""
    if spec.startswith("plugin:"):
        name = spec.removeprefix("plugin:")
        eps = _entry_points()
        if name not in eps:
            installed = ", ".join(sorted(eps)) or "none"
            raise EvalHarnessError(
                f"unknown policy plugin {name!r}{did_you_mean(name, eps)};"
                f" installed plugins: {installed}"
            )
        try:
            factory = eps[name].load()
        except Exception as exc:
            raise EvalHarnessError(
                f"policy plugin {name!r} ({eps[name].value}) is broken: {type(exc).__name__}: {exc}"
            ) from None
        hint = getattr(factory, "unavailable_reason", None)
        reason = hint() if callable(hint) else None
        if reason:
            raise EvalHarnessError(f"policy plugin {name!r} is unavailable: {reason}")
        return factory
    target, sep, attr = spec.rpartition(":")
    if not sep or not target or not attr:
        raise EvalHarnessError(
            f"bad policy spec {spec!r}: use plugin:NAME, package.module:attr or path/file.py:attr"
        )
    if target.endswith(".py") or "/" in target:
        factory = _load_file_attr(target, attr)
    else:
        try:
            module = importlib.import_module(target)
        except Exception as exc:
            raise EvalHarnessError(
                f"cannot import policy module {target!r}: {type(exc).__name__}: {exc}"
            ) from None
        factory = _get_attr(module, attr, target)
    if not callable(factory):
        raise EvalHarnessError(f"policy {spec!r} is not callable")
    return factory


def policy_modules(spec: str) -> list[str]:
    """The built-in module a policy spec names, for preloading into the worker forkserver.
    Only evalharness's own modules qualify: the forkserver survives an ImportError in a preload
    but not other exceptions, and a third-party plugin may raise anything at import (it is then
    imported by each worker, where a failure is reported properly). Never imports anything."""
    if not spec.startswith("plugin:"):
        return []
    ep = _entry_points().get(spec.removeprefix("plugin:"))
    module = ep.value.partition(":")[0] if ep is not None else ""
    return [module] if module.startswith("evalharness.") else []


def checkpoint_digest(path: str | None) -> str | None:
    """SHA-256 of a checkpoint file (or of every file under a checkpoint directory)."""
    if path is None:
        return None
    p = Path(path)
    if not p.exists():
        raise EvalHarnessError(f"checkpoint not found: {path}")
    digest = hashlib.sha256()
    files = [p] if p.is_file() else sorted(f for f in p.rglob("*") if f.is_file())
    for f in files:
        digest.update(str(f.relative_to(p) if p.is_dir() else f.name).encode())
        with open(f, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                digest.update(block)
    return "sha256:" + digest.hexdigest()


FRAMEWORKS = ("torch", "jax", "jaxlib", "scipy", "statsmodels")


def _file_sha256(path: Path) -> str:
    return "sha256:" + hashlib.sha256(path.read_bytes()).hexdigest()


def _distribution_of(module: str) -> tuple[str | None, str | None]:
    """The installed distribution that provides top-level package `module`, and its version."""
    from importlib.metadata import packages_distributions, version

    dists = packages_distributions().get(module.partition(".")[0], [])
    if not dists:
        return None, None
    return dists[0], version(dists[0])


def _sources_under(directory: Path) -> dict[str, Any]:
    """Digest of the Python modules imported from `directory` (the plugin file and the modules
    next to it it imported, or an editable package's modules): changing any of them changes
    the digest. Called after the policy was built."""
    files = {}
    for module in list(sys.modules.values()):
        origin = getattr(module, "__file__", None)
        if not origin or not origin.endswith(".py"):
            continue
        path = Path(origin).resolve()
        if directory in path.parents:
            files[path.relative_to(directory).as_posix()] = _file_sha256(path)
    blob = json.dumps(dict(sorted(files.items())), separators=(",", ":")).encode()
    return {"files": sorted(files), "sha256": "sha256:" + hashlib.sha256(blob).hexdigest()}


def _editable(dist: Any) -> bool:
    try:
        info = json.loads(dist.read_text("direct_url.json") or "{}")
    except (OSError, ValueError):
        return False
    return bool(info.get("dir_info", {}).get("editable"))


def code_identity(spec: str) -> dict[str, Any]:
    """What identifies the code behind a policy spec, recorded in the run info so that
    `--resume` refuses a changed policy: a ``path/file.py`` plugin's SHA-256; an entry-point
    plugin's distribution and version; a module's distribution and version (and its file's
    SHA-256 when it is not in an installed distribution); for a file plugin and an editable
    distribution also the digest of the modules imported from its directory (see
    `_sources_under`: call this after building the policy); plus the versions of the numerical
    frameworks that are installed (torch, jax, jaxlib, scipy, statsmodels). Never imports the
    policy."""
    from importlib.metadata import PackageNotFoundError, version

    identity: dict[str, Any] = {}
    if spec.startswith(("remote:", "openpi:")):
        return identity  # the server (or the openpi client) reports the identity
    if spec.startswith("plugin:"):
        ep = _entry_points().get(spec.removeprefix("plugin:"))
        if ep is not None:
            identity["entry_point"] = ep.value
            if ep.dist is not None:
                identity["distribution"] = ep.dist.name
                identity["version"] = ep.dist.version
                found = importlib.util.find_spec(ep.module)
                origin = getattr(found, "origin", None)
                own = ep.dist.name == "evalharness"  # built-ins: the harness version says it
                if _editable(ep.dist) and origin and not own:  # the version stays as code changes
                    identity["sources"] = _sources_under(Path(origin).resolve().parent)
    else:
        target = spec.rpartition(":")[0]
        if target.endswith(".py") or "/" in target:
            path = Path(target)
            identity["file"] = path.name
            identity["sha256"] = _file_sha256(path) if path.is_file() else None
            if path.is_file():
                identity["sources"] = _sources_under(path.resolve().parent)
        else:
            dist, ver = _distribution_of(target)
            identity.update(module=target, distribution=dist, version=ver)
            if dist is None or dist == "evalharness":
                found = importlib.util.find_spec(target)
                origin = getattr(found, "origin", None)
                if origin and Path(origin).is_file():
                    identity["sha256"] = _file_sha256(Path(origin))
    frameworks = {}
    for name in FRAMEWORKS:
        try:
            frameworks[name] = version(name)
        except PackageNotFoundError:
            continue
    identity["frameworks"] = frameworks
    return identity


def parse_policy_args(pairs: tuple[str, ...] | list[str]) -> dict[str, Any]:
    """Parse ``key=value`` strings; values are typed as TOML scalars (1, 0.5, true, "x", [1,2])
    and fall back to plain strings."""
    import tomllib

    args: dict[str, Any] = {}
    for pair in pairs:
        key, sep, raw = pair.partition("=")
        key = key.strip()
        if not sep or not key.isidentifier():
            raise EvalHarnessError(f"bad --policy-arg {pair!r}: expected key=value")
        try:
            value = tomllib.loads(f"v = {raw}")["v"]
        except tomllib.TOMLDecodeError:
            value = raw
        args[key] = value
    return args


def close_quietly(policy: Any) -> None:
    """Call the policy's optional close(); a failure there never masks an earlier error."""
    close = getattr(policy, "close", None)
    if callable(close):
        try:
            close()
        except Exception:
            pass


def policy_identity(
    spec: str, checkpoint: str | None, args: Mapping[str, Any] | None
) -> dict[str, Any]:
    """What identifies a local policy in run files: spec, args, checkpoint (path and content
    digest) and code identity (a LeRobot policy: its directory, and the versions of LeRobot
    and torch in the runtime that serves it)."""
    if spec.startswith("lerobot:"):
        from evalharness.policies.lerobot import lerobot_versions
        from evalharness.policies.lerobot_dir import parse_lerobot

        directory = str(parse_lerobot(spec))
        return {
            "spec": spec,
            "args": {},
            "checkpoint": directory,
            "checkpoint_digest": checkpoint_digest(directory),
            "code": {"lerobot": lerobot_versions()},
        }
    return {
        "spec": spec,
        "args": dict(args or {}),
        "checkpoint": checkpoint,
        "checkpoint_digest": checkpoint_digest(checkpoint),
        "code": code_identity(spec),
    }


def build_policy(
    spec: str,
    checkpoint: str | None = None,
    args: Mapping[str, Any] | None = None,
    token: str | None = None,
    connect_wait: float | None = None,
    reply_timeout: float | None = None,
) -> Any:
    """Resolve and construct a policy: ``factory(checkpoint, **args)``; for ``remote:HOST:PORT``
    a `RemotePolicy` connected with `token` (default: $EVALHARNESS_TOKEN), waiting up to
    `connect_wait` seconds for a server that is still starting, and up to `reply_timeout`
    seconds for each reply (default `service.client.REPLY_TIMEOUT`)."""
    if spec.startswith("remote:"):
        if checkpoint is not None or args:
            raise EvalHarnessError(
                "a remote policy's checkpoint and arguments are the server's: pass them to"
                " `evalharness serve`, not to the client"
            )
        from evalharness.service.client import REPLY_TIMEOUT, RemotePolicy

        return RemotePolicy(spec, token, connect_wait, reply_timeout or REPLY_TIMEOUT)
    if spec.startswith("lerobot:"):
        if checkpoint is not None or args:
            raise EvalHarnessError(
                "a LeRobot policy is its directory (lerobot:DIR): it takes no --checkpoint and"
                " no --policy-arg"
            )
        from evalharness.policies.lerobot import LeRobotPolicy

        return LeRobotPolicy(spec)
    if spec.startswith("openpi:"):
        from evalharness.policies.openpi import OpenPIPolicy

        if checkpoint is not None:
            raise EvalHarnessError(
                "an openpi policy's checkpoint is its server's (serve_policy.py); --checkpoint"
                " does not reach it"
            )
        try:
            return OpenPIPolicy(spec, reply_timeout=reply_timeout, **dict(args or {}))
        except TypeError as exc:
            raise EvalHarnessError(
                f"openpi policy arguments: {exc} (it takes preset=NAME, replan_steps=N and"
                " max_steps=N)"
            ) from None
    factory = resolve_policy(spec)
    kwargs = dict(args or {})
    try:
        inspect.signature(factory).bind(checkpoint, **kwargs)
    except TypeError as exc:
        raise EvalHarnessError(f"policy {spec!r} rejected its arguments: {exc}") from None
    except ValueError:  # no signature available (builtins): let the call decide
        pass
    try:
        return factory(checkpoint, **kwargs)
    except EvalHarnessError:
        raise
    except Exception as exc:  # the plugin's own failure: a one-line error, not a crash of ours
        raise EvalHarnessError(
            f"policy {spec!r} failed to build: {type(exc).__name__}: {exc}"
        ) from None
