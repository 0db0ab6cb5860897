"""The suite contract and the registry of adapters.

A suite adapter knows one benchmark: its tasks, how to build an env for a task, how to reset that
env to a trial's scene deterministically, and how to read success, stage flags and metrics.

Determinism rule (tested for every built-in adapter): ``TaskEnv.reset(trial)`` must put the
simulator in a state that depends only on the trial (its key and seeds), never on what the same
env object did before. Adapters are imported lazily: `evalharness --help` never imports a
simulator.
"""

from __future__ import annotations

import functools
import importlib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple, Protocol

import numpy as np

from evalharness.errors import EvalHarnessError, did_you_mean
from evalharness.scenarios import Scenario, Trial


class StepResult(NamedTuple):
    """What the harness reads after every env step (a NamedTuple: cheap on the hot path).

    stages: flags reached at this step (e.g. {"grasped": True}); the rollout keeps, per flag,
        whether it was ever reached during the trial.
    """

    obs: Any
    success: bool
    stages: Mapping[str, bool]


class TaskEnv(Protocol):
    """One task's env, reused across the trials a worker runs.

    Optional, for `evalharness replay`: ``mujoco() -> (MjModel, MjData)`` (camera frames and
    simulation time), ``poses(obs) -> {name: (xyz, quaternion xyzw)}`` (frame transforms) and
    ``flip_cameras`` (True: camera images are upside down as MuJoCo renders them)."""

    instruction: str
    action_low: np.ndarray
    action_high: np.ndarray
    stage_names: tuple[str, ...]  # stage flags this task reports, in protocol order

    def reset(self, trial: Trial) -> Any:
        """Reset fully to the trial's scene; return the first observation."""
        ...

    def step(self, action: np.ndarray) -> StepResult: ...

    def metrics(self) -> dict[str, float]:
        """Numeric values describing the state at the end of the trial (recorded per trial)."""
        ...

    def close(self) -> None: ...


class Suite(Protocol):
    """A benchmark adapter."""

    adapter: str

    def available_tasks(self) -> list[str]: ...

    def make_env(self, task: str, options: Mapping[str, Any]) -> TaskEnv: ...

    def versions(self) -> dict[str, str]:
        """Versions of the simulator packages, recorded in run files."""
        ...


@dataclass(frozen=True)
class AdapterInfo:
    name: str
    target: str
    requires: str  # what to install
    summary: str
    requires_module: str  # the module whose presence makes the adapter available
    runtime: str | None = None  # runs in this runtime's interpreter (evalharness.runtime)


ADAPTERS: dict[str, AdapterInfo] = {
    "metaworld": AdapterInfo(
        "metaworld",
        "evalharness.suites.metaworld:MetaWorldSuite",
        "pip install 'evalharness[metaworld]'",
        "Meta-World v3 (Sawyer, MuJoCo)",
        "metaworld",
    ),
    "robosuite": AdapterInfo(
        "robosuite",
        "evalharness.suites.robosuite:RobosuiteSuite",
        "pip install 'evalharness[robosuite]'",
        "robosuite 1.5 (Panda; Lift, Stack, PickPlaceCan, NutAssemblySquare, Door)",
        "robosuite",
    ),
    "robocasa": AdapterInfo(
        "robocasa",
        "evalharness.suites.robocasa:RoboCasaSuite",
        "robocasa is not on PyPI: git clone https://github.com/robocasa/robocasa && "
        "pip install -e robocasa && "
        "python robocasa/robocasa/scripts/download_kitchen_assets.py"
        " (RoboCasa 1.x also needs robosuite from its master branch)",
        "RoboCasa kitchens on robosuite (needs ~10 GB of assets)",
        "robocasa",
    ),
    "libero": AdapterInfo(
        "libero",
        "evalharness.suites.libero:LiberoSuite",
        "evalharness runtime install libero",
        "LIBERO (Spatial, Object, Goal, 10, 90) on robosuite 1.4, in its own runtime",
        "libero",
        runtime="libero",
    ),
    "manual": AdapterInfo(
        "manual",
        "evalharness.suites.manual:ManualSuite",
        "nothing (part of evalharness)",
        "real-robot trials recorded by an operator (`evalharness record`)",
        "evalharness",
    ),
}


@dataclass(frozen=True)
class ResolvedSuite:
    """What one suite adapter is, asked of the registry once per run (`resolve`) and handed
    from the command line to the runner: its registry entry, the runtime its
    workers need, the modules worth preloading, the option names it accepts, and what it
    implies for the policy (a runtime's workers reach the policy through the service). The
    executors get its name and modules; each worker process builds the adapter itself."""

    info: AdapterInfo

    @property
    def name(self) -> str:
        return self.info.name

    @property
    def runtime(self) -> str | None:
        """The runtime its workers run in (None: this interpreter)."""
        return self.info.runtime

    @property
    def implies_service(self) -> bool:
        """Its workers run in another interpreter: the policy stays here, served to them."""
        return self.info.runtime is not None

    @property
    def modules(self) -> list[str]:
        """Modules worth importing once before workers fork (the adapter and its simulator)."""
        if self.info.runtime is not None:
            return []
        return [self.info.target.partition(":")[0], self.info.requires_module]

    @functools.cached_property
    def options(self) -> frozenset[str]:
        """The option names it accepts (its module's ``OPTIONS``), read without importing the
        simulator."""
        module = importlib.import_module(self.info.target.partition(":")[0])
        names: Iterable[str] = module.OPTIONS
        return frozenset(names)

    def load(self) -> Suite:
        """Import and construct the adapter. Raises EvalHarnessError with an install hint."""
        module_name, _, attr = self.info.target.partition(":")
        try:
            module = importlib.import_module(module_name)
            suite: Suite = getattr(module, attr)()
        except ModuleNotFoundError as exc:
            raise EvalHarnessError(
                f"suite adapter {self.name!r} needs {exc.name!r}, which is not installed:"
                f" {self.info.requires}"
            ) from None
        return suite

    def check_options(self, scenario: Scenario) -> None:
        """Refuse option names this adapter does not know, before any trial runs, with a
        did-you-mean hint (the `[options]` table and every task's `options`)."""
        allowed = self.options
        tables = [("[options]", scenario.options)]
        tables += [(f"tasks[{t.index}] ({t.name}).options", t.options) for t in scenario.tasks]
        for where, table in tables:
            for key in table:
                if key not in allowed:
                    raise EvalHarnessError(
                        f"{scenario.source_name}: {where}: unknown {scenario.adapter} option"
                        f" {key!r}{did_you_mean(key, allowed)}; options are:"
                        f" {', '.join(sorted(allowed))}"
                    )
        module = importlib.import_module(self.info.target.partition(":")[0])
        check_values = getattr(module, "check_option_values", None)  # optional, per adapter
        if callable(check_values):
            for task in scenario.tasks:
                try:
                    check_values({**scenario.options, **task.options})
                except EvalHarnessError as exc:
                    raise EvalHarnessError(f"{scenario.source_name}: {exc}") from None


def resolve(name: str) -> ResolvedSuite:
    """The registry's entry for adapter `name`; EvalHarnessError for an unknown one."""
    info = ADAPTERS.get(name)
    if info is None:
        raise EvalHarnessError(
            f"unknown suite adapter {name!r}{did_you_mean(name, ADAPTERS)};"
            f" adapters: {', '.join(ADAPTERS)}"
        )
    return ResolvedSuite(info)


def adapter_runtime(name: str) -> str | None:
    """The runtime an adapter's workers run in (None: this interpreter, or unknown)."""
    info = ADAPTERS.get(name)
    return None if info is None else info.runtime


def load_adapter(name: str) -> Suite:
    """Import and construct a suite adapter. Raises EvalHarnessError with an install hint."""
    return resolve(name).load()


def check_tasks(suite: Suite, tasks: list[str], suite_name: str) -> None:
    """Refuse tasks the adapter does not know, with a did-you-mean hint."""
    known = suite.available_tasks()
    for task in tasks:
        if task not in known:
            raise EvalHarnessError(
                f"suite {suite_name!r}: adapter {suite.adapter!r} has no task {task!r}"
                f"{did_you_mean(task, known)}"
            )


def package_version(dist: str) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(dist)
    except PackageNotFoundError:
        return "not installed"
