"""Real-robot evaluations: trials an operator runs and records, counterbalanced, paired like
simulated ones (`evalharness record`).

A real-robot scenario is a scenario file with ``adapter = "manual"``: tasks, episodes (scenes)
and trials per scene as in simulation; ``horizon`` is the time limit of a trial in seconds (shown
to the operator); options:

* ``stages``: the stages to record, in order (default approach, grasp, lift, place);
* ``policies``: the policies compared (optional; ``--policies`` gives or checks them);
* ``robot``: the robot's name (recorded);
* a scene per episode, either ``scenes = [{...}, ...]`` (episode e is ``scenes[e]``) or
  ``grid = {variable = [values...], ...}`` (each episode draws one value of every variable from
  its scene seed, the same for every policy and every session).

The schedule: blocks of one trial key each, in plan order (task, episode, trial: one setup per
scene), each block running every policy once. Within each group of P consecutive blocks (P
policies) the orders are the P rotations of a random permutation, in random order, both drawn
from the master seed: every policy is in every position once per group (as near as the numbers
allow in a last, partial group), so drift in lighting, battery or wear cannot look like a policy
effect, and no policy always runs first or last.

The journal (``session.jsonl`` in the output directory, one JSON event per line, flushed and
fsynced before the entry is acknowledged) is the record of truth: outcomes, undos, pauses and the
sessions with their operator, robot and dates. After every event the run files (one per policy,
``<policy>.mcap``, the standard format: `compare`, `gate`, `inspect` read them unchanged) are
rewritten from it atomically. A session resumes where the journal stops, on any day.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from evalharness import SCHEMA_VERSION, __version__
from evalharness.errors import EvalHarnessError
from evalharness.rollout import ERROR, OK, TrialRecord
from evalharness.scenarios import Scenario, Trial, key_string

DEFAULT_STAGES = ("approach", "grasp", "lift", "place")
SCHEDULE_STREAM = 0x5C4ED  # the schedule's generator: default_rng([seed, SCHEDULE_STREAM])
JOURNAL = "session.jsonl"
INVALID_KINDS = {"r": "robot fault", "h": "human error", "o": "other"}
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+-]*$")


@dataclass(frozen=True)
class Slot:
    """One (trial, policy) of the schedule: what the operator runs at this point."""

    index: int
    trial: Trial
    policy: str
    position: int  # the policy's place in its block (0 = first)

    @property
    def key(self) -> str:
        return key_string(self.trial.key)


def stages_of(scenario: Scenario) -> tuple[str, ...]:
    stages = scenario.options.get("stages", list(DEFAULT_STAGES))
    if (
        not isinstance(stages, list)
        or not stages
        or not all(isinstance(s, str) and _NAME.match(s) for s in stages)
        or len(set(stages)) != len(stages)
        or len(stages) > 9
    ):
        raise EvalHarnessError(
            f"{scenario.source_name}: options.stages must be a list of 1 to 9 distinct names"
            f" (one key each), got {stages!r}"
        )
    return tuple(stages)


def policies_of(scenario: Scenario, given: Sequence[str] | None) -> tuple[str, ...]:
    """The compared policies: `given` (--policies), checked against the scenario's list."""
    declared = scenario.options.get("policies")
    if declared is not None and (
        not isinstance(declared, list) or not all(isinstance(p, str) for p in declared)
    ):
        raise EvalHarnessError(f"{scenario.source_name}: options.policies must be a list of names")
    policies = list(given) if given else list(declared or [])
    if len(policies) < 2:
        raise EvalHarnessError("give at least two policies to compare: --policies A,B")
    for name in policies:
        if not _NAME.match(name):
            raise EvalHarnessError(
                f"policy name {name!r}: use letters, digits and _ . + - (it names a run file)"
            )
    if len(set(policies)) != len(policies):
        raise EvalHarnessError(f"--policies lists a policy twice: {','.join(policies)}")
    if declared is not None and given and sorted(given) != sorted(declared):
        raise EvalHarnessError(
            f"--policies {','.join(given)} differ from the scenario's policies {','.join(declared)}"
        )
    return tuple(policies)


def check_manual(scenario: Scenario) -> None:
    if scenario.adapter != "manual":
        raise EvalHarnessError(
            f"{scenario.source_name}: `evalharness record` records real-robot scenarios"
            f' (adapter = "manual"), not adapter {scenario.adapter!r}'
        )
    stages_of(scenario)
    for trial in scenario.trials():
        scene_of(trial)  # every scene is well defined before anything is recorded


def scene_of(trial: Trial) -> dict[str, Any]:
    """The scene of the trial's episode: ``scenes[episode]``, or one value per ``grid``
    variable drawn from the episode's scene seed (the same for all its trials)."""
    options = trial.options
    if "scenes" in options:
        scenes = options["scenes"]
        if not isinstance(scenes, list) or not all(isinstance(s, dict) for s in scenes):
            raise EvalHarnessError(f"task {trial.key.task}: scenes must be a list of tables")
        if trial.key.episode >= len(scenes):
            raise EvalHarnessError(
                f"task {trial.key.task}: {len(scenes)} scenes listed for more episodes"
                f" (episode {trial.key.episode}); list one scene per episode"
            )
        return dict(scenes[trial.key.episode])
    grid = options.get("grid")
    if grid is None:
        return {}
    if not isinstance(grid, dict) or not all(isinstance(v, list) and v for v in grid.values()):
        raise EvalHarnessError(
            f"task {trial.key.task}: grid must map each variable to a non-empty list of values"
        )
    rng = np.random.default_rng(trial.seeds.scene)
    return {name: values[int(rng.integers(len(values)))] for name, values in grid.items()}


def schedule(scenario: Scenario, policies: Sequence[str]) -> list[Slot]:
    """Every (trial, policy) in the order the operator runs them (see the module doc)."""
    trials = scenario.trials()
    n = len(policies)
    rng = np.random.default_rng([scenario.seed, SCHEDULE_STREAM])
    slots: list[Slot] = []
    for start in range(0, len(trials), n):
        base, rotations = rng.permutation(n), rng.permutation(n)
        for j, trial in enumerate(trials[start : start + n]):
            for position in range(n):
                policy = policies[int(base[(position + rotations[j]) % n])]
                slots.append(Slot(len(slots), trial, policy, position))
    return slots


def setup_card(trial: Trial, scenario: Scenario) -> list[str]:
    """The scene as the operator sets it up (and can print or photograph)."""
    spec = next(t for t in scenario.tasks if t.name == trial.key.task)
    lines = [
        f"SCENE  task {trial.key.task}, episode {trial.key.episode}"
        f" (scene seed {trial.seeds.scene})",
    ]
    if spec.instruction:
        lines.append(f"  instruction: {spec.instruction}")
    for name, value in scene_of(trial).items():
        lines.append(f"  {name}: {value}")
    lines.append(f"  time limit: {trial.horizon} s per trial")
    return lines


def write_cards(scenario: Scenario, path: Path) -> None:
    """Every scene's setup card, in schedule order, as a printable Markdown file."""
    out = [f"# Setup cards: {scenario.name}", ""]
    seen = set()
    for trial in scenario.trials():
        scene = (trial.key.task, trial.key.episode)
        if scene in seen:
            continue
        seen.add(scene)
        card = setup_card(trial, scenario)
        out += [f"## {card[0].removeprefix('SCENE  ')}", "", *[f"- {c.strip()}" for c in card[1:]]]
        out.append("")
    path.write_text("\n".join(out))


# -- the journal -------------------------------------------------------------------------------


def now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


class Journal:
    """The append-only event log of a recording (see the module doc)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.events: list[dict[str, Any]] = []
        if not path.exists():
            return
        data = path.read_bytes()
        if data and not data.endswith(b"\n"):
            # a line torn by a kill while it was written (never acknowledged): cut it off, so
            # that the next event starts on a line of its own
            data = data[: data.rfind(b"\n") + 1]
            with open(path, "r+b") as fh:
                fh.truncate(len(data))
                os.fsync(fh.fileno())
        for number, line in enumerate(data.decode("utf-8", "replace").splitlines(), 1):
            if not line.strip():
                continue
            try:
                event = json.loads(line)
            except json.JSONDecodeError:
                event = None
            if not isinstance(event, dict) or not isinstance(event.get("event"), str):
                raise EvalHarnessError(f"{path}:{number}: not a journal line")
            self.events.append(event)

    def append(self, event: Mapping[str, Any]) -> None:
        line = json.dumps(dict(event), sort_keys=True)
        with open(self.path, "a") as fh:
            fh.write(line + "\n")
            fh.flush()
            os.fsync(fh.fileno())
        self.events.append(dict(event))

    def entries(self) -> list[dict[str, Any]]:
        """Every outcome entry not undone, in entry order (an undo removes the latest)."""
        stack: list[dict[str, Any]] = []
        for event in self.events:
            if event["event"] == "outcome":
                stack.append(event)
            elif event["event"] == "undo" and stack:
                stack.pop()
        return stack

    def outcomes(self) -> list[dict[str, Any]]:
        """The recorded outcome of each (trial, policy): its latest entry (a re-run after an
        invalid trial replaces it), in entry order."""
        latest: dict[tuple[str, str], dict[str, Any]] = {}
        for entry in self.entries():
            latest.pop((entry["key"], entry["policy"]), None)
            latest[(entry["key"], entry["policy"])] = entry
        return list(latest.values())

    def pending_reruns(self) -> set[tuple[str, str]]:
        """(key, policy) of the invalid trials the operator chose to run again and whose
        re-run is not recorded yet (also after an undo of the re-run, or a kill)."""
        latest: dict[tuple[str, str], int] = {}  # the event index of each slot's latest entry
        stack: list[int] = []
        reruns: dict[tuple[str, str], int] = {}
        for index, event in enumerate(self.events):
            if event["event"] == "outcome":
                stack.append(index)
            elif event["event"] == "undo" and stack:
                stack.pop()
            elif event["event"] == "rerun":
                reruns[(event["key"], event["policy"])] = index
        for index in stack:
            event = self.events[index]
            latest[(event["key"], event["policy"])] = index
        return {slot for slot, at in reruns.items() if at > latest.get(slot, -1)}

    def sessions(self) -> list[dict[str, Any]]:
        return [e for e in self.events if e["event"] == "session"]


def trial_record(trial: Trial, outcome: Mapping[str, Any], stages: Sequence[str]) -> TrialRecord:
    if outcome["status"] != OK:
        return TrialRecord.failed(trial, ERROR, outcome["error"], float(outcome["duration_s"]))
    reached = set(outcome["stages"])
    return TrialRecord(
        key=trial.key,
        scene_seed=trial.seeds.scene,
        noise_seed=trial.seeds.noise,
        status=OK,
        success=bool(outcome["success"]),
        stages={s: s in reached for s in stages},
        metrics={},
        steps=0,
        duration_s=float(outcome["duration_s"]),
        error=None,
        repeat=0,
    )


def check_stage_chain(reached: Iterable[str], stages: Sequence[str], success: bool) -> str | None:
    """The problem with a reached-stage set (a stage after one not reached, success without
    every stage), or None."""
    reached = list(reached)
    unknown = [s for s in reached if s not in stages]
    if unknown:
        return f"unknown stage {unknown[0]!r} (stages: {', '.join(stages)})"
    flags = [s in reached for s in stages]
    for i in range(1, len(flags)):
        if flags[i] and not flags[i - 1]:
            return f"stage {stages[i]!r} reached after {stages[i - 1]!r} was not"
    if success and not all(flags):
        missing = next(s for s, f in zip(stages, flags, strict=True) if not f)
        return f"success without stage {missing!r}"
    return None


def write_runs(
    out_dir: Path,
    scenario: Scenario,
    policies: Sequence[str],
    journal: Journal,
    command: str,
    extra: Mapping[str, Any] | None = None,
) -> dict[str, Path]:
    """(Re)write one run file per policy from the journal, each atomically."""
    from evalharness.record.writer import RunWriter

    stages = stages_of(scenario)
    slots = schedule(scenario, policies)
    by_key = {key_string(t.key): t for t in scenario.trials()}
    outcomes = journal.outcomes()
    sessions = journal.sessions()
    paths = {}
    for policy in policies:
        info: dict[str, Any] = {
            "schema_version": SCHEMA_VERSION,
            "harness_version": __version__,
            "policy": {
                "spec": f"manual:{policy}",
                "args": {},
                "checkpoint": None,
                "checkpoint_digest": None,
            },
            "service": {"mode": "operator"},
            "suite": {
                "name": scenario.name,
                "adapter": scenario.adapter,
                "source": scenario.source_name,
                "manifest_digest": scenario.manifest_digest,
                "file_digest": scenario.file_digest,
                "overrides": dict(scenario.overrides),
                "tasks": scenario.task_names,
                "n_trials": scenario.n_trials,
            },
            "seed": scenario.seed,
            "repeat": 0,
            "command": command,
            "versions": {"harness": __version__},
            "host": "",
            "started_at": sessions[0]["at"] if sessions else "",
            "manual": {
                "robot": scenario.options.get("robot"),
                "policies": list(policies),
                "stages": list(stages),
                "sessions": [
                    {k: s.get(k) for k in ("at", "operator", "robot", "source")} for s in sessions
                ],
                "schedule": [[s.key, s.policy] for s in slots if s.policy == policy],
                "positions": [s.position for s in slots if s.policy == policy],
                "notes": {
                    o["key"]: o["note"] for o in outcomes if o["policy"] == policy and o.get("note")
                },
                "invalid": [
                    [e["key"], e["error"]]
                    for e in journal.entries()
                    if e["policy"] == policy and e["status"] != OK
                ],
                **dict(extra or {}),
            },
        }
        path = out_dir / f"{policy}.mcap"
        tmp = out_dir / f".{policy}.mcap.tmp"
        with RunWriter(tmp, info, scenario.source_text, scenario.manifest()) as writer:
            for outcome in outcomes:
                if outcome["policy"] == policy:
                    writer.write(trial_record(by_key[outcome["key"]], outcome, stages))
        with open(tmp, "rb") as fh:  # durable before it replaces the previous version
            os.fsync(fh.fileno())
        os.replace(tmp, path)
        directory = os.open(out_dir, os.O_RDONLY)
        try:
            os.fsync(directory)
        finally:
            os.close(directory)
        paths[policy] = path
    return paths
