"""`run --policy-service`: the policy process of one run.

The run starts ``evalharness serve`` on 127.0.0.1 with a free port and a fresh random token, in
its own session (a Ctrl-C at the terminal reaches the run, which then stops the service itself),
waits until it listens, and gives its workers ``remote:127.0.0.1:PORT`` and the token. The
service watches the run's process and exits if the run disappears (killed with -9).
"""

from __future__ import annotations

import json
import math
import os
import secrets
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from evalharness.errors import EvalHarnessError

TOKEN_ENV = "EVALHARNESS_TOKEN"


class ServiceError(RuntimeError):
    """The policy server is unreachable, refused us, or the connection broke (a trial that
    meets it is recorded as error with this text)."""


# where `serve` and every client read the token
STATS_ENV = "EVALHARNESS_SERVICE_STATS"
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

    @property
    def spec(self) -> str:
        return f"remote:127.0.0.1:{self.port}"

    def stop(self) -> None:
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
) -> LocalService:
    """Start the policy process and wait until it serves; EvalHarnessError with its own error
    line if it cannot build the policy."""
    token = secrets.token_urlsafe(32)
    workdir = Path(tempfile.mkdtemp(prefix="evalharness-service-"))
    ready, log = workdir / "ready.json", workdir / "service.log"
    command = [sys.executable, "-m", "evalharness", "serve", "--policy", policy]
    if checkpoint is not None:
        command += ["--checkpoint", checkpoint]
    for key, value in args.items():
        command += ["--policy-arg", f"{key}={toml_value(value)}"]
    command += [
        "--port",
        "0",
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
    env = {**os.environ, TOKEN_ENV: token}
    with open(log, "wb") as err:
        process = subprocess.Popen(
            command, env=env, stdout=subprocess.DEVNULL, stderr=err, start_new_session=True
        )
    deadline = time.monotonic() + START_TIMEOUT
    while not ready.exists():
        if process.poll() is not None:
            lines = log.read_text(errors="replace").strip().splitlines()
            reason = (
                lines[-1].removeprefix("error: ") if lines else f"exit code {process.returncode}"
            )
            raise EvalHarnessError(f"the policy service did not start: {reason}")
        if time.monotonic() > deadline:
            process.kill()
            raise EvalHarnessError(f"the policy service did not start in {START_TIMEOUT:.0f} s")
        time.sleep(0.05)
    port = int(json.loads(ready.read_text())["port"])
    ready.unlink()
    return LocalService(process, port, token, log)
