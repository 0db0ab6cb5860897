"""Local executor: N worker processes, each reusing its envs and its policy across trials.

Outcomes do not depend on N or on scheduling: every trial is reset to its own scene and gets its
own noise stream, and the scheduler only decides *where* a trial runs (it prefers to give a
worker another trial of the task it already has an env for). A worker that dies (segfault, OOM
kill) has its in-flight trial recorded as ``error`` and is replaced; a trial that exceeds the
timeout is recorded as ``timeout`` and its worker is replaced.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time
from collections import deque
from collections.abc import Callable, Sequence
from multiprocessing.connection import Connection, wait
from typing import Any

from evalharness.errors import EvalHarnessError
from evalharness.executors.worker import (
    MAX_CACHED_ENVS,
    RETRY,
    WorkerSpec,
    load_worker_suite,
    run_cached,
    worker_main,
)
from evalharness.rollout import ERROR, TIMEOUT, TrialRecord
from evalharness.scenarios import Trial

__all__ = [  # the worker loop lives in executors.worker; these names stay importable here
    "MAX_CACHED_ENVS",
    "LocalExecutor",
    "WorkerSpec",
    "load_worker_suite",
    "run_cached",
    "worker_main",
]


class _Worker:
    """A worker process and the trials sent to it but not yet returned (FIFO: the first one
    is running, the others wait in its pipe so the worker never idles between trials)."""

    def __init__(self, ctx: Any, spec: WorkerSpec) -> None:
        parent, child = ctx.Pipe()
        self.conn: Connection = parent
        self.process = ctx.Process(target=worker_main, args=(child, spec), daemon=True)
        self.process.start()
        child.close()
        self.ready = False
        self.inflight: deque[Trial] = deque()
        self.started = 0.0  # when the running trial (inflight[0]) started
        self.last_task: str | None = None

    @property
    def running(self) -> Trial | None:
        return self.inflight[0] if self.inflight else None

    def send(self, trial: Trial) -> None:
        if not self.inflight:
            self.started = time.monotonic()
        self.inflight.append(trial)
        self.last_task = trial.key.task
        self.conn.send(trial)

    def finished(self) -> None:
        self.inflight.popleft()
        self.started = time.monotonic()

    def kill(self) -> None:
        if self.process.is_alive():
            self.process.kill()
        self.process.join(timeout=5)
        self.conn.close()

    def stop(self) -> None:
        try:
            self.conn.send(None)
        except (BrokenPipeError, OSError):
            pass
        self.process.join(timeout=10)
        if self.process.is_alive():
            self.process.kill()
            self.process.join(timeout=5)
        self.conn.close()


class _Queue:
    """Pending trials per task, in plan order; hands a worker more of the task it has (or,
    `ordered`, strictly the given order: a sequential run consumes its results in order)."""

    def __init__(self, trials: Sequence[Trial], ordered: bool = False) -> None:
        self.by_task: dict[str, deque[Trial]] = {}
        self.ordered = ordered
        if ordered:
            self.by_task[""] = deque(trials)
            return
        for trial in trials:
            self.by_task.setdefault(trial.key.task, deque()).append(trial)

    def __len__(self) -> int:
        return sum(len(q) for q in self.by_task.values())

    def push_front(self, trials: Sequence[Trial]) -> None:
        """Give back trials that were sent to a worker but never started."""
        for trial in reversed(trials):
            key = "" if self.ordered else trial.key.task
            self.by_task.setdefault(key, deque()).appendleft(trial)

    def pop(self, last_task: str | None, busy_tasks: set[str]) -> Trial:
        if self.ordered:
            return self.by_task[""].popleft()
        if last_task is not None and self.by_task.get(last_task):
            return self.by_task[last_task].popleft()
        nonempty = [t for t, q in self.by_task.items() if q]
        free = [t for t in nonempty if t not in busy_tasks]
        return self.by_task[(free or nonempty)[0]].popleft()


PREFETCH = 2  # trials sent ahead to each worker: the running one and the next


def _default_start_method() -> str:
    return "forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn"


class LocalExecutor:
    """Run trials in `workers` processes; call `on_record` in the parent for each outcome, in
    completion order. `on_record` may raise to stop the run (workers are then terminated), or
    return RETRY to have the trial run again (it goes to the front of the queue).

    `watch`: (descriptor, callback) pairs; when a descriptor becomes readable (say, the pidfd
    of the policy service process) its callback is called, and may raise to stop the run."""

    retries_trials = True

    def __init__(
        self,
        spec: WorkerSpec,
        workers: int | None = None,
        trial_timeout: float | None = None,
        start_method: str | None = None,
        preload: Sequence[str] = (),
        runtime: Any = None,
    ) -> None:
        """runtime: an `evalharness.runtime.Runtime` whose interpreter runs the workers."""
        self.spec = spec
        self.workers = workers or os.cpu_count() or 1
        if self.workers < 1:
            raise EvalHarnessError(f"--workers must be >= 1, got {self.workers}")
        self.trial_timeout = trial_timeout
        if runtime is not None:
            from evalharness.executors.runtime_worker import RuntimeContext

            self._ctx: Any = RuntimeContext(runtime)
        else:
            self._ctx = mp.get_context(start_method or _default_start_method())
        if self._ctx.get_start_method() == "forkserver":
            # Workers fork from a clean server process that imported the simulator once: no
            # per-worker import cost, no threads inherited from the parent (torch, tqdm).
            self._ctx.set_forkserver_preload(["evalharness.executors.worker", *preload])
        self.deaths = 0
        self.watch: list[tuple[int, Callable[[], None]]] = []
        self._pool: list[_Worker] = []

    def start(self, n_trials: int) -> None:
        """Start the worker processes now (they import and build while the caller goes on
        validating its inputs); `run` then uses them. Call `shutdown` if `run` never comes."""
        if not self._pool:
            self._pool = [
                _Worker(self._ctx, self.spec) for _ in range(max(1, min(self.workers, n_trials)))
            ]

    def shutdown(self) -> None:
        for worker in self._pool:
            worker.kill()
        self._pool = []

    def run(
        self,
        trials: Sequence[Trial],
        on_record: Callable[[TrialRecord], object],
        ordered: bool = False,
    ) -> None:
        queue = _Queue(trials, ordered)
        self.start(len(trials))
        pool, self._pool = self._pool, []
        try:
            self._loop(queue, pool, on_record)
        except BaseException:
            for worker in pool:
                worker.kill()
            raise
        for worker in pool:
            worker.stop()

    def _loop(
        self, queue: _Queue, pool: list[_Worker], on_record: Callable[[TrialRecord], object]
    ) -> None:
        while len(queue) or any(w.inflight for w in pool):
            busy = {t.key.task for w in pool for t in w.inflight}
            for worker in pool:
                while worker.ready and len(worker.inflight) < PREFETCH and len(queue):
                    trial = queue.pop(worker.last_task, busy)
                    busy.add(trial.key.task)
                    worker.send(trial)
            waitables: list[Any] = [w.conn for w in pool] + [w.process.sentinel for w in pool]
            waitables += [fd for fd, _ in self.watch]
            ready = set(wait(waitables, timeout=self._next_deadline(pool)))
            for fd, callback in self.watch:
                if fd in ready:
                    callback()
            for index, worker in enumerate(pool):
                if worker.conn in ready:
                    try:
                        kind, payload = worker.conn.recv()
                    except (EOFError, OSError):
                        pool[index] = self._replace(worker, queue, on_record, "worker process died")
                        continue
                    if kind == "fatal":
                        raise EvalHarnessError(f"worker could not start: {payload}")
                    if kind == "ready":
                        worker.ready = True
                    elif kind == "result":
                        trial = worker.inflight[0]
                        worker.finished()
                        if on_record(payload) == RETRY:
                            queue.push_front([trial])
                elif worker.process.sentinel in ready:
                    pool[index] = self._replace(worker, queue, on_record, "worker process died")
                elif self._expired(worker):
                    reason = f"trial exceeded --trial-timeout {self.trial_timeout}s"
                    pool[index] = self._replace(worker, queue, on_record, reason, TIMEOUT)

    def _next_deadline(self, pool: list[_Worker]) -> float | None:
        if self.trial_timeout is None:
            return None
        starts = [w.started for w in pool if w.inflight]
        if not starts:
            return None
        return max(0.0, min(starts) + self.trial_timeout - time.monotonic()) + 0.01

    def _expired(self, worker: _Worker) -> bool:
        return (
            self.trial_timeout is not None
            and bool(worker.inflight)
            and time.monotonic() - worker.started > self.trial_timeout
        )

    def _replace(
        self,
        worker: _Worker,
        queue: _Queue,
        on_record: Callable[[TrialRecord], object],
        reason: str,
        status: str = ERROR,
    ) -> _Worker:
        """Record the worker's running trial as failed, give its waiting trials back to the
        queue, and start a fresh worker."""
        trial, started = worker.running, worker.started
        waiting = list(worker.inflight)[1:]
        worker.kill()
        code = worker.process.exitcode
        self.deaths += 1
        if trial is None and not worker.ready:
            raise EvalHarnessError(f"worker process died while starting (exit code {code})")
        queue.push_front(waiting)
        replacement = _Worker(self._ctx, self.spec)
        if trial is not None:
            detail = reason if status == TIMEOUT else f"{reason} (exit code {code})"
            on_record(TrialRecord.failed(trial, status, detail, time.monotonic() - started))
        return replacement
