"""A run: validate its inputs, execute the planned trials, record each to the run file."""

from __future__ import annotations

import hashlib
import os
import platform
import re
import sys
import tempfile
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from evalharness import SCHEMA_VERSION, __version__
from evalharness.errors import EvalHarnessError
from evalharness.executors.local import LocalExecutor, WorkerSpec
from evalharness.policies.loader import policy_modules
from evalharness.record.reader import Run, read_run
from evalharness.record.writer import RunWriter, copy_run
from evalharness.rollout import TrialRecord
from evalharness.scenarios import Scenario, Trial, key_string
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
    resume: bool = False
    max_errors: int | None = None
    command: str = ""


class RunStopped(EvalHarnessError):
    """The run was stopped by --max-errors (exit code 3). The run file stays valid."""

    exit_code = 3


class RunInterrupted(Exception):
    """Ctrl-C or SIGTERM: the run file was closed validly with `recorded` of `planned` trials."""

    def __init__(self, out: Path, recorded: int, planned: int) -> None:
        super().__init__(f"interrupted: {recorded} of {planned} trials recorded in {out}")
        self.out, self.recorded, self.planned = out, recorded, planned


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


def check_output(out: Path, force: bool, resume: bool = False) -> None:
    """Refuse to overwrite (unless force or resume) and check the directory can be written."""
    if out.exists() and out.is_dir():
        raise EvalHarnessError(f"output path {out} is a directory")
    if out.exists() and not (force or resume):
        raise EvalHarnessError(
            f"output file {out} already exists; pass --resume to continue it or --force to"
            " replace it"
        )
    parent = out.parent if str(out.parent) else Path(".")
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise EvalHarnessError(f"cannot create output directory {parent}: {exc.strerror}") from None
    try:  # a real probe: os.access says yes to root even on a read-only file system
        with tempfile.NamedTemporaryFile(dir=parent, prefix=".evalharness-probe-"):
            pass
    except OSError as exc:
        raise EvalHarnessError(
            f"output directory {parent} is not writable: {exc.strerror}"
        ) from None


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
    """A validated run, ready to execute.

    trials: the trials still to run (all planned ones, or the missing ones when resuming).
    previous: the recovered content of the run file being resumed, or None.
    """

    cfg: RunConfig
    trials: list[Trial]
    info: dict[str, Any]
    executor: LocalExecutor
    planned: int
    previous: Run | None = None


_RESUME_FIELDS = (
    ("policy", ("policy", "spec")),
    ("policy args", ("policy", "args")),
    ("checkpoint", ("policy", "checkpoint")),
    ("checkpoint content", ("policy", "checkpoint_digest")),
    ("suite", ("suite", "name")),
    ("scenario (trial manifest)", ("suite", "manifest_digest")),
    ("seed", ("seed",)),
    ("noise repeat", ("repeat",)),
)


def _get(info: Mapping[str, Any], path: tuple[str, ...]) -> Any:
    value: Any = info
    for part in path:
        value = value.get(part) if isinstance(value, Mapping) else None
    return value


def settings_differences(old: Mapping[str, Any], new: Mapping[str, Any]) -> list[str]:
    """What differs between the run info of a file and of a new run (for --resume)."""
    return [
        f"{label}: file has {_get(old, path)!r}, this run {_get(new, path)!r}"
        for label, path in _RESUME_FIELDS
        if _get(old, path) != _get(new, path)
    ]


def _previous(cfg: RunConfig, info: dict[str, Any]) -> Run | None:
    if not (cfg.resume and cfg.out.exists()):
        return None
    old = read_run(cfg.out)
    diffs = settings_differences(old.info, info)
    if diffs:
        raise EvalHarnessError(f"cannot resume {cfg.out}: settings differ ({'; '.join(diffs)})")
    return old


def prepare(cfg: RunConfig) -> PreparedRun:
    """Validate everything a run needs before any trial starts; raise EvalHarnessError."""
    from evalharness.policies.loader import build_policy

    check_output(cfg.out, cfg.force, cfg.resume)
    if cfg.max_errors is not None and cfg.max_errors < 0:
        raise EvalHarnessError(f"--max-errors must be >= 0, got {cfg.max_errors}")
    trials = cfg.scenario.trials(cfg.repeat)
    spec = WorkerSpec(cfg.scenario.adapter, cfg.policy, cfg.checkpoint, dict(cfg.policy_args))
    executor = LocalExecutor(
        spec,
        cfg.workers,
        cfg.trial_timeout,
        preload=[*adapter_modules(cfg.scenario.adapter), *policy_modules(cfg.policy)],
    )
    executor.start(len(trials))  # workers start up while the inputs are validated here
    try:
        suite = load_adapter(cfg.scenario.adapter)
        check_tasks(suite, cfg.scenario.task_names, cfg.scenario.name)
        policy = build_policy(cfg.policy, cfg.checkpoint, cfg.policy_args)  # fail fast
        policy.close()
        info = run_info(cfg, suite)
        info["command"] = cfg.command or " ".join(sys.argv)
        previous = _previous(cfg, info)
    except BaseException:
        executor.shutdown()
        raise
    todo = trials
    if previous is not None:
        done = set(previous.trials["key"]) if len(previous.trials) else set()
        todo = [t for t in trials if key_string(t.key, t.repeat) not in done]
        resumes = [
            *previous.info.get("resumes", []),
            {
                "command": info["command"],
                "started_at": info["started_at"],
                "recovered": len(previous.records),
                "versions": info["versions"],
            },
        ]
        info = {**previous.info, "resumes": resumes}
    if not todo:
        executor.shutdown()
    return PreparedRun(cfg, todo, info, executor, len(trials), previous)


def _open_writer(prepared: PreparedRun) -> RunWriter:
    cfg, previous = prepared.cfg, prepared.previous
    if previous is None:
        return RunWriter(cfg.out, prepared.info, cfg.scenario.source_text, cfg.scenario.manifest())
    # Resume: rewrite the recovered trials into a new file, then atomically replace the old
    # one; the new trials are appended to it. A kill at any point loses nothing recorded.
    tmp = cfg.out.with_name(f".{cfg.out.name}.resume-{os.getpid()}")
    writer = copy_run(previous, tmp, prepared.info)
    writer.move_to(cfg.out)
    return writer


def execute(
    run: RunConfig | PreparedRun, on_record: Callable[[TrialRecord], None] | None = None
) -> list[TrialRecord]:
    """Run the trials of a prepared run, writing each to the run file as it finishes.

    Returns the records of this session. Raises RunStopped when --max-errors is exceeded and
    RunInterrupted on Ctrl-C / SIGTERM; the run file is closed validly in both cases."""
    prepared = run if isinstance(run, PreparedRun) else prepare(run)
    cfg, trials = prepared.cfg, prepared.trials
    log_times = {t.key: t.log_time for t in trials}
    records: list[TrialRecord] = []
    errors = 0
    with _open_writer(prepared) as writer:

        def record(rec: TrialRecord) -> None:
            nonlocal errors
            writer.write(rec, log_times[rec.key])
            records.append(rec)
            if on_record is not None:
                on_record(rec)
            errors += rec.status != "ok"
            if cfg.max_errors is not None and errors > cfg.max_errors:
                raise RunStopped(
                    f"stopped after {errors} failed trials (error/timeout) in this session"
                    f" (--max-errors {cfg.max_errors}); {writer.count} trials are recorded in"
                    f" {cfg.out}; fix the cause, then rerun with --resume"
                )

        try:
            if trials:
                prepared.executor.run(trials, record)
        except KeyboardInterrupt:
            raise RunInterrupted(cfg.out, writer.count, prepared.planned) from None
    return records
