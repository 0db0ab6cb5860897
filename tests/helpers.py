"""Shared helpers for tests: build real run files from a scenario and synthetic outcomes."""

from __future__ import annotations

from pathlib import Path

from evalharness import SCHEMA_VERSION
from evalharness.record.writer import RunWriter
from evalharness.rollout import TrialRecord
from evalharness.scenarios import parse_scenario

SCENARIO = """
name = "synthetic"
adapter = "metaworld"
seed = 1
episodes = 3
trials = 4
horizon = 10
[[tasks]]
name = "reach-v3"
[[tasks]]
name = "push-v3"
"""


def write_run(
    path: Path, outcome, scenario_text: str = SCENARIO, info_extra=None, close: bool = True
):
    """Write a run file whose trial outcomes are `outcome(trial) -> (success, status)`."""
    sc = parse_scenario(scenario_text, "synthetic.toml")
    info = {
        "schema_version": SCHEMA_VERSION,
        "harness_version": "test",
        "policy": {
            "spec": "plugin:test",
            "args": {},
            "checkpoint": None,
            "checkpoint_digest": None,
        },
        "suite": {
            "name": sc.name,
            "adapter": sc.adapter,
            "source": sc.source_name,
            "manifest_digest": sc.manifest_digest,
            "file_digest": sc.file_digest,
            "overrides": {},
            "tasks": sc.task_names,
            "n_trials": sc.n_trials,
        },
        "seed": sc.seed,
        "repeat": 0,
        "command": "test",
        "versions": {},
        "host": "h",
        "started_at": "t",
        **(info_extra or {}),
    }
    writer = RunWriter(
        path, info, sc.source_text, sc.manifest(), schema_version=info["schema_version"]
    )
    records = []
    for trial in sc.trials():
        success, status = outcome(trial)
        rec = TrialRecord(
            key=trial.key,
            scene_seed=trial.seeds.scene,
            noise_seed=trial.seeds.noise,
            status=status,
            success=success and status == "ok",
            stages={"grasped": success},
            metrics={"d": 0.5 * trial.key.trial},
            steps=trial.key.trial + 1,
            duration_s=0.01,
            error=None if status == "ok" else "boom",
        )
        writer.write(rec)
        records.append(rec)
    if close:
        writer.close()
    return records
