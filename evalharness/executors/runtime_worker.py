"""Worker processes in a runtime's interpreter (see `evalharness.runtime`).

The local executor's workers, started with another Python: the child loads *this* evalharness
package from its directory (so both sides run the same code, whatever the runtime has installed),
reads its WorkerSpec as JSON on stdin and runs `worker_main` on a socket pair with the parent,
exactly as a multiprocessing worker does (the same messages; a local pipe between two of our own
processes, never a network). `RuntimeContext` gives the executor the three things it takes from a
multiprocessing context: `Pipe()`, `Process(target=worker_main, args=(conn, spec))` and
`get_start_method()`.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing as mp
import os
import subprocess
import sys
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import evalharness

BOOT = """\
import importlib.util, sys
package = sys.argv[1]
spec = importlib.util.spec_from_file_location(
    "evalharness", package + "/__init__.py", submodule_search_locations=[package]
)
module = importlib.util.module_from_spec(spec)
sys.modules["evalharness"] = module
spec.loader.exec_module(module)
module, _, function = sys.argv[3].partition(":")
getattr(importlib.import_module(module), function)(int(sys.argv[2]))
"""
CHILD_MAIN = "evalharness.executors.runtime_worker:child_main"
PARENT_ENV = "EVALHARNESS_PARENT_PID"


def child_main(fd: int) -> None:
    from evalharness.executors.worker import WorkerSpec, worker_main

    exit_with_parent()
    spec = WorkerSpec(**json.loads(sys.stdin.read()))
    worker_main(Connection(fd), spec)


def exit_with_parent(period: float = 1.0) -> None:
    """Exit within `period` seconds of the parent's death, even in a trial that hangs: a Ray
    actor killed by the executor (--trial-timeout, a lost node) must not leave its simulator
    running. (Between trials the closed pipe ends the worker anyway.)"""
    import threading
    import time

    parent = int(os.environ.pop(PARENT_ENV, "") or os.getppid())  # the spawner, even if gone

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(period)
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


class RuntimeProcess:
    """A worker in the runtime's interpreter, with the interface of multiprocessing.Process
    that the executor uses (start, is_alive, kill, join, exitcode, sentinel)."""

    def __init__(self, runtime: Any, conn: Connection, spec: Any, entry: str = CHILD_MAIN) -> None:
        """spec: a dataclass or a dict, sent as JSON on stdin; entry: "module:function" that the
        child runs with the file descriptor of its end of `conn`."""
        self.runtime, self.conn, self.spec, self.entry = runtime, conn, spec, entry
        self.popen: subprocess.Popen[bytes] | None = None
        self.sentinel = -1

    def start(self) -> None:
        from evalharness.errors import EvalHarnessError

        if not hasattr(os, "pidfd_open"):
            raise EvalHarnessError(
                f"the {self.runtime.spec.name} runtime's workers need Linux (os.pidfd_open)"
            )
        fd = self.conn.fileno()
        package = str(Path(evalharness.__file__).resolve().parent)
        self.popen = subprocess.Popen(
            [str(self.runtime.python), "-I", "-c", BOOT, package, str(fd), self.entry],
            stdin=subprocess.PIPE,
            pass_fds=(fd,),
            env={**self.runtime.environ(), PARENT_ENV: str(os.getpid())},
        )
        assert self.popen.stdin is not None
        try:
            spec = self.spec if isinstance(self.spec, dict) else dataclasses.asdict(self.spec)
            self.popen.stdin.write(json.dumps(spec).encode())
            self.popen.stdin.close()
        except BrokenPipeError:
            self.popen.wait()
            raise EvalHarnessError(
                f"a worker of the {self.runtime.spec.name} runtime exited at once (exit code"
                f" {self.popen.returncode}; its output is above); reinstall it with"
                f" `evalharness runtime install {self.runtime.spec.name} --force`"
            ) from None
        try:
            self.sentinel = os.pidfd_open(self.popen.pid)  # readable once the process exited
        except OSError as exc:
            self.popen.kill()
            raise EvalHarnessError(
                f"the {self.runtime.spec.name} runtime's workers need Linux >= 5.3 (pidfd_open:"
                f" {exc.strerror})"
            ) from None

    @property
    def exitcode(self) -> int | None:
        return None if self.popen is None else self.popen.poll()

    def is_alive(self) -> bool:
        return self.popen is not None and self.popen.poll() is None

    def kill(self) -> None:
        if self.is_alive():
            assert self.popen is not None
            self.popen.kill()

    def join(self, timeout: float | None = None) -> None:
        if self.popen is None:
            return
        try:
            self.popen.wait(timeout)
        except subprocess.TimeoutExpired:
            return  # the caller kills it and joins again: the pidfd is closed then
        if self.sentinel >= 0:
            os.close(self.sentinel)
            self.sentinel = -1


class RuntimeContext:
    """What the local executor needs of a multiprocessing context, for runtime workers."""

    def __init__(self, runtime: Any) -> None:
        self.runtime = runtime

    def Pipe(self) -> tuple[Connection, Connection]:
        return mp.Pipe()

    def Process(self, target: Any, args: tuple[Any, ...], daemon: bool = True) -> RuntimeProcess:
        conn, spec = args
        return RuntimeProcess(self.runtime, conn, spec)

    def get_start_method(self) -> str:
        return "runtime"
