"""The worker loop: what one worker process builds and runs, whichever executor started it.

A worker builds its suite adapter and its policy once (`WorkerSpec` says which), then runs the
trials it is sent over a pipe until it is sent None, keeping its envs across trials
(`run_cached`). The local executor's multiprocessing workers and the runtime workers of another
interpreter (`runtime_worker`) run `worker_main`; the Ray actors reuse `load_worker_suite` and
`run_cached`.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
from collections.abc import Mapping
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any

from evalharness.errors import EvalHarnessError
from evalharness.rollout import ERROR, TrialRecord, run_trial
from evalharness.scenarios import Trial

RETRY = "retry"  # what an executor's on_record returns to have its trial run again


@dataclass(frozen=True)
class WorkerSpec:
    """Everything a worker process needs to build its suite adapter and policy."""

    adapter: str
    policy: str
    checkpoint: str | None
    policy_args: Mapping[str, Any]
    token: str | None = None  # for a remote: policy (never recorded)
    connect_wait: float | None = None  # a policy service still starting: wait for it
    cameras: bool = True  # False: the policy reads no images (adapters may skip rendering)
    reply_timeout: float | None = None  # a remote: policy: seconds per reply (None: default)


def load_worker_suite(spec: WorkerSpec) -> Any:
    """The suite adapter of a worker; told to skip cameras when the policy reads none."""
    from evalharness.suites import load_adapter

    suite = load_adapter(spec.adapter)
    skip = getattr(suite, "without_cameras", None)
    if not spec.cameras and callable(skip):
        skip()
    return suite


def _env_key(trial: Trial) -> tuple[str, str]:
    return trial.key.task, json.dumps(dict(trial.options), sort_keys=True, default=str)


MAX_CACHED_ENVS = 4  # per worker: a LIBERO env holds ~300 MB, and a suite may have 130 tasks


def run_cached(
    trial: Trial, suite: Any, envs: dict[tuple[str, str], Any], policy: Any, adapter: str
) -> TrialRecord:
    """Run `trial` in the worker's env for its task and options (built on first use, kept in
    `envs`, the least recently used closed beyond MAX_CACHED_ENVS: the scheduler hands a worker
    more of the task it has, so rebuilds are rare); a failure to build it is the trial's
    ``error`` record. Outcomes do not depend on the cache: every reset is complete."""
    key = _env_key(trial)
    try:
        if key in envs:
            envs[key] = envs.pop(key)  # the most recently used last
        else:
            while len(envs) >= MAX_CACHED_ENVS:
                oldest = envs.pop(next(iter(envs)))
                try:
                    oldest.close()
                except Exception:  # closing is best effort
                    pass
            envs[key] = suite.make_env(trial.key.task, trial.options)
    except Exception as exc:
        return TrialRecord.failed(
            trial, ERROR, f"env construction failed: {type(exc).__name__}: {exc}"
        )
    return run_trial(trial, envs[key], policy, adapter)


def worker_main(conn: Connection, spec: WorkerSpec) -> None:
    """Body of a worker process: build once, then run the trials it is sent until None."""
    # The parent handles Ctrl-C and SIGTERM (also when sent to the whole process group) and
    # then kills its workers; a worker must not die first and be recorded as a crash.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    from evalharness.policies.loader import build_policy, close_quietly

    try:
        suite = load_worker_suite(spec)
        policy = build_policy(
            spec.policy,
            spec.checkpoint,
            spec.policy_args,
            spec.token,
            spec.connect_wait,
            spec.reply_timeout,
        )
    except BaseException as exc:
        with contextlib.suppress(OSError):  # the parent may be gone already
            conn.send(
                (
                    "fatal",
                    f"{type(exc).__name__}: {exc}"
                    if not isinstance(exc, EvalHarnessError)
                    else str(exc),
                )
            )
        return
    envs: dict[tuple[str, str], Any] = {}
    try:
        conn.send(("ready", os.getpid()))
        while True:
            trial = conn.recv()
            if trial is None:
                break
            conn.send(("result", run_cached(trial, suite, envs, policy, spec.adapter)))
    except (EOFError, OSError):  # the parent is gone (kill -9): exit quietly, nobody to tell
        pass
    finally:
        for env in envs.values():
            try:
                env.close()
            except Exception:  # closing is best effort
                pass
        close_quietly(policy)
