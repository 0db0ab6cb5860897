"""The Ray executor (`--executor ray`): simulator workers are Ray actors; the driver (this
process) writes the run file exactly as with the local executor.

* Each actor builds the suite adapter and the policy once (or connects to a policy server,
  `remote:`), caches one env per (task, options), and runs the trials it is sent through the
  same `rollout.run_trial`: a trial's outcome does not depend on where it ran. Trials and
  records cross the cluster as plain data (dicts of numbers and strings). A suite whose
  simulator lives in a runtime (LIBERO) runs in a child of that runtime's interpreter on the
  actor's node, the local executor's runtime worker, querying the served policy.
* Scheduling: two trials in flight per actor (the running one and the next), handing an actor
  more of the task it has, as locally.
* Faults: an actor that dies (its process crashed, or its node was lost) gives its trials back to
  the queue: they run again elsewhere, with the same outcome since trials are deterministic. A
  trial whose worker died `MAX_ATTEMPTS` times while running it (a deterministic crash) is
  recorded as ``error`` with the reason. Every planned trial is recorded exactly once; the
  re-runs are counted (`execution_info`, written to the run file).
* `ray` is an optional extra (`pip install evalharness[ray]`), imported only here and in
  `executors.ray_service` (the policy service as a Ray actor).
"""

from __future__ import annotations

import atexit
import dataclasses
import os
import signal
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

from evalharness.errors import EvalHarnessError
from evalharness.executors.local import PREFETCH, _Queue
from evalharness.executors.worker import RETRY, WorkerSpec, load_worker_suite, run_cached
from evalharness.rollout import ERROR, TIMEOUT, TrialRecord
from evalharness.scenarios import Trial, TrialKey
from evalharness.seeding import TrialSeeds

MAX_ATTEMPTS = 3  # a trial that kills its worker this many times is recorded as an error
START_TIMEOUT = 600.0  # seconds an actor may take to build its suite and policy


def _import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise EvalHarnessError(
            "--executor ray needs Ray: pip install 'evalharness[ray]' (or pip install ray)"
        ) from None
    return ray


CLIENT_INIT_ATTEMPTS = 3
CLIENT_INIT_PAUSE = 2.0  # seconds before the second attempt, twice that before the third


def _init_at(ray: Any, address: str, kwargs: dict[str, Any]) -> None:
    """`ray.init` at an address. Through Ray Client (`ray://`) the head starts a server process
    for each client; when that does not come up in time on a loaded head, Ray answers
    "Initialization failure from server" and leaves nothing connected: try again, twice."""
    for attempt in range(CLIENT_INIT_ATTEMPTS):
        try:
            ray.init(address=address, **kwargs)
            return
        except ConnectionAbortedError:
            if not address.startswith("ray://") or attempt == CLIENT_INIT_ATTEMPTS - 1:
                raise
            time.sleep(CLIENT_INIT_PAUSE * (attempt + 1))


def _one_line(exc: BaseException) -> str:
    """An exception as one line. Ray Client puts the server's traceback under a heading line
    ("Initialization failure from server:"): keep the heading and the traceback's last line,
    which says what failed."""
    lines = [line.strip() for line in str(exc).strip().splitlines() if line.strip()]
    if not lines:
        return type(exc).__name__
    if len(lines) > 1 and lines[0].endswith(":"):
        return f"{lines[0]} {lines[-1]}"
    return lines[0]


def _check_reachable(address: str, timeout: float = 5.0) -> None:
    """Fail fast (Ray itself retries for minutes) when HOST:PORT does not answer."""
    import socket

    if "://" in address or address == "auto":
        return
    host, _, port = address.rpartition(":")
    if not host or not port.isdigit():
        raise EvalHarnessError(f"--ray-address must be HOST:PORT or ray://..., got {address!r}")
    try:
        socket.create_connection((host, int(port)), timeout=timeout).close()
    except OSError as exc:
        raise EvalHarnessError(
            f"cannot reach the Ray cluster at {address}: {exc.strerror or exc}"
            " (is `ray start --head` running there?)"
        ) from None


def _local_cluster_runs() -> bool | None:
    """Whether a Ray cluster runs on this machine (None: cannot tell). Ray's own lookup
    (`address="auto"`, and a bare `ray.init()`) trusts /tmp/ray/ray_current_cluster, which a
    cluster that was killed rather than `ray stop`ped leaves behind: then it tries to join a
    dead address (and, with token authentication, fails for want of that dead cluster's token)
    instead of starting one."""
    try:
        from ray._private import services

        if services.find_gcs_addresses():
            return True
        address = services.find_bootstrap_address(None)
    except Exception:  # Ray's internals moved: let Ray try to join, then start one
        return None
    if not address:
        return False
    try:
        _check_reachable(address, timeout=2.0)
    except EvalHarnessError:
        return False
    return True


def trial_to_data(trial: Trial) -> dict[str, Any]:
    data = dataclasses.asdict(trial)
    data["options"] = dict(trial.options)
    return data


def trial_from_data(data: dict[str, Any]) -> Trial:
    return Trial(
        key=TrialKey(**data["key"]),
        seeds=TrialSeeds(**data["seeds"]),
        horizon=data["horizon"],
        task_index=data["task_index"],
        options=data["options"],
        instruction=data["instruction"],
        repeat=data["repeat"],
    )


class _RuntimeChild:
    """A suite whose simulator lives in another Python (LIBERO): the actor runs its trials in a
    child of that runtime's interpreter on its own node, the local executor's runtime worker
    (the same messages over a local pipe between two of our processes), which queries the
    served policy. The child exits with the actor (it watches its parent)."""

    def __init__(self, spec: WorkerSpec, runtime_name: str) -> None:
        import multiprocessing as mp

        from evalharness.executors.runtime_worker import RuntimeProcess
        from evalharness.runtime import get_runtime

        runtime = get_runtime(runtime_name).require(
            f"the {spec.adapter} suite on Ray node {_node_name()}"
        )
        self.conn, theirs = mp.Pipe()
        self.process = RuntimeProcess(runtime, theirs, spec)
        self.process.start()
        theirs.close()
        try:
            kind, value = self.conn.recv()
        except (EOFError, OSError):  # an actor that cannot start says why (not a lost node)
            self.process.join(10)
            self.process.kill()
            self.process.join()
            raise EvalHarnessError(
                f"the {runtime_name} runtime's simulator process on {_node_name()} exited at"
                f" start (exit code {self.process.exitcode})"
            ) from None
        if kind == "fatal":
            self.close()
            raise EvalHarnessError(value)

    def _receive(self) -> tuple[str, Any]:
        try:
            message = self.conn.recv()
        except (EOFError, OSError):
            # the simulator process died (a crash in the simulator): so does this actor, and
            # the executor treats it as a lost worker (the trial is tried again, a bounded
            # number of times), as when a simulator crashes an actor's own process
            os._exit(70)
        return message[0], message[1]

    def run(self, trial: Trial) -> TrialRecord:
        try:
            self.conn.send(trial)
        except OSError:
            os._exit(70)
        kind, value = self._receive()
        assert kind == "result", kind
        return value

    def close(self) -> None:
        try:
            self.conn.send(None)
        except OSError:
            pass
        self.process.join(10)
        self.process.kill()
        self.process.join()


def _node_name() -> str:
    import socket

    return socket.gethostname()


class SimWorker:
    """The body of a simulator actor (wrapped by `ray.remote` at start)."""

    def __init__(self, spec: dict[str, Any]) -> None:
        from evalharness.policies.loader import build_policy
        from evalharness.suites import adapter_runtime

        self.spec = WorkerSpec(**spec)
        self.child: _RuntimeChild | None = None
        runtime = adapter_runtime(self.spec.adapter)
        if runtime is not None:
            self.child = _RuntimeChild(self.spec, str(runtime))
            return
        self.suite = load_worker_suite(self.spec)
        self.policy = build_policy(
            self.spec.policy,
            self.spec.checkpoint,
            self.spec.policy_args,
            self.spec.token,
            self.spec.connect_wait,
            self.spec.reply_timeout,
        )
        self.envs: dict[tuple[str, str], Any] = {}

    def ready(self) -> int:
        return os.getpid()

    def run(self, data: dict[str, Any]) -> dict[str, Any]:
        trial = trial_from_data(data)
        if self.child is not None:
            return self.child.run(trial).to_json()
        return run_cached(trial, self.suite, self.envs, self.policy, self.spec.adapter).to_json()

    def close(self) -> None:
        from evalharness.policies.loader import close_quietly

        if self.child is not None:
            self.child.close()
            return
        for env in self.envs.values():
            try:
                env.close()
            except Exception:
                pass
        close_quietly(self.policy)


class _Actor:
    def __init__(self, handle: Any) -> None:
        self.handle = handle
        self.ready_ref = handle.ready.remote()
        self.ready = False
        self.inflight: list[tuple[Any, Trial]] = []  # (object ref, trial), running one first
        self.running_since = 0.0
        self.last_task: str | None = None


class RayExecutor:
    """Run trials on Ray actors (see the module doc). The interface of LocalExecutor."""

    retries_trials = True  # on_record may return RETRY

    def __init__(
        self,
        spec: WorkerSpec | None,
        workers: int | None = None,
        trial_timeout: float | None = None,
        address: str | None = None,
        cpus_per_worker: float = 1.0,
    ) -> None:
        self.spec = spec
        self.requested = workers
        self.reserved_cpus = 0.0  # CPUs of the cluster held by other actors of the run
        self.trial_timeout = trial_timeout
        self.address = address
        self.cpus = cpus_per_worker
        self.deaths = 0  # actors lost
        self.reruns = 0  # trials run again after their actor was lost
        self.workers = 0
        self._ray: Any = None
        self._actors: list[_Actor] = []
        self.startup_s = 0.0

    # -- cluster ----------------------------------------------------------------------------------

    def connect(self) -> Any:
        """Join (or start) the cluster; the `ray` module."""
        return self._connect()

    def _connect(self) -> Any:
        if self._ray is not None:
            return self._ray
        ray = _import_ray()
        kwargs: dict[str, Any] = {
            "include_dashboard": False,
            "log_to_driver": False,
            "logging_level": "ERROR",
            "ignore_reinit_error": True,
        }
        if not ray.is_initialized():
            address = self.address or os.environ.get("RAY_ADDRESS")
            if address:
                _check_reachable(address)
            # ray.init installs its own SIGTERM handler (sys.exit): keep ours, which turns
            # SIGTERM into the interrupt path (exit 130, the run file closed, the resume hint)
            term = signal.getsignal(signal.SIGTERM)
            try:
                if address:
                    _init_at(ray, address, kwargs)
                else:
                    runs = _local_cluster_runs()
                    joined = False
                    if runs is not False:  # join the cluster running on this machine
                        try:
                            ray.init(address="auto", **kwargs)
                            joined = True
                        except ConnectionError:
                            if runs:
                                raise
                    if not joined:  # start one (Ray makes its token if there is none), kept
                        ray.init(address="local", **kwargs)  # for this process's later runs
                        atexit.register(ray.shutdown)
            except Exception as exc:
                where = f"the Ray cluster at {address}" if address else "a local Ray cluster"
                cause = _one_line(exc)
                raise EvalHarnessError(f"cannot join {where}: {cause}") from None
            finally:
                if threading.current_thread() is threading.main_thread() and term is not None:
                    signal.signal(signal.SIGTERM, term)
        self._ray = ray
        return ray

    def _new_actor(self) -> _Actor:
        ray = self._ray
        remote = ray.remote(num_cpus=self.cpus, max_restarts=0)(SimWorker)
        assert self.spec is not None, "the worker spec is set before the actors start"
        return _Actor(remote.remote(dataclasses.asdict(self.spec)))

    def start(self, n_trials: int) -> None:
        """Join (or start) the cluster and start the actors; they build while the caller goes
        on validating its inputs."""
        if self._actors:
            return
        begin = time.monotonic()
        ray = self._connect()
        cpus = float(ray.cluster_resources().get("CPU", 1.0))
        self.workers = self.requested or max(1, int((cpus - self.reserved_cpus) // self.cpus))
        self._actors = [self._new_actor() for _ in range(max(1, min(self.workers, n_trials)))]
        self.startup_s = time.monotonic() - begin

    def shutdown(self) -> None:
        if self._ray is None:
            return
        for actor in self._actors:
            try:
                self._ray.kill(actor.handle, no_restart=True)
            except Exception:
                pass
        self._actors = []
        self._ray = None  # a cluster this process started stays up for its next run (a study)

    def execution_info(self) -> dict[str, Any]:
        """What to record in the run file about this execution."""
        return {
            "executor": "ray",
            "workers": self.workers,
            "worker_losses": self.deaths,
            "reruns": self.reruns,
            "max_attempts": MAX_ATTEMPTS,
        }

    # -- the loop ---------------------------------------------------------------------------------

    def run(
        self,
        trials: Sequence[Trial],
        on_record: Callable[[TrialRecord], object],
        ordered: bool = False,
    ) -> None:
        self.start(len(trials))
        ray = self._ray
        queue = _Queue(trials, ordered)
        attempts: dict[tuple[TrialKey, int], int] = {}
        errors = ray.exceptions
        progress = time.monotonic()  # the last time an actor became ready or returned a trial
        try:
            while len(queue) or any(a.inflight for a in self._actors):
                self._dispatch(queue)
                refs = {a.ready_ref: a for a in self._actors if not a.ready}
                refs.update({ref: a for a in self._actors for ref, _ in a.inflight})
                if not refs:
                    raise EvalHarnessError("no Ray worker left to run the remaining trials")
                waiting = not any(a.inflight for a in self._actors)  # only actors starting
                timeout = self._timeout()
                if waiting:
                    timeout = max(0.0, progress + START_TIMEOUT - time.monotonic()) + 0.01
                done, _ = ray.wait(list(refs), num_returns=1, timeout=timeout)
                if not done and waiting and time.monotonic() - progress > START_TIMEOUT:
                    raise EvalHarnessError(
                        f"no Ray worker could be scheduled in {START_TIMEOUT:.0f} s (does the"
                        f" cluster have {self.cpus:g} free CPU per worker?)"
                    )
                for ref in done:
                    actor = refs[ref]
                    progress = time.monotonic()
                    if ref == actor.ready_ref:
                        self._became_ready(actor)
                        continue
                    # by object id (Ray Client returns new ref objects): when several of an
                    # actor's trials are done, ray.wait may return a later one first
                    index = next(i for i, (r, _) in enumerate(actor.inflight) if r == ref)
                    try:
                        record = self._result(ref, actor.inflight[index][1])
                    except errors.RayError:  # the actor, its worker or its node is gone
                        self._lost(actor, queue, attempts, on_record, "its Ray worker died")
                        continue
                    trial = actor.inflight[index][1]
                    del actor.inflight[index]
                    actor.running_since = time.monotonic()
                    if on_record(record) == RETRY:
                        queue.push_front([trial])
                self._expire(queue, on_record)
        except BaseException:
            self.shutdown()
            raise
        self.shutdown()

    def _dispatch(self, queue: _Queue) -> None:
        busy = {t.key.task for a in self._actors for _, t in a.inflight}
        for actor in self._actors:
            while actor.ready and len(actor.inflight) < PREFETCH and len(queue):
                trial = queue.pop(actor.last_task, busy)
                busy.add(trial.key.task)
                if not actor.inflight:
                    actor.running_since = time.monotonic()
                actor.inflight.append((actor.handle.run.remote(trial_to_data(trial)), trial))
                actor.last_task = trial.key.task

    def _became_ready(self, actor: _Actor) -> None:
        errors = self._ray.exceptions
        try:
            self._ray.get(actor.ready_ref)
        except errors.RayError as exc:
            if isinstance(exc, errors.RayTaskError) or getattr(exc, "actor_init_failed", False):
                # building the suite or the policy failed on the worker (e.g. a checkpoint
                # path that this node does not have): the run cannot go on anywhere like this
                raise EvalHarnessError(
                    f"a Ray worker could not start: {ray_error_cause(exc)}"
                ) from None
            self.deaths += 1
            self._actors.remove(actor)  # its node is gone
            if not self._actors:
                raise EvalHarnessError("no Ray worker could start (every one was lost)") from None
            return
        actor.ready = True

    def _lost(
        self,
        actor: _Actor,
        queue: _Queue,
        attempts: dict[tuple[TrialKey, int], int],
        on_record: Callable[[TrialRecord], object],
        reason: str,
    ) -> None:
        """The actor died: the trials it finished are recorded, its running trial counts an
        attempt (after MAX_ATTEMPTS it is recorded as an error), every other trial it held goes
        back to the queue; a new actor replaces it."""
        self.deaths += 1
        self._actors.remove(actor)
        held: list[Trial] = []
        for ref, trial in actor.inflight:  # keep what it finished before it died
            done, _ = self._ray.wait([ref], timeout=0)
            try:
                if not done:
                    raise self._ray.exceptions.RayError
                finished = self._result(ref, trial)
            except self._ray.exceptions.RayError:
                held.append(trial)
                continue
            on_record(finished)
        try:  # it may be alive but unreachable: free its CPU for the replacement
            self._ray.kill(actor.handle, no_restart=True)
        except Exception:
            pass
        if held:
            running = held[0]
            attempt = (running.key, running.repeat)
            attempts[attempt] = attempts.get(attempt, 0) + 1
            if attempts[attempt] >= MAX_ATTEMPTS:
                on_record(
                    TrialRecord.failed(
                        running,
                        ERROR,
                        f"{reason} while running this trial, {MAX_ATTEMPTS} times (the trial"
                        " crashes its worker: a deterministic crash, not a lost node)",
                    )
                )
                held = held[1:]
            self.reruns += len(held)
            queue.push_front(held)
        self._actors.append(self._new_actor())

    def _result(self, ref: Any, trial: Trial) -> TrialRecord:
        """The record of a finished trial; raises RayError when its actor was lost."""
        try:
            return _record(self._ray.get(ref))
        except self._ray.exceptions.RayTaskError as exc:  # run() raised: not a lost worker
            return TrialRecord.failed(trial, ERROR, ray_error_cause(exc))

    def _timeout(self) -> float | None:
        if self.trial_timeout is None:
            return None
        running = [a.running_since for a in self._actors if a.inflight]
        if not running:
            return None
        return max(0.0, min(running) + self.trial_timeout - time.monotonic()) + 0.01

    def _expire(self, queue: _Queue, on_record: Callable[[TrialRecord], object]) -> None:
        if self.trial_timeout is None:
            return
        now = time.monotonic()
        for actor in list(self._actors):
            if actor.inflight and now - actor.running_since > self.trial_timeout:
                trial = actor.inflight[0][1]
                self._ray.kill(actor.handle, no_restart=True)
                self._actors.remove(actor)
                self.deaths += 1
                waiting = [t for _, t in actor.inflight[1:]]
                self.reruns += len(waiting)
                queue.push_front(waiting)
                on_record(
                    TrialRecord.failed(
                        trial,
                        TIMEOUT,
                        f"trial exceeded --trial-timeout {self.trial_timeout}s",
                        now - actor.running_since,
                    )
                )
                self._actors.append(self._new_actor())


def ray_error_cause(exc: BaseException) -> str:
    """The last line of a Ray error: the original exception, not Ray's header."""
    lines = [line.strip() for line in str(exc).strip().splitlines() if line.strip()]
    return lines[-1] if lines else type(exc).__name__


def _record(data: dict[str, Any]) -> TrialRecord:
    metrics = {k: (float("nan") if v is None else v) for k, v in data["metrics"].items()}
    return TrialRecord(
        key=TrialKey(**data["key"]),
        scene_seed=data["scene_seed"],
        noise_seed=data["noise_seed"],
        status=data["status"],
        success=data["success"],
        stages=dict(data["stages"]),
        metrics=metrics,
        steps=data["steps"],
        duration_s=data["duration_s"],
        error=data["error"],
        repeat=data["repeat"],
    )
