"""A run: validate its inputs, execute the planned trials, record each to the run file."""

from __future__ import annotations

import hashlib
import os
import platform
import re
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from evalharness import SCHEMA_VERSION, __version__
from evalharness.errors import EvalHarnessError
from evalharness.executors.local import LocalExecutor, WorkerSpec
from evalharness.record.writer import RunWriter
from evalharness.rollout import TrialRecord
from evalharness.scenarios import Scenario, Trial
from evalharness.suites import Suite, adapter_modules, check_tasks, load_adapter, package_version


@dataclass(frozen=True)
class RunConfig:
    """Everything that defines a run. The run file records all of it."""

    policy: str
    scenario: Scenario
    out: Path
    policy_args: Mapping[str, Any] = field(default_factory=dict)
    checkpoint: str | None = None
    workers: int | None = None
    trial_timeout: float | None = None
    repeat: int = 0
    force: bool = False
    command: str = ""


def default_out(policy: str, scenario: Scenario) -> Path:
    name = re.sub(r"[^A-Za-z0-9_.-]+", "_", policy.removeprefix("plugin:")).strip("_")
    return Path("runs") / f"{scenario.name}-{name}-seed{scenario.seed}.mcap"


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


def check_output(out: Path, force: bool) -> None:
    if out.exists() and not force:
        raise EvalHarnessError(
            f"output file {out} already exists; pass --resume to continue it or --force to"
            " replace it"
        )
    parent = out.parent if str(out.parent) else Path(".")
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise EvalHarnessError(f"cannot create output directory {parent}: {exc.strerror}") from None
    if not os.access(parent, os.W_OK):
        raise EvalHarnessError(f"output directory {parent} is not writable")


def run_info(cfg: RunConfig, suite: Suite) -> dict[str, Any]:
    sc = cfg.scenario
    return {
        "schema_version": SCHEMA_VERSION,
        "harness_version": __version__,
        "policy": {
            "spec": cfg.policy,
            "args": dict(cfg.policy_args),
            "checkpoint": cfg.checkpoint,
            "checkpoint_digest": checkpoint_digest(cfg.checkpoint),
        },
        "suite": {
            "name": sc.name,
            "adapter": sc.adapter,
            "source": sc.source_name,
            "manifest_digest": sc.manifest_digest,
            "file_digest": sc.file_digest,
            "overrides": dict(sc.overrides),
            "tasks": sc.task_names,
            "n_trials": sc.n_trials,
        },
        "seed": sc.seed,
        "repeat": cfg.repeat,
        "command": cfg.command,
        "versions": {
            "python": platform.python_version(),
            "numpy": package_version("numpy"),
            "mcap": package_version("mcap"),
            **suite.versions(),
        },
        "host": platform.node(),
        "started_at": datetime.now(UTC).isoformat(timespec="seconds"),
    }


@dataclass(frozen=True)
class PreparedRun:
    """A validated run, ready to execute: the planned trials and the run file's metadata."""

    cfg: RunConfig
    trials: list[Trial]
    info: dict[str, Any]
    executor: LocalExecutor


def prepare(cfg: RunConfig) -> PreparedRun:
    """Validate everything a run needs before any trial starts; raise EvalHarnessError."""
    from evalharness.policies.loader import build_policy

    check_output(cfg.out, cfg.force)
    trials = cfg.scenario.trials(cfg.repeat)
    spec = WorkerSpec(cfg.scenario.adapter, cfg.policy, cfg.checkpoint, dict(cfg.policy_args))
    executor = LocalExecutor(
        spec, cfg.workers, cfg.trial_timeout, preload=adapter_modules(cfg.scenario.adapter)
    )
    executor.start(len(trials))  # workers start up while the inputs are validated here
    try:
        suite = load_adapter(cfg.scenario.adapter)
        check_tasks(suite, cfg.scenario.task_names, cfg.scenario.name)
        policy = build_policy(cfg.policy, cfg.checkpoint, cfg.policy_args)  # fail fast
        policy.close()
        info = run_info(cfg, suite)
    except BaseException:
        executor.shutdown()
        raise
    info["command"] = cfg.command or " ".join(sys.argv)
    return PreparedRun(cfg, trials, info, executor)


def execute(
    run: RunConfig | PreparedRun, on_record: Callable[[TrialRecord], None] | None = None
) -> list[TrialRecord]:
    """Run every planned trial, writing each to the run file as it finishes."""
    prepared = run if isinstance(run, PreparedRun) else prepare(run)
    cfg, trials, info = prepared.cfg, prepared.trials, prepared.info
    log_times = {t.key: t.log_time for t in trials}
    records: list[TrialRecord] = []
    with RunWriter(cfg.out, info, cfg.scenario.source_text, cfg.scenario.manifest()) as writer:

        def record(rec: TrialRecord) -> None:
            writer.write(rec, log_times[rec.key])
            records.append(rec)
            if on_record is not None:
                on_record(rec)

        prepared.executor.run(trials, record)
    return records
