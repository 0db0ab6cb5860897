"""A run: validate its inputs, execute the planned trials, record each to the run file."""

from __future__ import annotations

import hashlib
import json
import os
import platform
import re
import sys
import tempfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from evalharness import SCHEMA_VERSION, __version__
from evalharness.analysis.failures import ErrorGroup as ErrorGroup  # re-exported
from evalharness.analysis.failures import error_groups, format_error_groups
from evalharness.errors import EvalHarnessError, RunFailed, RunInterrupted
from evalharness.executors.local import LocalExecutor
from evalharness.executors.worker import RETRY, WorkerSpec
from evalharness.outputs import ensure_dir
from evalharness.policies import CONTROLLED
from evalharness.policies.lerobot_dir import BLOCK
from evalharness.policies.loader import close_quietly, policy_identity, policy_modules
from evalharness.record.reader import Run, read_run
from evalharness.record.reader import trial_key_string as key_string_of
from evalharness.record.schema import EXECUTION_METADATA, SEQUENTIAL_METADATA
from evalharness.record.writer import RunWriter, copy_run
from evalharness.rollout import ERROR, OK, TrialRecord
from evalharness.scenarios import Scenario, Trial, key_string
from evalharness.sequential import SequentialDesign, SequentialMonitor, plan_sequential
from evalharness.service.local import (
    START_TIMEOUT,
    TOKEN_ENV,
    ServiceError,
    start_local_service,
)
from evalharness.suites import ResolvedSuite, Suite, check_tasks, package_version, resolve

DEFAULT_MAX_ERROR_RATE = 0.2  # a run with more error/timeout trials than this is not a result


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
    retry_errors: bool = False
    max_errors: int | None = None
    max_error_rate: float = DEFAULT_MAX_ERROR_RATE  # above it the run has no usable result
    command: str = ""
    policy_service: bool = False  # build the policy once, in a policy process (see service/)
    max_batch: int = 16
    max_wait_ms: float = 0.0
    sequential_against: Path | None = None  # stop early validly (see sequential.py)
    sequential_alpha: float = 0.05
    sequential_design: SequentialDesign = field(default_factory=SequentialDesign)
    max_trials: int | None = None
    executor: str = "local"  # or "ray" (executors/ray.py)
    ray_address: str | None = None
    policy_gpus: float = 0.0  # GPUs of the policy service actor (--executor ray)
    policy_instances: int = 1  # --policy-service, a policy without act_batch: copies served
    reply_timeout: float | None = None  # a served policy: seconds per reply (None: the default)
    allow_remote: bool = False  # an openpi: policy on a host that is not loopback
    # what the suite's adapter is, asked of the registry once (by the CLI; None: by prepare)
    resolved: ResolvedSuite | None = field(default=None, compare=False, repr=False)

    @property
    def adapter(self) -> ResolvedSuite:
        """The suite's adapter as the registry describes it (resolved once per run)."""
        return self.resolved if self.resolved is not None else resolve(self.scenario.adapter)


SERVED_TRIAL_TIMEOUT = 1800.0  # --trial-timeout of a served run that sets none (seconds)
SERVICE_BREAKER = 3  # trials in a row that cannot reach the policy server: the run stops
SERVICE_RETRIES = 2  # times one trial is run again after its connection failed


class ServiceGone(RunFailed):
    """The policy server is gone (dead, or unreachable for SERVICE_BREAKER trials in a row):
    exit 3, the trials that met it are not recorded, and the resume command completes the run."""

    resumable = True


def service_failure(rec: TrialRecord) -> bool:
    """Whether a trial ended because the policy server could not be reached (a lost or refused
    connection, no reply): the infrastructure's fault, not the policy's."""
    return rec.status == ERROR and (rec.error or "").startswith(("ServiceError:", "Unauthorized:"))


__all__ = ["RunFailed", "RunInterrupted"]  # raised by execute(); defined in errors.py


class _Decided(Exception):
    """A sequential run reached its decision: stop the executor (not an error)."""


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("_")


def default_out(
    policy: str,
    scenario: Scenario,
    checkpoint: str | None = None,
    policy_args: Mapping[str, Any] | None = None,
) -> Path:
    """`runs/<suite>-<policy>[-<checkpoint>][-args<digest>]-seed<seed>[-<plan>].mcap`: two
    checkpoints, argument sets or plan sizes of one policy never share a default file. The
    checkpoint part is its file stem and 8 hex digits of SHA-256 of its absolute path
    (`epoch_80-1a2b3c4d`); the arguments part the first 8 hex digits of SHA-256 of their
    canonical JSON; the plan part the command line's overrides of the suite's plan:
    `e<episodes>`, `t<trials>`, `<n>tasks<digest>` (`--tasks`: its count and 4 hex digits)."""
    parts = [scenario.name, _slug(policy.removeprefix("plugin:"))]
    if policy.startswith("lerobot:"):  # a policy directory: its name, as a checkpoint's
        directory = Path(policy.removeprefix("lerobot:"))
        name = directory.parent.name if directory.name == "pretrained_model" else directory.name
        where = hashlib.sha256(str(directory.resolve()).encode()).hexdigest()[:8]
        parts = [scenario.name, "lerobot", _slug(f"{name}-{where}")]
    if checkpoint:
        ck = Path(checkpoint)
        where = hashlib.sha256(str(ck.resolve()).encode()).hexdigest()[:8]
        parts.append(_slug(f"{ck.stem}-{where}"))
    if policy_args:
        blob = json.dumps(dict(policy_args), sort_keys=True, default=str)
        parts.append("args" + hashlib.sha256(blob.encode()).hexdigest()[:8])
    parts.append(f"seed{scenario.seed}")
    over = scenario.overrides
    if "episodes" in over:
        parts.append(f"e{over['episodes']}")
    if "trials" in over:
        parts.append(f"t{over['trials']}")
    if "tasks" in over:
        tasks = ",".join(over["tasks"])
        parts.append(f"{len(over['tasks'])}tasks{hashlib.sha256(tasks.encode()).hexdigest()[:4]}")
    return Path("runs") / ("-".join(parts) + ".mcap")


def check_output(out: Path, force: bool, resume: bool = False) -> None:
    """Refuse to overwrite (unless force or resume) and check the directory can be written."""
    if out.exists() and out.is_dir():
        raise EvalHarnessError(f"output path {out} is a directory")
    if out.exists() and not (force or resume):
        raise EvalHarnessError(
            f"output file {out} already exists; pass --resume to continue it or --force to"
            " replace it"
        )
    parent = ensure_dir(out.parent)
    try:  # a real probe: os.access says yes to root even on a read-only file system
        with tempfile.NamedTemporaryFile(dir=parent, prefix=".evalharness-probe-"):
            pass
    except OSError as exc:
        raise EvalHarnessError(
            f"output directory {parent} is not writable: {exc.strerror}"
        ) from None


def run_info(
    cfg: RunConfig, suite: Suite, served: Mapping[str, Any] | None = None
) -> dict[str, Any]:
    """The run metadata. `policy` is the identity of the policy that acts (for a remote policy,
    the one the server reports); `service` says how it was reached."""
    sc = cfg.scenario
    if served is None:
        policy = policy_identity(cfg.policy, cfg.checkpoint, cfg.policy_args)
        service: dict[str, Any] = {"mode": "in-process"}
    else:
        policy = dict(served["served"])
        service = {
            "mode": "policy-service" if cfg.policy_service else "remote",
            "protocol": served["protocol"],
            "batching": served["batching"],
        }
        if cfg.policy.startswith("openpi:"):
            service["mode"] = "openpi"
        if cfg.policy.startswith("lerobot:"):
            service["runtime"] = "lerobot"  # the interpreter that served it (its versions: policy)
        if not cfg.policy_service:
            service["address"] = cfg.policy.partition(":")[2]
    return {
        "schema_version": SCHEMA_VERSION,
        "harness_version": __version__,
        "policy": policy,
        "service": service,
        # whether the policy's noise came from the trials' seeds (common random numbers)
        "noise": str(policy.get("noise") or CONTROLLED),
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
    executor: Any  # LocalExecutor or executors.ray.RayExecutor
    planned: int
    previous: Run | None = None
    service: Any = None  # service.local.LocalService or executors.ray_service.RayService
    monitor: SequentialMonitor | None = None
    notes: tuple[str, ...] = ()  # what the run chose for the user (printed by the CLI)

    def release(self) -> None:
        """Stop the workers and the policy process (when the run will not execute)."""
        self.executor.shutdown()
        if self.service is not None:
            self.service.stop()


_RESUME_FIELDS = (
    ("policy", ("policy", "spec")),
    ("policy args", ("policy", "args")),
    ("checkpoint", ("policy", "checkpoint")),
    ("checkpoint content", ("policy", "checkpoint_digest")),
    ("policy code", ("policy", "code")),
    ("suite", ("suite", "name")),
    ("trial set", ("suite", "manifest_digest")),
    ("seed", ("seed",)),
    ("noise repeat", ("repeat",)),
    ("sequential design", ("sequential",)),
)


def _get(info: Mapping[str, Any], path: tuple[str, ...]) -> Any:
    value: Any = info
    for part in path:
        value = value.get(part) if isinstance(value, Mapping) else None
    return value


def _describe_plan(old: Mapping[str, Any], new: Mapping[str, Any]) -> str:
    """A changed trial set in words: the overrides that differ, and the trial counts."""
    words = {"episodes": "episodes per task", "trials": "trials per episode", "tasks": "tasks"}
    was, now = old.get("overrides") or {}, new.get("overrides") or {}
    said = [
        f"{words.get(k, k)} {was.get(k, 'as the suite')} -> {now.get(k, 'as the suite')}"
        for k in dict.fromkeys([*was, *now])
        if was.get(k) != now.get(k) and k != "seed"
    ]
    if old.get("n_trials") != new.get("n_trials"):
        said.append(f"{old.get('n_trials')} -> {new.get('n_trials')} trials")
    return ", ".join(said) or "the scenario file's trials changed"


def _describe_difference(old: Any, new: Any) -> str:
    if isinstance(old, Mapping) and isinstance(new, Mapping):
        keys = [k for k in dict.fromkeys([*old, *new]) if old.get(k) != new.get(k)]
        return ", ".join(f"{k} {old.get(k)!r} -> {new.get(k)!r}" for k in keys)
    return f"file has {old!r}, this run {new!r}"


def settings_differences(old: Mapping[str, Any], new: Mapping[str, Any]) -> list[str]:
    """What differs between the run info of a file and of a new run (for --resume). The policy's
    code identity is compared when the file records one (files of evalharness 0.1 do not)."""
    return [
        f"{label}: "
        + (
            _describe_plan(old.get("suite") or {}, new.get("suite") or {})
            if path == ("suite", "manifest_digest")
            else _describe_difference(_get(old, path), _get(new, path))
        )
        for label, path in _RESUME_FIELDS
        if _get(old, path) != _get(new, path)
        and not (label == "policy code" and _get(old, path) is None)
    ]


def _previous(cfg: RunConfig, info: dict[str, Any]) -> Run | None:
    if not (cfg.resume and cfg.out.exists()):
        return None
    old = read_run(cfg.out)
    diffs = settings_differences(old.info, info)
    if diffs:
        raise EvalHarnessError(
            f"cannot resume {cfg.out}: settings differ ({'; '.join(diffs)});"
            " --force starts the file over"
        )
    return old


def _without(run: Run, keys: set[str]) -> Run:
    """`run` without the trials whose key is in `keys` (the ones --retry-errors runs again)."""
    frame = run.trials[~run.trials["key"].isin(keys)] if len(run.trials) else run.trials
    return replace(
        run,
        records=tuple(m for m in run.records if key_string_of(m) not in keys),
        trials=frame.reset_index(drop=True),
    )


def _check_policy(policy: Any, cfg: RunConfig, trials: Sequence[Trial]) -> None:
    """Ask the policy whether it can run this suite's tasks (its optional `validate`, and an
    openpi client's `check_scenario`: the trials its preset's client would have run)."""
    check = getattr(policy, "check_scenario", None)
    if callable(check):
        check(cfg.scenario.adapter, trials)
    validate = getattr(policy, "validate", None)
    if not callable(validate):
        return
    try:
        validate(cfg.scenario.adapter, tuple(cfg.scenario.task_names))
    except EvalHarnessError:
        raise
    except Exception as exc:
        raise EvalHarnessError(
            f"policy {cfg.policy!r} refuses suite {cfg.scenario.name!r}: {exc}"
        ) from None


def _runtime_of(cfg: RunConfig) -> Any:
    """The runtime the suite's workers need (installed), or None."""
    name = cfg.adapter.runtime
    if name is None:
        return None
    from evalharness.runtime import get_runtime

    # with --executor ray, each actor finds the runtime on its own node too; the driver's gives
    # the versions the run file records
    return get_runtime(name).require(f"the {cfg.scenario.adapter} suite")


def lerobot_spec(cfg: RunConfig, strict: bool = True) -> RunConfig:
    """`--policy lerobot --checkpoint DIR` (what `sweep --checkpoints` gives each epoch) is
    `--policy lerobot:DIR`: a LeRobot policy's checkpoint is its directory. `strict`: refuse
    `--policy lerobot` without one (a sweep's options are checked before its checkpoints)."""
    if cfg.policy in ("lerobot", "lerobot:") and cfg.checkpoint is not None:
        return replace(cfg, policy=f"lerobot:{cfg.checkpoint}", checkpoint=None)
    if cfg.policy in ("lerobot", "lerobot:") and strict:
        raise EvalHarnessError(
            "--policy lerobot needs the policy's directory: lerobot:DIR (or --checkpoint DIR)"
        )
    return cfg


def _lerobot_dir(cfg: RunConfig) -> Any:
    """The LeRobot policy directory of a `lerobot:DIR` run (its config read, checked), or None."""
    if not cfg.policy.startswith("lerobot:"):
        return None
    from evalharness.policies.lerobot_dir import LeRobotDir, parse_lerobot

    if cfg.checkpoint is not None or cfg.policy_args:
        raise EvalHarnessError(
            "a LeRobot policy is its directory (lerobot:DIR): it takes no --checkpoint and no"
            " --policy-arg"
        )
    return LeRobotDir.load(parse_lerobot(cfg.policy))


def _reads_images(policy: str, args: Mapping[str, Any] | None = None) -> bool:
    """Whether the policy reads camera images (a plugin class may say `needs_images = False`;
    a remote policy is assumed to; an openpi client's preset says; a LeRobot policy's config
    declares)."""
    if policy.startswith("remote:"):
        return True
    if policy.startswith("lerobot:"):
        from evalharness.policies.lerobot_dir import LeRobotDir, parse_lerobot

        return LeRobotDir.load(parse_lerobot(policy)).reads_images
    if policy.startswith("openpi:"):
        from evalharness.policies.openpi import DEFAULT_PRESET, PRESETS

        preset = PRESETS.get(str((args or {}).get("preset", DEFAULT_PRESET)))
        return preset is None or preset.needs_images
    from evalharness.policies.loader import resolve_policy

    return bool(getattr(resolve_policy(policy), "needs_images", True))


def check_ignored_options(cfg: RunConfig) -> None:
    """Refuse an option that would do nothing in this run, rather than silently run otherwise
    than the user asked (say, locally when a cluster address was given)."""
    cfg = lerobot_spec(cfg, strict=False)
    defaults = RunConfig(cfg.policy, cfg.scenario, cfg.out)
    remote = cfg.policy.startswith(("remote:", "openpi:"))
    served = (
        cfg.policy_service
        or (cfg.adapter.implies_service and not remote)
        or cfg.policy.startswith("lerobot:")  # always served, by the LeRobot runtime
    )
    if cfg.ray_address is not None and cfg.executor != "ray":
        raise EvalHarnessError(
            "--ray-address is the cluster of --executor ray: add --executor ray (or drop"
            " --ray-address)"
        )
    if cfg.policy_gpus != defaults.policy_gpus and not (cfg.executor == "ray" and served):
        raise EvalHarnessError(
            "--policy-gpus places the policy service's Ray actor: it needs --executor ray and"
            " --policy-service"
        )
    batching = (cfg.max_batch, cfg.max_wait_ms) != (defaults.max_batch, defaults.max_wait_ms)
    if batching and not served:
        raise EvalHarnessError(
            "--max-batch and --max-wait-ms set the policy service's batching: they need"
            " --policy-service (a remote: policy batches as its server was started)"
        )
    if cfg.policy_instances != 1 and not (served and cfg.executor == "local"):
        raise EvalHarnessError(
            "--policy-instances sets how many copies the policy service builds: it needs"
            " --policy-service and the local executor (a remote: server is started with"
            " `serve --instances`)"
        )
    if cfg.reply_timeout is not None and not (served or remote):
        raise EvalHarnessError(
            "--reply-timeout bounds the replies of a served policy: it needs --policy-service"
            " or a remote: policy"
        )


def prepare(cfg: RunConfig) -> PreparedRun:
    """Validate everything a run needs before any trial starts; raise EvalHarnessError."""
    from evalharness.policies.loader import build_policy

    cfg = lerobot_spec(cfg)
    if cfg.retry_errors:
        cfg = replace(cfg, resume=True)  # retrying the failed trials continues the file
    if cfg.force and cfg.resume:
        raise EvalHarnessError("--force and --resume/--retry-errors exclude each other")
    check_output(cfg.out, cfg.force, cfg.resume)
    if cfg.max_errors is not None and cfg.max_errors < 0:
        raise EvalHarnessError(f"--max-errors must be >= 0, got {cfg.max_errors}")
    served_elsewhere = cfg.policy.startswith(("remote:", "openpi:"))  # those refuse one
    if cfg.checkpoint is not None and not served_elsewhere and not Path(cfg.checkpoint).exists():
        raise EvalHarnessError(f"checkpoint not found: {cfg.checkpoint}")  # before any build
    cfg = replace(cfg, resolved=cfg.adapter)  # the registry is asked here at the latest, once
    adapter = cfg.adapter
    adapter.check_options(cfg.scenario)
    if cfg.scenario.adapter == "manual":
        raise EvalHarnessError(
            f"{cfg.scenario.source_name} is a real-robot scenario (adapter manual): record its"
            " trials with `evalharness record`"
        )
    remote = cfg.policy.startswith("remote:")
    openpi = cfg.policy.startswith("openpi:")
    runtime = _runtime_of(cfg)
    policy_runtime = None
    lerobot = _lerobot_dir(cfg)
    if lerobot is not None:  # served by the LeRobot runtime's interpreter, always
        from evalharness.runtime import get_runtime

        lerobot.check_trials(cfg.scenario.adapter, cfg.scenario.trials(cfg.repeat))
        if lerobot.batched and cfg.policy_instances != 1:
            raise EvalHarnessError(
                f"--policy-instances is for a LeRobot policy served one trial at a time; a"
                f" {lerobot.type} policy is batched: one copy serves every worker (drop"
                " --policy-instances)"
            )
        if cfg.executor == "ray":
            raise EvalHarnessError(
                "a LeRobot policy is served by the LeRobot runtime on this machine: use the"
                " local executor (--executor local)"
            )
        policy_runtime = get_runtime("lerobot").require("a LeRobot policy")
        cfg = replace(cfg, policy_service=True)
    if runtime is not None and not remote and not openpi and not cfg.policy_service:
        # the policy stays in this environment, served to the runtime's workers
        cfg = replace(cfg, policy_service=True)
    if cfg.policy_service and (remote or openpi):
        kind = "remote:" if remote else "openpi:"
        raise EvalHarnessError(f"--policy-service serves a local policy; {kind} is served already")
    check_ignored_options(cfg)
    if openpi:
        from evalharness.policies.openpi import check_host

        check_host(cfg.policy, cfg.allow_remote)
    elif cfg.allow_remote:
        raise EvalHarnessError(
            "--allow-remote lets an openpi: policy be reached on a non-loopback host; this run"
            " has none (a remote: server proves itself with its token)"
        )
    if openpi and cfg.checkpoint is not None:
        raise EvalHarnessError(
            "an openpi policy's checkpoint is its server's (serve_policy.py); --checkpoint does"
            " not reach it"
        )
    if remote and (cfg.checkpoint is not None or cfg.policy_args):
        raise EvalHarnessError(
            "a remote policy's checkpoint and arguments are the server's: pass them to"
            " `evalharness serve`, not to the client"
        )
    notes: list[str] = []
    if (remote or openpi or cfg.policy_service) and cfg.trial_timeout is None:
        cfg = replace(cfg, trial_timeout=SERVED_TRIAL_TIMEOUT)
        notes.append(
            f"trial timeout: {SERVED_TRIAL_TIMEOUT:g} s, as for every served policy (set"
            " another with --trial-timeout)"
        )
    trials = cfg.scenario.trials(cfg.repeat)
    if any(t.options.get("camera_obs") for t in trials):
        # MuJoCo picks its OpenGL when it is imported (in the workers' forkserver, before any
        # env exists): offscreen EGL unless the user chose another
        os.environ.setdefault("MUJOCO_GL", "egl")
    service: Any = None
    executor: Any = None
    try:
        if cfg.executor == "ray":
            from evalharness.executors.ray import RayExecutor
            from evalharness.executors.ray_service import start_ray_service

            executor = RayExecutor(None, cfg.workers, cfg.trial_timeout, cfg.ray_address)
        if cfg.policy_service and cfg.executor == "ray":  # a Ray actor, on --policy-gpus
            service = start_ray_service(
                executor,
                cfg.policy,
                cfg.checkpoint,
                dict(cfg.policy_args),
                cfg.max_batch,
                cfg.max_wait_ms,
                cfg.policy_gpus,
            )
        elif cfg.policy_service:  # the policy is built once, in its own process
            service = start_local_service(
                cfg.policy,
                cfg.checkpoint,
                cfg.policy_args,
                cfg.max_batch,
                cfg.max_wait_ms,
                cfg.policy_instances,
                policy_runtime,
            )
        if service is not None or remote:
            target = service.spec if service is not None else cfg.policy
            token = service.token if service is not None else os.environ.get(TOKEN_ENV)
            wait = START_TIMEOUT if service is not None else None
            spec = WorkerSpec(
                cfg.scenario.adapter,
                target,
                None,
                {},
                token,
                wait,
                _reads_images(cfg.policy),
                cfg.reply_timeout,
            )
            preload = adapter.modules
        elif openpi:  # every worker is an openpi client with its own connection
            spec = WorkerSpec(
                cfg.scenario.adapter,
                cfg.policy,
                None,
                dict(cfg.policy_args),
                None,
                None,
                _reads_images(cfg.policy, cfg.policy_args),
                cfg.reply_timeout,
            )
            preload = adapter.modules
        else:
            spec = WorkerSpec(
                cfg.scenario.adapter,
                cfg.policy,
                cfg.checkpoint,
                dict(cfg.policy_args),
                cameras=_reads_images(cfg.policy),  # in-process too: no frames nobody reads
            )
            preload = [*adapter.modules, *policy_modules(cfg.policy)]
        if cfg.executor == "ray":
            executor.spec = spec
        else:
            executor = LocalExecutor(
                spec, cfg.workers, cfg.trial_timeout, preload=preload, runtime=runtime
            )
        executor.start(len(trials))  # workers start up while the inputs are validated here
        suite = adapter.load()
        check_tasks(suite, cfg.scenario.task_names, cfg.scenario.name)
        check_scenario = getattr(suite, "check_scenario", None)  # e.g. LIBERO's 50 states
        if callable(check_scenario):
            check_scenario(cfg.scenario)
        if service is not None:
            service.wait_ready()  # the policy loads while the workers start
        # fail fast: in-process, a copy of the policy is built here; a served policy is asked
        try:
            policy = build_policy(
                spec.policy, spec.checkpoint, spec.policy_args, spec.token, None, cfg.reply_timeout
            )
        except ServiceError as exc:
            raise EvalHarnessError(str(exc)) from None
        try:
            _check_policy(policy, cfg, trials)
            served = policy.identity if service is not None or remote or openpi else None
        finally:
            close_quietly(policy)
        if openpi:
            notes.append(
                "noise not controlled: the openpi server draws its policy's noise itself, so"
                " paired runs share the scenes but not the noise (see the README)"
            )
            assert served is not None
            notes += [f"not as openpi's client: {d}" for d in served["served"]["deviations"]]
        elif lerobot is not None and served is not None and lerobot.batched:
            notes.append(
                f"a LeRobot {lerobot.type} policy is batched: one copy serves every worker, in"
                f" blocks of {BLOCK} trials (the same actions whatever the batch)"
            )
        elif lerobot is not None and served is not None:
            n = int(served["batching"].get("instances") or 1)
            workers = cfg.workers or os.cpu_count() or 1
            notes.append(
                f"a LeRobot policy runs one trial at a time per copy: {n} cop"
                + ("y" if n == 1 else "ies")
                + f" for {workers} workers"
                + ("" if n >= workers else " (--policy-instances N loads N)")
            )
        elif served is not None and not served["batching"].get("batched", True):
            n = int(served["batching"].get("instances") or 1)
            notes.append(
                f"the served policy has no act_batch: it runs {n} trial(s) at a time"
                f" ({'its instances' if n > 1 else 'one instance'}), whatever --workers says;"
                " in-process, every worker has its own copy"
                + (
                    " (--policy-instances N builds N)"
                    if cfg.policy_service and cfg.executor == "local"
                    else ""
                )
            )
        info = run_info(cfg, suite, served)
        info["command"] = cfg.command or " ".join(sys.argv)
        monitor = None
        if cfg.sequential_against is not None:
            trials, monitor, info["sequential"] = plan_sequential(
                cfg.scenario,
                trials,
                cfg.sequential_against,
                cfg.sequential_alpha,
                cfg.max_trials,
                design=cfg.sequential_design,
            )
        previous = _previous(cfg, info)
    except BaseException:
        if executor is not None:
            executor.shutdown()
        if service is not None:
            service.stop()
        raise
    todo = trials
    if previous is not None:
        retried: set[str] = set()
        if cfg.retry_errors and len(previous.trials):
            failed = previous.trials[previous.trials["status"] != OK]
            retried = set(failed["key"])
            previous = _without(previous, retried)
        done = set(previous.trials["key"]) if len(previous.trials) else set()
        todo = [t for t in trials if key_string(t.key, t.repeat) not in done]
        if monitor is not None:  # the recovered trials first, in the run's order
            for record in previous.records:
                monitor.add(key_string_of(record), record["status"], record["success"])
            if monitor.decision is not None:
                todo = []  # the sequential run has decided: nothing more to run
        resumes = [
            *previous.info.get("resumes", []),
            {
                "command": info["command"],
                "started_at": info["started_at"],
                "recovered": len(previous.records),
                "retried": len(retried),
                "versions": info["versions"],
            },
        ]
        info = {**previous.info, "resumes": resumes}
    prepared = PreparedRun(
        cfg, todo, info, executor, len(trials), previous, service, monitor, tuple(notes)
    )
    if not todo:
        prepared.release()
    return prepared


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

    Returns the records of this session. Raises RunFailed when --max-errors is exceeded and
    RunInterrupted on Ctrl-C / SIGTERM; the run file is closed validly in both cases."""
    prepared = run if isinstance(run, PreparedRun) else prepare(run)
    cfg, trials = prepared.cfg, prepared.trials
    records: list[TrialRecord] = []
    errors = 0
    monitor = prepared.monitor
    with _open_writer(prepared) as writer:
        unrecorded = prepared.previous is None or prepared.previous.sequential is None
        if monitor is not None and monitor.decision is not None and unrecorded:
            writer.add_metadata(SEQUENTIAL_METADATA, monitor.decision)

        service = prepared.service
        retry = getattr(prepared.executor, "retries_trials", False)
        reruns: dict[str, int] = {}
        unreachable = [0]  # trials in a row that could not reach the policy server

        def gone(reason: str) -> ServiceGone:
            return ServiceGone(
                f"the policy server is gone ({reason}); {writer.count} trials are recorded in"
                f" {cfg.out}, none of them failed because of it; once the server is back, the"
                " resume command runs the rest"
            )

        def watch_service() -> None:  # the service process exited: stop at once
            raise gone(f"the policy service died: {service.gone()}")

        if service is not None and callable(getattr(service, "sentinel", None)):
            sentinel = service.sentinel()
            if sentinel is not None:
                prepared.executor.watch = [(sentinel, watch_service)]

        def record(rec: TrialRecord) -> str | None:
            if service_failure(rec):
                why = service.gone(wait=1.0) if callable(getattr(service, "gone", None)) else None
                if why is not None:
                    raise gone(f"the policy service died: {why}")
                unreachable[0] += 1
                if unreachable[0] >= SERVICE_BREAKER:
                    raise gone(f"{unreachable[0]} trials in a row could not reach it: {rec.error}")
                key = key_string(rec.key, rec.repeat)
                reruns[key] = reruns.get(key, 0) + 1
                if retry and reruns[key] <= SERVICE_RETRIES:
                    return RETRY  # not the policy's outcome: run the trial again
            else:
                unreachable[0] = 0
            _record(rec)
            return None

        def _record(rec: TrialRecord) -> None:
            nonlocal errors
            writer.write(rec)
            records.append(rec)
            if on_record is not None:
                on_record(rec)
            if monitor is not None and monitor.decision is None:
                decision = monitor.add(key_string(rec.key, rec.repeat), rec.status, rec.success)
                if decision is not None:
                    writer.add_metadata(SEQUENTIAL_METADATA, decision)
                    raise _Decided
            errors += rec.status != "ok"
            if cfg.max_errors is not None and errors > cfg.max_errors:
                groups = error_groups(records)
                raise RunFailed(
                    f"stopped after {errors} failed trials (error/timeout) in this session"
                    f" (--max-errors {cfg.max_errors}); {writer.count} trials are recorded in"
                    f" {cfg.out}; most frequent cause: {groups[0].message}; {RETRY_ADVICE}",
                    format_error_groups(groups),
                )

        try:
            if trials:
                prepared.executor.run(trials, record, ordered=monitor is not None)
                _check_all_recorded(trials, records, cfg.out)
        except _Decided:
            pass  # the workers are stopped; the trials still running are not needed
        except KeyboardInterrupt:
            raise RunInterrupted(cfg.out, writer.count, prepared.planned) from None
        finally:
            if prepared.service is not None:
                prepared.service.stop()
            describe = getattr(prepared.executor, "execution_info", None)
            if callable(describe):  # e.g. Ray: workers lost and trials run again
                writer.add_metadata(EXECUTION_METADATA, describe())
    return records


def _check_all_recorded(trials: Sequence[Trial], records: Sequence[TrialRecord], out: Path) -> None:
    """An executor returns once every trial it was given is recorded exactly once; if one did
    not (a bug), say so rather than exit 0 with a silently incomplete run file."""
    recorded = [key_string(r.key, r.repeat) for r in records]
    missing = sorted({key_string(t.key, t.repeat) for t in trials} - set(recorded))
    if missing or len(recorded) != len(set(recorded)):
        raise RunFailed(
            f"internal error: the executor returned with {len(missing)} trial(s) unrecorded"
            f" (e.g. {missing[0] if missing else '-'}) and {len(recorded) - len(set(recorded))}"
            f" recorded twice; {out} keeps what was recorded: `--resume` runs the rest;"
            " please report this"
        )


def check_usable(
    records: Sequence[Mapping[str, Any]],
    out: Path,
    details: bool = True,
    max_error_rate: float = DEFAULT_MAX_ERROR_RATE,
) -> None:
    """RunFailed (exit 3) when a run file holds trials and none of them ended 'ok', or more of
    them than `max_error_rate` ended in error or timeout: the success rates would count an
    infrastructure failure as the policy's. `details`: carry the error summary (off when the
    caller printed it already)."""
    failed = sum(r["status"] != OK for r in records)
    summary = format_error_groups(error_groups(records)) if details else ()
    if records and failed == len(records):
        raise RunFailed(
            f"every one of the {len(records)} trials in {out} ended in error or timeout: there"
            f" is no result; {RETRY_ADVICE}",
            summary,
        )
    if records and failed / len(records) > max_error_rate:
        raise RunFailed(
            f"{failed} of the {len(records)} trials in {out} ({100 * failed / len(records):.0f}"
            f" %) ended in error or timeout, more than --max-error-rate {max_error_rate:g}: the"
            f" success rates would count them as the policy's failures; {RETRY_ADVICE}",
            summary,
        )


RETRY_ADVICE = (
    "if the cause was the infrastructure (a worker, the network, a timeout), rerun with"
    " --resume --retry-errors; if you changed the policy's code to fix it, its outcomes are"
    " another policy's: start a new run file"
)
