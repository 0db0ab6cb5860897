"""Scenario files: what a run evaluates, read and validated at the edge.

A scenario file (TOML) names a suite, its adapter, the master seed, the number of episodes per
task and trials per episode, the horizon, and the task list with per-task settings::

    name = "metaworld-mt10"        # the suite name recorded in run files and trial keys
    adapter = "metaworld"          # which Suite adapter runs it (see `evalharness suites`)
    description = "..."
    seed = 42                      # master seed: every trial seed derives from it and the key
    episodes = 5                   # scenes per task
    trials = 3                     # repeats of each scene, each with its own noise stream
    horizon = 500                  # max env steps per trial
    [options]                      # adapter options (cameras, controller, ...)
    [[tasks]]
    name = "reach-v3"              # may override episodes, trials, horizon, options

Unknown keys are errors, never ignored. `Scenario.manifest_digest` identifies the exact trial
set (after command-line overrides); two runs are comparable trial for trial only if their digests
agree.
"""

from __future__ import annotations

import hashlib
import json
import tomllib
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any

from evalharness.errors import EvalHarnessError, did_you_mean
from evalharness.seeding import TrialSeeds, trial_seeds

_TOP_KEYS = {
    "name",
    "adapter",
    "description",
    "seed",
    "episodes",
    "trials",
    "horizon",
    "options",
    "tasks",
}
_TASK_KEYS = {"name", "episodes", "trials", "horizon", "options", "instruction"}
_REQUIRED = ("name", "adapter", "seed", "episodes", "trials", "horizon", "tasks")


@dataclass(frozen=True, slots=True, order=True)
class TrialKey:
    """Identity of a trial. Two runs of the same scenario are paired on it."""

    suite: str
    task: str
    episode: int
    trial: int

    def __str__(self) -> str:
        return f"{self.suite}/{self.task}/{self.episode}/{self.trial}"


def key_string(key: TrialKey, repeat: int = 0) -> str:
    """The key used in run files and pairing: 'suite/task/episode/trial' (+ '#repeat' if > 0)."""
    return str(key) if not repeat else f"{key}#{repeat}"


@dataclass(frozen=True, slots=True)
class Trial:
    """One planned trial: its key, seeds and settings. Everything a worker needs to run it."""

    key: TrialKey
    seeds: TrialSeeds
    horizon: int
    task_index: int  # position of the task in the scenario file (stable under --tasks)
    options: Mapping[str, Any] = field(default_factory=dict)
    instruction: str | None = None
    repeat: int = 0


@dataclass(frozen=True, slots=True)
class TaskSpec:
    name: str
    episodes: int
    trials: int
    horizon: int
    index: int
    options: Mapping[str, Any] = field(default_factory=dict)
    instruction: str | None = None


@dataclass(frozen=True, slots=True)
class Scenario:
    """A validated scenario: the full trial plan of a run."""

    name: str
    adapter: str
    seed: int
    tasks: tuple[TaskSpec, ...]
    description: str = ""
    options: Mapping[str, Any] = field(default_factory=dict)
    source_text: str = ""
    source_name: str = ""
    overrides: Mapping[str, Any] = field(default_factory=dict)

    @property
    def task_names(self) -> list[str]:
        return [t.name for t in self.tasks]

    @property
    def n_trials(self) -> int:
        return sum(t.episodes * t.trials for t in self.tasks)

    def trials(self, repeat: int = 0) -> list[Trial]:
        """Every planned trial, in file order (task, episode, trial)."""
        return list(self._iter_trials(repeat))

    def _iter_trials(self, repeat: int) -> Iterator[Trial]:
        for spec in self.tasks:
            for episode in range(spec.episodes):
                for trial in range(spec.trials):
                    yield Trial(
                        key=TrialKey(self.name, spec.name, episode, trial),
                        seeds=trial_seeds(self.seed, spec.name, episode, trial, repeat),
                        horizon=spec.horizon,
                        task_index=spec.index,
                        options={**self.options, **spec.options},
                        instruction=spec.instruction,
                        repeat=repeat,
                    )

    def manifest(self) -> dict[str, Any]:
        """The canonical description of the trial set (what the digest hashes)."""
        return {
            "suite": self.name,
            "adapter": self.adapter,
            "seed": self.seed,
            "options": dict(self.options),
            "tasks": [
                {
                    "name": t.name,
                    "episodes": t.episodes,
                    "trials": t.trials,
                    "horizon": t.horizon,
                    "options": dict(t.options),
                }
                for t in self.tasks
            ],
        }

    @property
    def manifest_digest(self) -> str:
        return manifest_digest(self.manifest())

    @property
    def file_digest(self) -> str:
        """Digest of the scenario file's text, before command-line overrides."""
        return "sha256:" + hashlib.sha256(self.source_text.encode()).hexdigest()

    def narrow(
        self,
        tasks: Sequence[str] | None = None,
        episodes: int | None = None,
        trials: int | None = None,
        seed: int | None = None,
    ) -> Scenario:
        """Apply command-line overrides; the result records them in `overrides`."""
        overrides: dict[str, Any] = dict(self.overrides)
        specs = list(self.tasks)
        if tasks:
            known = {t.name: t for t in specs}
            for name in tasks:
                if name not in known:
                    raise EvalHarnessError(
                        f"unknown task {name!r} in suite {self.name!r}{did_you_mean(name, known)};"
                        f" tasks are: {', '.join(known)}"
                    )
            specs = [known[name] for name in dict.fromkeys(tasks)]
            overrides["tasks"] = [s.name for s in specs]
        for label, value in (("episodes", episodes), ("trials", trials)):
            if value is not None:
                _check_int(label, value, minimum=1)
                specs = [
                    replace(s, episodes=value) if label == "episodes" else replace(s, trials=value)
                    for s in specs
                ]
                overrides[label] = value
        new_seed = self.seed
        if seed is not None:
            _check_int("seed", seed, minimum=0)
            new_seed = seed
            overrides["seed"] = seed
        return replace(self, tasks=tuple(specs), seed=new_seed, overrides=overrides)


def manifest_digest(manifest: Mapping[str, Any]) -> str:
    """SHA-256 of the canonical JSON of a trial manifest (`Scenario.manifest()`)."""
    blob = json.dumps(manifest, sort_keys=True, separators=(",", ":"), default=str)
    return "sha256:" + hashlib.sha256(blob.encode()).hexdigest()


def _check_int(label: str, value: Any, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise EvalHarnessError(f"{label} must be an integer, got {value!r}")
    if value < minimum:
        raise EvalHarnessError(f"{label} must be >= {minimum}, got {value}")
    return value


def _check_keys(where: str, table: Mapping[str, Any], allowed: set[str]) -> None:
    for key in table:
        if key not in allowed:
            raise EvalHarnessError(
                f"{where}: unknown key {key!r}{did_you_mean(key, allowed)};"
                f" allowed keys are: {', '.join(sorted(allowed))}"
            )


def _check_table(where: str, value: Any) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise EvalHarnessError(f"{where} must be a table, got {value!r}")
    return value


def parse_scenario(text: str, source_name: str = "<string>") -> Scenario:
    """Parse and validate scenario TOML text. Raises EvalHarnessError with a one-line reason."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise EvalHarnessError(f"{source_name}: malformed TOML: {exc}") from None
    _check_keys(source_name, data, _TOP_KEYS)
    missing = [k for k in _REQUIRED if k not in data]
    if missing:
        raise EvalHarnessError(f"{source_name}: missing required key(s): {', '.join(missing)}")
    for key in ("name", "adapter"):
        if not isinstance(data[key], str) or not data[key]:
            raise EvalHarnessError(f"{source_name}: {key} must be a non-empty string")
    seed = _check_int(f"{source_name}: seed", data["seed"], 0)
    defaults = {
        k: _check_int(f"{source_name}: {k}", data[k], 1) for k in ("episodes", "trials", "horizon")
    }
    options = _check_table(f"{source_name}: options", data.get("options", {}))
    raw_tasks = data["tasks"]
    if not isinstance(raw_tasks, list) or not raw_tasks:
        raise EvalHarnessError(f"{source_name}: tasks must be a non-empty array of tables")
    specs: list[TaskSpec] = []
    seen: set[str] = set()
    for index, raw in enumerate(raw_tasks):
        where = f"{source_name}: tasks[{index}]"
        raw = _check_table(where, raw)
        _check_keys(where, raw, _TASK_KEYS)
        name = raw.get("name")
        if not isinstance(name, str) or not name:
            raise EvalHarnessError(f"{where}: name must be a non-empty string")
        if name in seen:
            raise EvalHarnessError(f"{where}: duplicate task {name!r}")
        seen.add(name)
        values = {k: _check_int(f"{where}.{k}", raw.get(k, defaults[k]), 1) for k in defaults}
        instruction = raw.get("instruction")
        if instruction is not None and not isinstance(instruction, str):
            raise EvalHarnessError(f"{where}.instruction must be a string")
        specs.append(
            TaskSpec(
                name=name,
                index=index,
                instruction=instruction,
                options=_check_table(f"{where}.options", raw.get("options", {})),
                **values,
            )
        )
    return Scenario(
        name=data["name"],
        adapter=data["adapter"],
        seed=seed,
        tasks=tuple(specs),
        description=str(data.get("description", "")),
        options=options,
        source_text=text,
        source_name=source_name,
    )


def builtin_scenarios() -> dict[str, str]:
    """Names of the scenario files shipped with evalharness -> their text."""
    root = resources.files("evalharness.scenarios_data")
    return {
        entry.name.removesuffix(".toml"): entry.read_text(encoding="utf-8")
        for entry in sorted(root.iterdir(), key=lambda e: e.name)
        if entry.name.endswith(".toml")
    }


def load_scenario(name_or_path: str) -> Scenario:
    """Load a built-in scenario by name (`metaworld-mt10`) or a scenario file by path."""
    path = Path(name_or_path)
    if path.suffix == ".toml" or path.exists():
        if not path.is_file():
            raise EvalHarnessError(f"scenario file not found: {name_or_path}")
        try:
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise EvalHarnessError(f"cannot read scenario file {name_or_path}: {exc}") from None
        return parse_scenario(text, source_name=path.name)
    shipped = builtin_scenarios()
    if name_or_path not in shipped:
        raise EvalHarnessError(
            f"unknown suite {name_or_path!r}{did_you_mean(name_or_path, shipped)};"
            f" built-in suites: {', '.join(shipped)} (or pass a path to a .toml file)"
        )
    return parse_scenario(shipped[name_or_path], source_name=f"{name_or_path}.toml")
