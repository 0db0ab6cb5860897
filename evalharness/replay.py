"""Replay: re-execute chosen trials of a run file, check each reproduces its recorded outcome,
and record every step of them for viewing in Foxglove / Lichtblick.

A trial is a pure function of its key, seeds, policy and checkpoint, so the run file holds all
that is needed: the scenario and manifest (the trial set), the policy spec, arguments, checkpoint
path and content digest, the code identity. `replay` rebuilds the scenario (its manifest digest
must match), builds the policy (a changed checkpoint is refused; changed code is reported) and
runs each trial through the same `rollout.run_trial` as `run`, with an observer that only reads.

The replay file is a run file (the replayed trials on ``/evalharness/trial``, so `inspect`,
every MCAP reader and the Node test read it) with per-step channels in Foxglove's well-known
JSON schemas, on a timeline of simulation time (trials one after another, a second apart):

* ``/replay/action``, ``/replay/obs/<name>``: numeric vectors (``evalharness.Values``);
* ``/replay/tf``: ``foxglove.FrameTransforms`` of the poses the adapter reports (end
  effector, objects, goal) in frame ``world``;
* ``/replay/stages``: stage flags and success, when they change (``evalharness.Stages``);
* ``/replay/log``: the instruction and the outcome (``foxglove.Log``);
* ``/replay/camera/<name>``: ``foxglove.CompressedImage`` (JPEG) with ``cameras``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from evalharness.errors import EvalHarnessError, RunFailed
from evalharness.replay_channels import SCHEMAS as SCHEMAS  # the replay file's schemas
from evalharness.replay_channels import Channels, Recorder
from evalharness.rollout import ERROR, TIMEOUT, TrialRecord, run_trial
from evalharness.scenarios import Trial, key_string, parse_scenario

if TYPE_CHECKING:  # the reader and writer need pandas and mcap, which a runtime may lack
    from evalharness.record.reader import Run

REPLAY_METADATA = "evalharness.replay"
MISMATCH_EXIT = 4
COMPARED = ("status", "success", "steps", "stages")
MAX_ENVS = 4  # envs a replay keeps open (one per task and options)
# a camera every task of the adapter has (the report's replay commands, `--video`'s default)
REPLAY_CAMERA = {"metaworld": "corner", "robosuite": "agentview", "libero": "agentview"}
REPLAY_CHUNK = 1 << 20  # bytes per chunk of a replay file


@dataclass(frozen=True)
class Mismatch:
    key: str
    field: str
    recorded: Any
    replayed: Any

    def __str__(self) -> str:
        return f"{self.key}: {self.field} recorded {self.recorded!r}, replayed {self.replayed!r}"


@dataclass
class ReplayResult:
    replayed: list[TrialRecord] = field(default_factory=list)
    mismatches: list[Mismatch] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    not_compared: list[str] = field(default_factory=list)  # keys, see `compared`
    videos: list[Path] = field(default_factory=list)  # with `video_dir`
    action_dim: int = 0  # the largest action replayed


def select(
    run: Run, plan: Mapping[str, Trial], keys: Sequence[str], failures: bool, every: bool
) -> list[dict[str, Any]]:
    """The recorded trials to replay, in the order of `plan` (`planned_trials(run)`)."""
    from evalharness.record.reader import trial_key_string

    by_key = {trial_key_string(r): r for r in run.records}
    if every:
        chosen = list(by_key)
    elif failures:
        chosen = [k for k, r in by_key.items() if not r["success"]]
    else:
        unknown = [k for k in keys if k not in by_key]
        if unknown:
            raise EvalHarnessError(
                f"trial {unknown[0]} is not recorded in {run.path}"
                f" (keys look like {next(iter(by_key), 'suite/task/0/0')})"
            )
        chosen = list(dict.fromkeys(keys))
    order = {k: i for i, k in enumerate(plan)}
    return [by_key[k] for k in sorted(chosen, key=lambda k: order.get(k, len(order)))]


def planned_trials(run: Run) -> dict[str, Trial]:
    """The run's trials by key, rebuilt from its scenario and overrides; the manifest digest
    must be the recorded one (the same trial set, seeds included)."""
    suite = run.info["suite"]
    over = suite.get("overrides", {})
    scenario = parse_scenario(run.scenario_text, suite.get("source", "scenario.toml")).narrow(
        over.get("tasks"), over.get("episodes"), over.get("trials"), over.get("seed")
    )
    if scenario.manifest_digest != suite["manifest_digest"]:
        raise EvalHarnessError(
            f"{run.path}: its scenario does not rebuild the recorded trial set"
            " (manifest digest differs); the file cannot be replayed"
        )
    return {key_string(t.key, t.repeat): t for t in scenario.trials(int(run.info.get("repeat", 0)))}


def check_policy(run: Run, identity: Mapping[str, Any]) -> list[str]:
    """Refuse a policy whose checkpoint content differs from the recorded one; return warnings
    for a changed code identity (the outcome check then says whether it matters)."""
    recorded = run.info["policy"]
    if str(recorded.get("spec")).startswith("openpi:"):  # the server may have moved
        return _check_openpi(recorded, identity)
    if recorded.get("checkpoint_digest") != identity.get("checkpoint_digest"):
        raise EvalHarnessError(
            f"the checkpoint differs from the one {run.path} was recorded with"
            f" (recorded {recorded.get('checkpoint_digest')}, now"
            f" {identity.get('checkpoint_digest')}): its trials cannot be reproduced;"
            " pass --checkpoint with the recorded file"
        )
    if recorded.get("spec") != identity.get("spec") or recorded.get("args") != identity.get("args"):
        raise EvalHarnessError(
            f"the policy differs from the recorded one ({recorded.get('spec')}"
            f" {json.dumps(recorded.get('args'))})"
        )
    warnings = []
    old, new = recorded.get("code"), identity.get("code")
    if old and new and old != new:
        warnings.append(
            "the policy's code differs from the recorded one (package versions or source"
            " digests): outcomes may not reproduce"
        )
    return warnings


def _check_openpi(recorded: Mapping[str, Any], identity: Mapping[str, Any]) -> list[str]:
    """An openpi run replays with its recorded client arguments (preset, replan steps, step
    limits), at any address; a server whose metadata differs is a warning (its checkpoint is
    the server's business: the outcome check says whether it matters)."""
    if recorded.get("args") != identity.get("args"):
        raise EvalHarnessError(
            f"the openpi client's arguments differ from the recorded ones"
            f" ({json.dumps(recorded.get('args'))})"
        )
    warnings = []
    if recorded.get("spec") != identity.get("spec"):
        warnings.append(f"replaying through {identity.get('spec')} (recorded {recorded['spec']})")
    if recorded.get("server_metadata") != identity.get("server_metadata"):
        warnings.append(
            "the openpi server's metadata differs from the recorded one: it may serve another"
            " policy; outcomes may not reproduce"
        )
    if recorded.get("code") != identity.get("code"):
        warnings.append("the openpi client's preset differs from the recorded one")
    return warnings


def compared(recorded: Mapping[str, Any], replayed: TrialRecord) -> bool:
    """Whether the replayed outcome is checked against the recorded one. Not when the recorded
    trial ended in error or timeout and its replay otherwise: that status was not an outcome of
    the trial (a worker, the network or the wall clock failed it, none of which its key fixes),
    and the replay says what the trial does. A recorded error that replays as an error is
    compared, its exception type included (a policy raising on that observation fails the same
    way every time)."""
    return recorded["status"] not in (ERROR, TIMEOUT) or replayed.status == recorded["status"]


def not_compared_reason(recorded: Mapping[str, Any]) -> str:
    return f"recorded {recorded['status']} ({recorded.get('error')})"


def _error_kind(error: str | None) -> str | None:
    """The exception type of a trial's error text ("RuntimeError: ... (at file:line)"); for a
    served policy, the type the server reported ("RemoteError: ValueError: ..."), so that a run
    with `--policy-service` and a replay in-process compare alike."""
    if error is None:
        return None
    kind, _, rest = error.partition(": ")
    if kind == "RemoteError" and rest:
        kind = rest.partition(": ")[0]
    return kind.partition(" (at ")[0]


def compare_outcome(recorded: Mapping[str, Any], replayed: TrialRecord) -> list[Mismatch]:
    from evalharness.record.reader import trial_key_string

    key = trial_key_string(recorded)
    now = replayed.to_json()
    found = [
        Mismatch(key, name, recorded[name], now[name])
        for name in COMPARED
        if recorded[name] != now[name]
    ]
    if recorded["status"] == ERROR and now["status"] == ERROR:
        was, is_now = _error_kind(recorded.get("error")), _error_kind(now.get("error"))
        if was != is_now:
            found.append(Mismatch(key, "error", was, is_now))
    return found


def replay(
    run: Run,
    plan: Mapping[str, Trial],
    chosen: Sequence[Mapping[str, Any]],
    policy: Any,
    suite: Any,
    out: Path,
    info: dict[str, Any],
    cameras: Sequence[str] = (),
    camera_size: int = 128,
    on_trial: Callable[[TrialRecord, list[Mismatch], Mapping[str, Any]], None] | None = None,
    runtime: Any = None,
    needs_images: bool = True,
    token: str | None = None,
    policy_args: Mapping[str, Any] | None = None,
    video_dir: Path | None = None,
) -> ReplayResult:
    """Replay `chosen` (recorded trials of `run`, in `plan`: `planned_trials(run)`) with
    `policy` on `suite`, writing `out`. With `runtime` (an installed `evalharness.runtime`
    Runtime: the suite's simulator lives in another interpreter), the trials run in a child of
    that interpreter, `policy` is then the spec of a policy server ("remote:HOST:PORT", its
    `token`; "openpi:HOST:PORT" with its `policy_args`) and the child streams every channel
    message back to be written here;
    `needs_images` (the policy reads cameras) decides, as in `run`, whether the runtime's env
    renders them. With `video_dir`, an mp4 per trial and camera goes there (`replay_video`).
    `on_trial(record, mismatches, recorded)` after each trial."""
    from evalharness.record.reader import trial_key_string
    from evalharness.record.writer import RunWriter

    result = ReplayResult()
    # chunks of REPLAY_CHUNK bytes (a run file's are one per trial, for durability; a replay's
    # thousands of step messages would otherwise be as many chunks, and an index as large)
    with RunWriter(out, info, run.scenario_text, run.manifest, chunk_size=REPLAY_CHUNK) as writer:
        video = None
        if video_dir is not None:
            from evalharness.replay_video import VideoSink

            video = VideoSink(video_dir)
        channels = Channels(writer, camera_size, video)

        def finish(recorded: Mapping[str, Any], record: TrialRecord, start: int, end: int) -> None:
            key = trial_key_string(recorded)
            if compared(recorded, record):
                mismatches = compare_outcome(recorded, record)
                verdict = (
                    "reproduced"
                    if not mismatches
                    else "MISMATCH: "
                    + "; ".join(
                        f"{m.field} recorded {m.recorded!r}, replayed {m.replayed!r}"
                        for m in mismatches
                    )
                )
            else:
                mismatches = []
                result.not_compared.append(key)
                verdict = f"not compared: {not_compared_reason(recorded)}"
            channels.log(end, f"{key}: {record.status}, success={record.success}; {verdict}")
            if video is not None:
                result.videos += video.finish(key, record.status, record.success)
            # stamped at the trial's start: while a trial plays, a viewer shows its record
            writer.write(record, log_time=start)
            result.replayed.append(record)
            result.mismatches += mismatches
            if on_trial is not None:
                on_trial(record, mismatches, recorded)

        trials = [plan[trial_key_string(recorded)] for recorded in chosen]
        try:
            if runtime is None:
                adapter = run.info["suite"]["adapter"]
                replay_trials(
                    trials,
                    suite,
                    policy,
                    adapter,
                    channels,
                    cameras,
                    lambda i, record, start, end: finish(chosen[i], record, start, end),
                )
            else:
                served = (policy, token, dict(policy_args or {}))
                _replay_in_runtime(
                    runtime,
                    run,
                    trials,
                    chosen,
                    served,
                    channels,
                    cameras,
                    needs_images,
                    finish,
                )
        finally:
            result.action_dim = channels.action_dim
            if video is not None:
                video.abandon()  # a trial cut short: no video of it
            writer.add_metadata(
                REPLAY_METADATA,
                {
                    "of": str(run.path),
                    "replayed": len(result.replayed),
                    "mismatches": [str(m) for m in result.mismatches],
                },
            )
    return result


def replay_trials(
    trials: Sequence[Trial],
    suite: Any,
    policy: Any,
    adapter: str,
    channels: Channels,
    cameras: Sequence[str],
    on_record: Callable[[int, TrialRecord, int, int], None],
) -> None:
    """Run each trial through `rollout.run_trial` with a recorder writing to `channels` (one env
    per task and options, the MAX_ENVS most recently built kept: a LIBERO env holds ~300 MB);
    `on_record(index, record, start_ns, end_ns)` after each. The timeline: each trial on
    simulation time, starting on the whole second after the last."""
    envs: dict[tuple[str, str], Any] = {}
    base_ns = 0
    try:
        for i, trial in enumerate(trials):
            env_key = (trial.key.task, json.dumps(dict(trial.options), sort_keys=True))
            if env_key not in envs:
                if len(envs) >= MAX_ENVS:  # trials come in plan order, task by task
                    oldest = envs.pop(next(iter(envs)))
                    try:
                        oldest.close()
                    except Exception:  # closing is best effort
                        pass
                try:
                    envs[env_key] = suite.make_env(trial.key.task, trial.options)
                except Exception as exc:  # the trial's record, as in `run` (run_cached)
                    failed = TrialRecord.failed(
                        trial, ERROR, f"env construction failed: {type(exc).__name__}: {exc}"
                    )
                    on_record(i, failed, base_ns, base_ns)
                    continue
            env = envs[env_key]
            if cameras:
                _check_cameras(env, cameras)
            key = key_string(trial.key, trial.repeat)
            recorder = Recorder(channels, env, key, base_ns, cameras)
            try:
                record = run_trial(trial, env, policy, adapter, observer=recorder)
            finally:
                recorder.close()
            end = max(recorder.last_ns, base_ns)
            on_record(i, record, base_ns, end)
            base_ns = (math.ceil(end / 1e9) + 1) * 1_000_000_000
    finally:
        for env in envs.values():
            try:
                env.close()
            except Exception:
                pass


RUNTIME_ENTRY = "evalharness.replay:runtime_child"


def _replay_in_runtime(
    runtime: Any,
    run: Run,
    trials: Sequence[Trial],
    chosen: Sequence[Mapping[str, Any]],
    served: tuple[str, str | None, dict[str, Any]],
    channels: Channels,
    cameras: Sequence[str],
    needs_images: bool,
    finish: Callable[[Mapping[str, Any], TrialRecord, int, int], None],
) -> None:
    """The trials in a child of the runtime's interpreter (it loads this evalharness), which
    sends back ("message", topic, schema, t, data) for every channel message, ("trial", index,
    record, start_ns, end_ns) after each trial, ("error", text) for a user error, ("failed",
    text) when the simulator or the policy client broke, or ("done",): a local pipe between
    two of our own processes; camera frames come as ("image", topic, t, pixels)."""
    import multiprocessing as mp

    from evalharness.executors.runtime_worker import RuntimeProcess

    ours, theirs = mp.Pipe()
    spec = {
        "adapter": run.info["suite"]["adapter"],
        "policy": served[0],
        "token": served[1],
        "args": served[2],
        "cameras": list(cameras),
        "camera_size": channels.size,
        "needs_images": needs_images,
    }
    child = RuntimeProcess(runtime, theirs, spec, entry=RUNTIME_ENTRY)
    child.start()
    theirs.close()

    def died() -> RunFailed:
        child.join(10)
        return RunFailed(
            f"the {runtime.spec.name} runtime's replay process died (exit code"
            f" {child.exitcode}); its output is above"
        )

    try:
        try:
            with _no_sigpipe():  # a child dead at start: an error, not a silent SIGPIPE death
                ours.send(list(trials))
        except OSError:
            raise died() from None
        while True:
            try:
                message = ours.recv()
            except EOFError:
                raise died() from None
            kind = message[0]
            if kind == "message":
                channels.message(*message[1:])
            elif kind == "image":  # raw pixels: encoded here, to JPEG and to the video
                channels.image(*message[1:])
            elif kind == "trial":
                _, index, record, start, end = message
                finish(chosen[index], record, start, end)
            elif kind == "error":  # the user's to fix (e.g. an unknown camera): exit 2
                raise EvalHarnessError(message[1])
            elif kind == "failed":  # the simulator or the policy client broke: exit 3
                raise RunFailed(f"replay in the {runtime.spec.name} runtime failed: {message[1]}")
            else:
                break
    finally:
        ours.close()
        child.join(30)
        child.kill()
        child.join()


class _no_sigpipe:
    """SIGPIPE ignored for a block (the CLI restores its default, which kills the process on a
    write to a closed pipe), so that such a write raises BrokenPipeError instead."""

    def __enter__(self) -> None:
        import signal
        import threading

        self.previous = None
        if threading.current_thread() is threading.main_thread():
            self.previous = signal.signal(signal.SIGPIPE, signal.SIG_IGN)

    def __exit__(self, *exc: object) -> None:
        import signal

        if self.previous is not None:
            signal.signal(signal.SIGPIPE, self.previous)


class _Forward(Channels):
    """`Channels` in a runtime's child: every message goes back to the parent."""

    def __init__(self, conn: Any, size: int) -> None:
        self.conn, self.size = conn, size

    def message(self, topic: str, schema: str, t: int, data: Mapping[str, Any]) -> None:
        self.conn.send(("message", topic, schema, t, dict(data)))

    def image(self, topic: str, t: int, pixels: Any) -> None:
        self.conn.send(("image", topic, t, pixels))


def runtime_child(fd: int) -> None:
    """The replay loop in a runtime's interpreter (see `_replay_in_runtime`)."""
    import signal
    import sys
    from multiprocessing.connection import Connection

    from evalharness.policies.loader import build_policy, close_quietly
    from evalharness.suites import load_adapter

    # the parent handles Ctrl-C (sent to the whole process group) and closes the pipe: this
    # process then stops at its next message, quietly; if the parent is killed, it exits too
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    from evalharness.executors.runtime_worker import exit_with_parent

    exit_with_parent()
    spec = json.loads(sys.stdin.read())
    conn = Connection(fd)
    try:
        trials = conn.recv()
    except (EOFError, OSError):
        return
    policy = None
    try:
        suite = load_adapter(spec["adapter"])
        skip = getattr(suite, "without_cameras", None)
        if not spec["needs_images"] and callable(skip):
            skip()  # as the run's workers did: the policy's observations are the recorded ones
        policy = build_policy(spec["policy"], None, spec.get("args") or {}, spec["token"])
        channels = _Forward(conn, spec["camera_size"])
        replay_trials(
            trials,
            suite,
            policy,
            spec["adapter"],
            channels,
            spec["cameras"],
            lambda i, record, start, end: conn.send(("trial", i, record, start, end)),
        )
        conn.send(("done",))
    except (BrokenPipeError, EOFError, ConnectionResetError):
        pass  # the parent is gone (Ctrl-C, or its own error)
    except EvalHarnessError as exc:
        _send_quietly(conn, ("error", str(exc)))
    except Exception as exc:
        _send_quietly(conn, ("failed", f"{type(exc).__name__}: {exc}"))
    finally:
        if policy is not None:
            close_quietly(policy)
        conn.close()


def _check_cameras(env: Any, cameras: Sequence[str]) -> None:
    handles = env.mujoco() if callable(getattr(env, "mujoco", None)) else None
    if handles is None:
        raise EvalHarnessError("this suite's env gives no MuJoCo handles: no camera frames")
    import mujoco

    model = handles[0]
    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)]
    unknown = [c for c in cameras if c not in names]
    if unknown:
        raise EvalHarnessError(
            f"unknown camera {unknown[0]!r}; this task's cameras are: {', '.join(names)}"
        )


class ReplayMismatch(RunFailed):
    """Replayed outcomes differ from the recorded ones (exit code 4)."""

    exit_code = MISMATCH_EXIT


def _send_quietly(conn: Any, message: tuple[Any, ...]) -> None:
    try:
        conn.send(message)
    except OSError:  # the parent is gone
        pass
