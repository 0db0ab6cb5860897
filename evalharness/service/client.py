"""The client side: a policy served elsewhere, behind the ordinary `Policy` contract.

`RemotePolicy` is what a simulator worker builds for ``--policy remote:HOST:PORT`` (and for
``--policy-service``, which starts the server itself): ``reset`` sends the trial's context (its
key and seeds), ``act`` sends an observation and returns the server's action, the trial's
metrics come back with ``end``. `rollout.run_trial` runs it like any local policy.

Faults are never silent and never wait for ever: a connection that cannot be made or is lost,
or a request without a reply for ``reply_timeout`` seconds (a stopped or hung server; default
`REPLY_TIMEOUT`), raises `ServiceError` ("policy server HOST:PORT: connection lost ..."); the
runner does not record such a trial as the policy's (see `runner.execute`: it is run again, or
the run stops with exit 3 and the resume command once the server is gone). Keepalive pings find
a dead peer while a reply is awaited. At the start of a trial a dropped connection is re-made,
with backoff, `RETRIES` times; in the middle of a trial it is not (the server's state of that
trial is gone, and its noise stream with it).
"""

from __future__ import annotations

import os
import time
from typing import Any

import numpy as np

from evalharness.errors import EvalHarnessError
from evalharness.policies import TrialContext
from evalharness.service import protocol as wire
from evalharness.service.local import TOKEN_ENV, ServiceError

RETRIES = 5  # reconnection attempts at the start of a trial (backoff 0.25, 0.5, 1, 2, 2 s)
BACKOFF, MAX_BACKOFF = 0.25, 2.0
REPLY_TIMEOUT = 120.0  # seconds a request may wait for its reply (`wait` frames restart it)
PING_INTERVAL, PING_TIMEOUT = 10.0, 20.0
LATENCY_ENV = "EVALHARNESS_LATENCY_LOG"  # benchmarks: append act round-trip seconds here


class Unauthorized(EvalHarnessError):
    """The server refused the token (or the protocol version): bad input, exit code 2."""


def parse_address(spec: str) -> tuple[str, int]:
    """`remote:HOST:PORT` -> (host, port)."""
    target = spec.removeprefix("remote:")
    host, sep, port = target.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise EvalHarnessError(f"bad remote policy {spec!r}: use remote:HOST:PORT")
    return host, int(port)


class Connection:
    """One authenticated websocket to a policy server; `request` sends a message and returns
    the reply (raising ServiceError on a lost connection, RemoteError on an error reply)."""

    def __init__(
        self,
        host: str,
        port: int,
        token: str | None,
        retries: int = RETRIES,
        wait: float | None = None,
        reply_timeout: float = REPLY_TIMEOUT,
    ) -> None:
        self.host, self.port = host, port
        self.address = f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
        self.token = token
        self.retries = retries
        self.wait = wait  # first connection: keep trying this long (a policy still loading)
        self.reply_timeout = reply_timeout
        self.welcome: dict[str, Any] = {}
        self._ws: Any = None
        self.connect()

    def connect(self) -> None:
        from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidURI
        from websockets.sync.client import connect

        last: Exception | None = None
        host = f"[{self.host}]" if ":" in self.host else self.host
        deadline = time.monotonic() + (self.wait or 0.0)
        opening = min(10.0, self.reply_timeout)
        attempt = 0
        while True:
            if attempt:
                if attempt > self.retries and time.monotonic() > deadline:
                    raise ServiceError(
                        f"policy server {self.address}: cannot connect after {attempt}"
                        f" attempts ({type(last).__name__}: {last})"
                    )
                time.sleep(min(BACKOFF * 2 ** (attempt - 1), 1.0 if self.wait else MAX_BACKOFF))
            attempt += 1
            ws = None
            try:
                ws = connect(
                    f"ws://{host}:{self.port}",
                    max_size=wire.DEFAULT_MAX_MESSAGE,
                    compression=None,
                    open_timeout=opening,
                    close_timeout=2,
                    ping_interval=PING_INTERVAL,
                    ping_timeout=PING_TIMEOUT,
                ).__enter__()  # a long-lived connection, closed in close()
                challenge = wire.decode(ws.recv(timeout=opening))
                break
            except (OSError, TimeoutError, InvalidHandshake, InvalidURI, ConnectionClosed) as exc:
                last = exc  # not listening yet, or dropped before the hello: try again
                if ws is not None:
                    ws.close()
            except wire.ProtocolError as exc:
                if ws is not None:
                    ws.close()
                raise ServiceError(f"policy server {self.address}: {exc}") from None
        self.wait = None  # reconnections later use the bounded retries
        self._ws = ws
        if challenge["type"] == "error":
            self.close()
            raise Unauthorized(
                f"policy server {self.address} refused us: {challenge.get('error')} (does it"
                f" speak protocol {wire.PROTOCOL_VERSION}?)"
            )
        nonce = challenge.get("nonce")
        if challenge["type"] != "challenge" or not isinstance(nonce, bytes):
            self.close()
            raise ServiceError(
                f"policy server {self.address}: expected a challenge, got {challenge['type']!r}"
                f" (is it an evalharness policy server of protocol {wire.PROTOCOL_VERSION}?)"
            )
        try:
            key = wire.check_token(self.token or "")
        except ValueError:
            key = (self.token or "").encode("utf-8", errors="replace")  # refused by the server
        hello = {
            "type": "hello",
            "protocol": wire.PROTOCOL_VERSION,
            "proof": wire.proof(key, nonce),
        }
        reply = self._exchange(hello)
        if reply["type"] == "error":
            self.close()
            hint = "" if self.token else f" (set {TOKEN_ENV} to the token `serve` printed)"
            raise Unauthorized(f"policy server {self.address} refused us: {reply['error']}{hint}")
        if reply["type"] != "welcome":
            self.close()
            raise ServiceError(f"policy server {self.address}: unexpected reply {reply['type']!r}")
        self.welcome = reply

    def _exchange(self, message: dict[str, Any]) -> dict[str, Any]:
        """Send `message` and return its reply; `wait` frames (a reset queued for a busy
        policy) restart the reply timeout."""
        from websockets.exceptions import ConnectionClosed

        if self._ws is None:
            raise ServiceError(f"policy server {self.address}: connection lost")
        try:
            self._ws.send(wire.encode(message))
            while True:
                reply = wire.decode(self._ws.recv(timeout=self.reply_timeout))
                if reply["type"] != "wait":
                    return reply
        except TimeoutError:
            self.close()  # a reply that comes later would answer the next request
            raise ServiceError(
                f"policy server {self.address}: no reply in {self.reply_timeout:g} s"
                " (--reply-timeout)"
            ) from None
        except (ConnectionClosed, OSError, wire.ProtocolError) as exc:
            self._ws = None
            raise ServiceError(
                f"policy server {self.address}: connection lost ({type(exc).__name__}: {exc})"
            ) from None

    def request(self, message: dict[str, Any], expect: str) -> dict[str, Any]:
        reply = self._exchange(message)
        if reply["type"] == "error":
            raise RemoteError(str(reply.get("error")))
        if reply["type"] != expect:
            raise ServiceError(
                f"policy server {self.address}: expected {expect!r}, got {reply['type']!r}"
            )
        return reply

    @property
    def alive(self) -> bool:
        return self._ws is not None

    def close(self) -> None:
        if self._ws is not None:
            try:
                self._ws.close()
            except Exception:
                pass
            self._ws = None


class RemoteError(RuntimeError):
    """The served policy raised; the text is the server's."""


def _key(ctx: TrialContext) -> str:
    return f"{ctx.suite}/{ctx.task}/{ctx.episode}/{ctx.trial}#{ctx.noise_seed}"


class RemotePolicy:
    """The Policy contract, served by a policy server (see the module doc)."""

    def __init__(
        self,
        spec: str,
        token: str | None = None,
        wait: float | None = None,
        reply_timeout: float = REPLY_TIMEOUT,
    ) -> None:
        host, port = parse_address(spec)
        token = token if token is not None else os.getenv(TOKEN_ENV)
        self.conn = Connection(host, port, token, wait=wait, reply_timeout=reply_timeout)
        self._trial: str | None = None
        self._latency_log = os.environ.get(LATENCY_ENV)
        self.latencies: list[float] = []  # act round trips (s), kept when LATENCY_ENV is set

    @property
    def identity(self) -> dict[str, Any]:
        """The served policy's identity and the server's batching, from the handshake."""
        return {
            "served": dict(self.conn.welcome.get("policy") or {}),
            "protocol": self.conn.welcome.get("protocol"),
            "batching": dict(self.conn.welcome.get("batching") or {}),
        }

    def validate(self, adapter: str, tasks: tuple[str, ...]) -> None:
        try:
            self.conn.request({"type": "validate", "adapter": adapter, "tasks": list(tasks)}, "ok")
        except RemoteError as exc:
            raise EvalHarnessError(f"the served policy refuses this run: {exc}") from None

    def reset(self, ctx: TrialContext) -> None:
        trial = _key(ctx)
        message = {"type": "reset", "trial": trial, "ctx": wire.encode_context(ctx)}
        if not self.conn.alive:
            self.conn.connect()
        try:
            self.conn.request(message, "ok")
        except ServiceError:  # a connection that broke between trials: make it again
            self.conn.connect()
            self.conn.request(message, "ok")
        self._trial = trial

    def act(self, obs: Any) -> np.ndarray:
        if self._trial is None:
            raise RuntimeError("reset() must be called before act()")
        started = time.perf_counter()
        try:
            reply = self.conn.request({"type": "act", "trial": self._trial, "obs": obs}, "action")
            if self._latency_log:
                self.latencies.append(time.perf_counter() - started)
        except RemoteError:
            self.abort()
            raise
        action: np.ndarray = reply["action"]
        return action

    def trial_metrics(self) -> dict[str, float]:
        if self._trial is None:
            return {}
        trial, self._trial = self._trial, None
        reply = self.conn.request({"type": "end", "trial": trial}, "metrics")
        return {str(k): float(v) for k, v in reply["metrics"].items()}

    def abort(self) -> None:
        """The trial ended in error: release it on the server (best effort)."""
        trial, self._trial = self._trial, None
        if trial is not None and self.conn.alive:
            try:
                self.conn.request({"type": "end", "trial": trial}, "metrics")
            except Exception:
                pass

    def stats(self) -> dict[str, Any]:
        return self.conn.request({"type": "stats"}, "stats")

    def close(self) -> None:
        self.conn.close()
        if self._latency_log and self.latencies:
            with open(self._latency_log, "a") as fh:
                fh.write("".join(f"{x:.7f}\n" for x in self.latencies))
