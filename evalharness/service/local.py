"""`run --policy-service`: the policy process of one run.

The run binds a socket on 127.0.0.1 (a free port) and hands it to ``evalharness serve``, started
with a fresh random token in its own session (a Ctrl-C at the terminal reaches the run, which
then stops the service itself); no other local process can take the port in between. The run
waits until the service listens and gives its workers ``remote:127.0.0.1:PORT`` and the token.
The service watches the run's process and exits if the run disappears (killed with -9); the run
watches the service (`sentinel`) and stops at once, with exit 3, if the service dies.
"""

from __future__ import annotations

import json
import math
import os
import secrets
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from evalharness.errors import EvalHarnessError

TOKEN_ENV = "EVALHARNESS_TOKEN"  # where `serve` and every client read the token


class ServiceError(RuntimeError):
    """The policy server is unreachable, refused us, or the connection broke (a trial that
    meets it is recorded as error with this text)."""


STATS_ENV = "EVALHARNESS_SERVICE_STATS"  # benchmarks: where the service writes its statistics
START_TIMEOUT = 600.0  # seconds for the policy to load (a multi-GB checkpoint takes a while)


def toml_value(value: Any) -> str:
    """A policy argument as the TOML scalar `--policy-arg` parses back to the same value."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    raise EvalHarnessError(f"cannot pass policy argument {value!r} to the policy service")


@dataclass
class LocalService:
    """A running policy process."""

    process: subprocess.Popen[bytes]
    port: int
    token: str
    log: Path
    _pidfd: int | None = None

    def sentinel(self) -> int | None:
        """A descriptor that becomes readable when the service process exits (Linux), or None."""
        if self._pidfd is None and hasattr(os, "pidfd_open"):
            try:
                self._pidfd = os.pidfd_open(self.process.pid)
            except OSError:
                return None
        return self._pidfd

    def gone(self, wait: float = 0.0) -> str | None:
        """None while the service runs; else why it stopped (its exit code and last log line).
        `wait`: seconds to give a process that is exiting (a client saw its socket close)."""
        try:
            code = self.process.wait(timeout=wait) if wait else self.process.poll()
        except subprocess.TimeoutExpired:
            return None
        if code is None:
            return None
        text = self.log.read_text(errors="replace") if self.log.exists() else ""
        lines = text.strip().splitlines()
        how = f"killed by signal {-code}" if code < 0 else f"exit code {code}"
        return how + (f"; its last words: {lines[-1]}" if lines else "")

    @property
    def spec(self) -> str:
        return f"remote:127.0.0.1:{self.port}"

    def wait_ready(self, timeout: float = START_TIMEOUT) -> None:
        """Return once the service listens; EvalHarnessError with its error line if it died."""
        ready = self.log.parent / "ready.json"
        deadline = time.monotonic() + timeout
        while not ready.exists():
            if self.process.poll() is not None:
                lines = self.log.read_text(errors="replace").strip().splitlines()
                code = self.process.returncode
                reason = lines[-1].removeprefix("error: ") if lines else f"exit code {code}"
                raise EvalHarnessError(f"the policy service did not start: {reason}")
            if time.monotonic() > deadline:
                self.process.kill()
                raise EvalHarnessError(f"the policy service did not start in {timeout:.0f} s")
            time.sleep(0.05)
        if int(json.loads(ready.read_text())["port"]) != self.port:
            raise EvalHarnessError("the policy service listens on an unexpected port")

    def stop(self) -> None:
        if self._pidfd is not None:
            os.close(self._pidfd)
            self._pidfd = None
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(timeout=10)
        shutil.rmtree(self.log.parent, ignore_errors=True)


def start_local_service(
    policy: str,
    checkpoint: str | None,
    args: Mapping[str, Any],
    max_batch: int,
    max_wait_ms: float,
    instances: int = 1,
    runtime: Any = None,
) -> LocalService:
    """Start the policy process on a socket bound here and return at once (its address is
    known, so the simulator workers start meanwhile and connect when it listens); `wait_ready`
    then waits for it, or raises EvalHarnessError with the process's own error line.
    `runtime`: a policy runtime (`evalharness.runtime.Runtime`) whose interpreter serves the
    policy (a LeRobot policy), else this one."""
    token = secrets.token_urlsafe(32)
    listener = socket.socket()
    listener.bind(("127.0.0.1", 0))  # held from now on: the service serves on this very socket
    port = int(listener.getsockname()[1])
    workdir = Path(tempfile.mkdtemp(prefix="evalharness-service-"))
    ready, log = workdir / "ready.json", workdir / "service.log"
    if runtime is not None:
        from evalharness.runtime.base import cli_command

        command = cli_command(runtime, ["serve", "--policy", policy])
    else:
        command = [sys.executable, "-m", "evalharness", "serve", "--policy", policy]
    if checkpoint is not None:
        command += ["--checkpoint", checkpoint]
    for key, value in args.items():
        command += ["--policy-arg", f"{key}={toml_value(value)}"]
    command += [
        "--listen-fd",
        str(listener.fileno()),
        "--instances",
        str(instances),
        "--max-batch",
        str(max_batch),
        "--max-wait-ms",
        str(max_wait_ms),
        "--ready-file",
        str(ready),
        "--parent-pid",
        str(os.getpid()),
        "--quiet",
    ]
    if os.environ.get(STATS_ENV):  # benchmarks: the batching statistics, written at the end
        command += ["--stats-file", os.environ[STATS_ENV]]
    env = {**(runtime.environ() if runtime is not None else os.environ), TOKEN_ENV: token}
    try:
        with open(log, "wb") as err:
            process = subprocess.Popen(
                command,
                env=env,
                stdout=subprocess.DEVNULL,
                stderr=err,
                start_new_session=True,
                pass_fds=(listener.fileno(),),
            )
    finally:
        listener.close()  # the child's copy stays; once it dies, connecting is refused
    return LocalService(process, port, token, log)
