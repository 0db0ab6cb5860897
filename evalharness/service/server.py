"""The policy server: one policy (or a few instances of it), many simulator workers, batching.

One asyncio event loop accepts websocket connections (one per simulator worker) and keeps, per
connection, the trial it has open. Each policy instance runs on its own dedicated thread, so it
is never called concurrently and the event loop keeps serving while it computes.

* A policy with ``act_batch`` (see `policies.BatchPolicy`) gets batches: the batcher takes the
  first waiting `act`, then waits up to ``max_wait_ms`` for more, and stops early once every
  open trial is waiting (nobody else can send) or ``max_batch`` is reached. Each trial keeps its
  own context (its own noise generator) and state dict, so batching cannot change its actions.
* A policy without it is driven trial by trial, as in-process: ``reset(ctx)``, ``act(obs)``
  per request, ``trial_metrics()`` at the end. Its per-trial state lives in the instance, so a
  trial owns one instance from `reset` to `end`; with ``instances`` > 1 (each built once) that
  many trials run at a time, and the others wait in order (their `reset` gets a ``wait`` frame
  every `WAIT_EVERY` seconds). A trial owner silent for ``idle_timeout`` seconds loses its
  instance (its next request is an error reply, which its client records as the trial's error).

Security and availability (an attacker who can reach the port but has no token):

* The server binds loopback unless told otherwise (the CLI refuses a non-loopback host without
  --allow-remote). Requests with a browser ``Origin`` header are refused at the handshake.
* Until its welcome a connection may send one frame of at most `wire.HELLO_MAX` bytes, decoded
  with small limits and no array hook, within `HELLO_TIMEOUT` seconds of connecting; the hello
  carries an HMAC proof over a fresh nonce (challenge-response: the token never crosses the wire
  and a captured hello cannot be replayed), compared in constant time. Failed hellos are logged
  (never the token) and answered more slowly each time from the same address.
* At most ``max_pending`` connections may wait for their hello (the oldest is dropped to admit a
  new one) and at most ``max_connections`` be open; refusals are one log line, never a
  traceback. A connection whose unread output passes `WRITE_CAP` (a client that never reads its
  pongs or replies) is aborted; every request yields the loop before the next one.
* After the welcome frames are bounded by ``max_message`` and every decode by element counts
  (`wire.decode`); frames over `LARGE_FRAME` bytes are decoded off the event loop. Pings every
  `PING_INTERVAL` seconds find dead peers (a half-open TCP connection), whose trials are dropped.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import itertools
import logging
import queue
import secrets
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from evalharness.errors import EvalHarnessError
from evalharness.policies import ActRequest, TrialContext
from evalharness.service import protocol as wire

HELLO_TIMEOUT = 5.0  # seconds from the TCP connection to the hello (the HTTP handshake included)
IDLE_TIMEOUT = 60.0  # seconds a trial owner of a non-batched policy may stay silent
WAIT_EVERY = 2.0  # seconds between `wait` frames to a reset queued for a busy policy
PING_INTERVAL, PING_TIMEOUT = 10.0, 20.0
WRITE_CAP = 8 << 20  # bytes of unread output after which a connection is aborted
LARGE_FRAME = 256 << 10  # bytes from which a frame is decoded on a worker thread
MAX_CONNECTIONS = 256
MAX_PENDING = 32  # connections that have not yet sent their hello
FAILURE_MEMORY = 60.0  # seconds a failed hello counts against its address

_QUIET = logging.getLogger("evalharness.service.websockets")  # websockets' own logging: off
_QUIET.addHandler(logging.NullHandler())
_QUIET.propagate = False


def _stderr(line: str) -> None:
    print(f"serve: {line}", file=sys.stderr, flush=True)


class _PolicyThread:
    """One daemon thread that runs a policy's calls in order. Daemon: a policy that hangs
    cannot keep the server process alive once it is told to stop."""

    def __init__(self) -> None:
        self._jobs: queue.SimpleQueue[Any] = queue.SimpleQueue()
        threading.Thread(target=self._run, daemon=True, name="policy").start()

    def _run(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            fn, args, loop, future = job
            try:
                result = fn(*args)
            except BaseException as exc:
                _call_soon(loop, future, None, exc)
            else:
                _call_soon(loop, future, result, None)

    def submit(self, fn: Callable[..., Any], *args: Any) -> asyncio.Future[Any]:
        loop = asyncio.get_running_loop()
        future: asyncio.Future[Any] = loop.create_future()
        self._jobs.put((fn, args, loop, future))
        return future

    def shutdown(self) -> None:
        self._jobs.put(None)


def _call_soon(loop: Any, future: Any, result: Any, exc: BaseException | None) -> None:
    with contextlib.suppress(RuntimeError):  # the loop is closed: the server has stopped
        loop.call_soon_threadsafe(_settle, future, result, exc)


def _settle(future: asyncio.Future[Any], result: Any, exc: BaseException | None) -> None:
    if future.done():  # its requester is gone
        return
    if exc is not None:
        future.set_exception(exc)
    else:
        future.set_result(result)


@dataclass
class _Instance:
    """One built copy of a non-batched policy, its thread, and the trial that owns it."""

    index: int
    policy: Any
    thread: _PolicyThread = field(default_factory=_PolicyThread)
    owner: tuple[int, str] | None = None


@dataclass
class _Trial:
    ctx: TrialContext
    state: dict[str, Any] = field(default_factory=dict)
    instance: _Instance | None = None  # non-batched: the instance this trial owns
    seen: float = field(default_factory=time.monotonic)  # its last request or reply
    busy: bool = False  # a request of this trial is being answered


@dataclass
class _Pending:
    trial: _Trial
    obs: Any
    future: asyncio.Future[np.ndarray]


@dataclass
class Stats:
    """What the server measured (reported by the `stats` request; benchmarks read it).
    `batches` counts policy calls that produced actions (act_batch, or act of a non-batched
    policy), `requests` the act requests they answered, `trials` the trials reset."""

    batches: int = 0
    requests: int = 0
    trials: int = 0
    max_batch_seen: int = 0
    connections: int = 0
    rejected: int = 0
    refused: int = 0  # connections refused or dropped by the connection limits
    released: int = 0  # trials whose owner was silent past the idle limit
    policy_seconds: float = 0.0  # policy time, summed over batches

    def add_batch(self, size: int, seconds: float) -> None:
        self.batches += 1
        self.requests += size
        self.max_batch_seen = max(self.max_batch_seen, size)
        self.policy_seconds += seconds

    def to_json(self) -> dict[str, Any]:
        return {
            "batches": self.batches,
            "requests": self.requests,
            "trials": self.trials,
            "mean_batch": self.requests / self.batches if self.batches else 0.0,
            "max_batch": self.max_batch_seen,
            "connections": self.connections,
            "rejected": self.rejected,
            "refused": self.refused,
            "released": self.released,
            "policy_seconds": self.policy_seconds,
        }


def _raise_limit(ws: Any, size: int) -> None:
    """The frame limit of an authenticated connection (websockets reads it per frame)."""
    protocol = ws.protocol
    if hasattr(protocol, "max_message_size"):  # websockets >= 15
        protocol.max_message_size = size
    else:
        protocol.max_size = size


def _peer(transport: Any) -> str:
    name = transport.get_extra_info("peername") if transport is not None else None
    if isinstance(name, tuple) and len(name) >= 2:
        host = str(name[0])
        return f"[{host}]:{name[1]}" if ":" in host else f"{host}:{name[1]}"
    return "?"


class _Gate:
    """The connection limits (see the module doc), counted from the TCP connection on."""

    def __init__(self, stats: Stats, max_connections: int, max_pending: int, log: Any) -> None:
        self.stats, self.log = stats, log
        self.max_connections, self.max_pending = max_connections, max_pending
        self.pending: dict[Any, float] = {}  # in arrival order
        self.admitted: set[Any] = set()

    def admit(self, conn: Any) -> None:
        full = len(self.pending) + len(self.admitted) >= self.max_connections
        if full or len(self.pending) >= self.max_pending:
            if not self.pending:
                self.stats.refused += 1
                self.log(
                    f"refused a connection from {_peer(conn.transport)}: {len(self.admitted)}"
                    f" clients connected (--max-connections {self.max_connections})"
                )
                conn.transport.abort()
                return
            oldest, since = next(iter(self.pending.items()))
            del self.pending[oldest]
            self.stats.refused += 1
            self.log(
                f"dropped a connection from {_peer(oldest.transport)} that sent no hello in"
                f" {time.monotonic() - since:.1f} s, to admit a new one (at most"
                f" {min(self.max_pending, self.max_connections)} may wait for their hello)"
            )
            oldest.transport.abort()
        self.pending[conn] = time.monotonic()

    def authenticated(self, conn: Any) -> None:
        self.pending.pop(conn, None)
        self.admitted.add(conn)

    def forget(self, conn: Any) -> None:
        self.pending.pop(conn, None)
        self.admitted.discard(conn)


class PolicyServer:
    """Serve `policy` (built once by the caller; `instances`: further built copies of it, for a
    policy without act_batch) to authenticated websocket clients."""

    def __init__(
        self,
        policy: Any,
        identity: dict[str, Any],
        token: str,
        max_batch: int = 16,
        max_wait_ms: float = 0.0,
        max_message: int = wire.DEFAULT_MAX_MESSAGE,
        *,
        instances: Sequence[Any] = (),
        max_connections: int = MAX_CONNECTIONS,
        max_pending: int = MAX_PENDING,
        idle_timeout: float = IDLE_TIMEOUT,
        log: Callable[[str], None] = _stderr,
    ) -> None:
        self.policy = policy
        self.identity = identity
        self._token = wire.check_token(token)
        self.max_batch = max_batch
        self.max_wait = max_wait_ms / 1000
        self.max_message = max_message
        self.batched = callable(getattr(policy, "act_batch", None))
        if self.batched and instances:
            raise EvalHarnessError(
                "--instances is for a policy without act_batch (a batched policy serves every"
                " worker from one instance)"
            )
        self.idle_timeout = idle_timeout
        self.log = log
        self.stats = Stats()
        self._gate = _Gate(self.stats, max_connections, max_pending, log)
        self._instances = [_Instance(i, p) for i, p in enumerate([policy, *instances])]
        self._queue: asyncio.Queue[_Pending] = asyncio.Queue()
        self._open: dict[tuple[int, str], _Trial] = {}
        self._released: dict[tuple[int, str], str] = {}  # trials taken from a silent owner
        self._waiters: deque[tuple[tuple[int, str], asyncio.Future[_Instance]]] = deque()
        self._failures: dict[str, tuple[int, float]] = {}  # failed hellos per peer address
        self._ids = itertools.count()

    @property
    def n_instances(self) -> int:
        return len(self._instances)

    async def _call(self, instance: _Instance, fn: Callable[..., Any], *args: Any) -> Any:
        return await instance.thread.submit(fn, *args)

    # -- connections -------------------------------------------------------------------------

    async def handle(self, ws: Any) -> None:
        """One client connection: authenticate, then answer requests in order."""
        conn = next(self._ids)
        try:
            if not await self._authenticate(ws):
                self.stats.rejected += 1
                return
            self.stats.connections += 1
            async for frame in ws:
                try:
                    message = await self._decode(frame)
                    reply = await self._dispatch(conn, message, ws)
                except wire.ProtocolError as exc:
                    await ws.send(wire.error(f"bad frame: {exc}"))
                    return  # a client that speaks garbage loses its connection, nobody else
                except EvalHarnessError as exc:  # the policy refused (validate), a released trial
                    reply = {"type": "error", "error": str(exc)}
                except Exception as exc:  # the policy raised: the trial records it
                    reply = {"type": "error", "error": f"{type(exc).__name__}: {exc}"}
                await ws.send(wire.encode(reply))
                await asyncio.sleep(0)  # pipelined requests: let every other client in
        except Exception:  # connection lost mid-request, oversized frame, ...: drop the client
            pass
        finally:
            self._drop(conn)

    async def _decode(self, frame: Any) -> dict[str, Any]:
        if isinstance(frame, bytes) and len(frame) > LARGE_FRAME:
            return await asyncio.to_thread(wire.decode, frame, self.max_message)
        return wire.decode(frame, self.max_message)

    async def _authenticate(self, ws: Any) -> bool:
        peer = _peer(ws.transport)
        nonce = secrets.token_bytes(wire.NONCE_BYTES)
        try:
            challenge = {"type": "challenge", "protocol": wire.PROTOCOL_VERSION, "nonce": nonce}
            await ws.send(wire.encode(challenge))
            opened = getattr(ws, "opened_at", time.monotonic())
            left = max(0.1, HELLO_TIMEOUT - (time.monotonic() - opened))
            frame = await asyncio.wait_for(ws.recv(), left)
            hello = wire.decode_hello(frame)
        except TimeoutError:
            return await self._refuse(ws, peer, f"no hello within {HELLO_TIMEOUT:g} s")
        except wire.ProtocolError as exc:
            return await self._refuse(ws, peer, f"expected a hello frame: {exc}")
        except Exception:  # the peer went away
            return False
        if hello.get("type") != "hello":
            return await self._refuse(ws, peer, f"expected a hello frame, got {hello['type']!r}")
        if hello.get("protocol") != wire.PROTOCOL_VERSION:
            return await self._refuse(
                ws,
                peer,
                f"protocol version {hello.get('protocol')!r} not supported (this server speaks"
                f" {wire.PROTOCOL_VERSION}: upgrade the client)",
            )
        given = hello.get("proof")
        if not isinstance(given, bytes) or not hmac.compare_digest(
            given, wire.proof(self._token, nonce)
        ):
            return await self._refuse(ws, peer, "unauthorized: bad or missing token", slow=True)
        self._gate.authenticated(ws)
        _raise_limit(ws, self.max_message)  # read at the start of the next frame
        await ws.send(
            wire.encode(
                {
                    "type": "welcome",
                    "protocol": wire.PROTOCOL_VERSION,
                    "policy": self.identity,
                    "batching": {
                        "batched": self.batched,
                        "max_batch": self.max_batch,
                        "max_wait_ms": self.max_wait * 1000,
                        "instances": 1 if self.batched else self.n_instances,
                    },
                    "max_message": self.max_message,
                }
            )
        )
        return True

    async def _refuse(self, ws: Any, peer: str, reason: str, slow: bool = False) -> bool:
        """Log the failed hello, answer it (later each time from an address that keeps
        failing), and abort the connection."""
        if slow:
            host = peer.rpartition(":")[0]
            count, last = self._failures.get(host, (0, 0.0))
            now = time.monotonic()
            count = 1 if now - last > FAILURE_MEMORY else count + 1
            if len(self._failures) > 4096:
                self._failures.clear()
            self._failures[host] = (count, now)
            self.log(f"refused a hello from {peer}: {reason} (failure {count} from this address)")
            await asyncio.sleep(min(2.0, 0.05 * 2 ** (count - 1)))
        else:
            self.log(f"refused a hello from {peer}: {reason}")
        with contextlib.suppress(Exception):
            await asyncio.wait_for(ws.send(wire.error(reason)), 1.0)
        ws.transport.abort()
        return False

    def _drop(self, conn: int) -> None:
        for key in [k for k in self._open if k[0] == conn]:
            self._close_trial(self._open.pop(key))
        for key in [k for k in self._released if k[0] == conn]:
            del self._released[key]

    def _close_trial(self, trial: _Trial) -> None:
        if trial.instance is not None:
            self._release(trial.instance)
            trial.instance = None

    # -- non-batched instances ---------------------------------------------------------------

    async def _acquire(self, key: tuple[int, str], ws: Any) -> _Instance:
        """A free instance for trial `key`, in arrival order; `wait` frames meanwhile."""
        for instance in self._instances:
            if instance.owner is None and not self._waiters:
                instance.owner = key
                return instance
        future: asyncio.Future[_Instance] = asyncio.get_running_loop().create_future()
        self._waiters.append((key, future))
        try:
            while True:
                try:
                    return await asyncio.wait_for(asyncio.shield(future), WAIT_EVERY)
                except TimeoutError:
                    await ws.send(wire.encode({"type": "wait"}))
        except BaseException:
            if future.done() and not future.cancelled():
                self._release(future.result())  # handed over as this request was leaving
            else:
                future.cancel()
            raise

    def _release(self, instance: _Instance) -> None:
        instance.owner = None
        while self._waiters:
            key, future = self._waiters.popleft()
            if not future.done():
                instance.owner = key
                future.set_result(instance)
                return

    async def idle_watch(self) -> None:
        """Forever: take its instance from a trial whose client has been silent too long."""
        while True:
            await asyncio.sleep(min(1.0, self.idle_timeout / 4))
            now = time.monotonic()
            for key, trial in list(self._open.items()):
                if trial.instance is None or trial.busy or now - trial.seen < self.idle_timeout:
                    continue
                del self._open[key]
                self._close_trial(trial)
                self.stats.released += 1
                self._released[key] = (
                    f"trial {key[1]!r} was released: its client sent nothing for"
                    f" {self.idle_timeout:g} s (the server's --idle-timeout)"
                )
                self.log(self._released[key])

    # -- requests ----------------------------------------------------------------------------

    async def _dispatch(self, conn: int, message: dict[str, Any], ws: Any) -> dict[str, Any]:
        kind = message["type"]
        if kind == "act":
            trial = self._trial(conn, message)
            trial.busy = True
            try:
                if self.batched:
                    future = asyncio.get_running_loop().create_future()
                    await self._queue.put(_Pending(trial, message.get("obs"), future))
                    action = await future
                else:
                    instance = trial.instance
                    assert instance is not None
                    started = time.perf_counter()
                    action = await self._call(instance, instance.policy.act, message.get("obs"))
                    self.stats.add_batch(1, time.perf_counter() - started)
            finally:
                trial.busy, trial.seen = False, time.monotonic()
            return {"type": "action", "action": np.asarray(action)}
        if kind == "reset":
            key = (conn, self._key(message))
            ctx = wire.decode_context(message.get("ctx"))
            for earlier in [k for k in self._open if k[0] == conn]:
                await self._end(earlier)  # a connection runs one trial at a time
            self._released.pop(key, None)
            trial = _Trial(ctx)
            if not self.batched:
                instance = await self._acquire(key, ws)
                try:
                    await self._call(instance, instance.policy.reset, ctx)
                except BaseException:
                    self._release(instance)
                    raise
                trial.instance = instance
            trial.seen = time.monotonic()
            self._open[key] = trial
            self.stats.trials += 1
            return {"type": "ok"}
        if kind == "end":
            key = (conn, self._key(message))
            if key in self._released:
                raise EvalHarnessError(self._released.pop(key))
            if key not in self._open:
                raise wire.ProtocolError(f"trial {key[1]!r} is not open")
            return {"type": "metrics", "metrics": await self._end(key)}
        if kind == "validate":
            validate = getattr(self.policy, "validate", None)
            if callable(validate):
                tasks = tuple(str(t) for t in message.get("tasks") or ())
                await self._call(self._instances[0], validate, str(message.get("adapter")), tasks)
            return {"type": "ok"}
        if kind == "stats":
            return {"type": "stats", **self.stats.to_json()}
        raise wire.ProtocolError(f"unknown request type {kind!r}")

    @staticmethod
    def _key(message: dict[str, Any]) -> str:
        key = message.get("trial")
        if not isinstance(key, str) or not key:
            raise wire.ProtocolError("request needs a 'trial' key string")
        return key

    def _trial(self, conn: int, message: dict[str, Any]) -> _Trial:
        key = (conn, self._key(message))
        if key in self._released:
            raise EvalHarnessError(self._released[key])
        if key not in self._open:
            raise wire.ProtocolError(f"trial {key[1]!r} is not open (send reset first)")
        return self._open[key]

    async def _end(self, key: tuple[int, str]) -> dict[str, float]:
        trial = self._open.pop(key)
        try:
            if self.batched:
                end = getattr(self.policy, "end_trial", None)
                metrics = (
                    await self._call(self._instances[0], end, trial.ctx, trial.state)
                    if callable(end)
                    else {}
                )
            else:
                assert trial.instance is not None
                extra = getattr(trial.instance.policy, "trial_metrics", None)
                metrics = await self._call(trial.instance, extra) if callable(extra) else {}
        finally:
            self._close_trial(trial)
        return {str(k): float(v) for k, v in (metrics or {}).items()}

    # -- batching ----------------------------------------------------------------------------

    async def batcher(self) -> None:
        """Forever: collect a batch of `act` requests and answer it (see the module doc)."""
        loop = asyncio.get_running_loop()
        while True:
            batch = [await self._queue.get()]
            deadline = loop.time() + self.max_wait
            while len(batch) < self.max_batch and len(batch) < len(self._open):
                try:
                    batch.append(self._queue.get_nowait())
                    continue
                except asyncio.QueueEmpty:
                    pass
                remaining = deadline - loop.time()
                if remaining <= 0:
                    break
                try:
                    batch.append(await asyncio.wait_for(self._queue.get(), remaining))
                except TimeoutError:
                    break
            batch = [p for p in batch if not p.future.done()]
            if not batch:
                continue
            started = time.perf_counter()
            requests = [ActRequest(p.trial.ctx, p.obs, p.trial.state) for p in batch]
            try:
                actions = await self._call(self._instances[0], self.policy.act_batch, requests)
                if len(actions) != len(batch):
                    raise RuntimeError(
                        f"act_batch returned {len(actions)} actions for {len(batch)} requests"
                    )
            except Exception as exc:
                for p in batch:
                    if not p.future.done():
                        p.future.set_exception(exc)
                continue
            self.stats.add_batch(len(batch), time.perf_counter() - started)
            for p, action in zip(batch, actions, strict=True):
                if not p.future.done():
                    p.future.set_result(action)

    def _connection_class(self) -> Any:
        from websockets.asyncio.server import ServerConnection

        gate, log = self._gate, self.log

        class Guarded(ServerConnection):
            """Counted from the TCP connection on; aborted when its unread output grows."""

            def connection_made(self, transport: Any) -> None:
                self.opened_at = time.monotonic()  # the hello is due HELLO_TIMEOUT from here
                super().connection_made(transport)
                gate.admit(self)

            def connection_lost(self, exc: Exception | None) -> None:
                gate.forget(self)
                super().connection_lost(exc)

            def data_received(self, data: bytes) -> None:
                super().data_received(data)
                if self.transport.get_write_buffer_size() > WRITE_CAP:
                    log(
                        f"aborted the connection from {_peer(self.transport)}: it does not read"
                        f" what it is sent ({WRITE_CAP >> 20} MiB unread)"
                    )
                    self.transport.abort()

        return Guarded

    async def serve_forever(
        self,
        host: str | None,
        port: int,
        ready: Callable[[int], None] = lambda port: None,
        *,
        sock: Any = None,
        stop: asyncio.Event | None = None,
    ) -> None:
        """Listen on host:port (0: any free port) or on the bound socket `sock`, call
        `ready(port)`, serve until cancelled or until `stop` is set; then close every
        connection with code 1001 (going away) and stop the policy threads."""
        loop = asyncio.get_running_loop()
        last = [0.0]

        def on_loop_error(loop: Any, context: dict[str, Any]) -> None:  # one line, at most 1/s
            if time.monotonic() - last[0] >= 1.0:
                last[0] = time.monotonic()
                exc = context.get("exception")
                self.log(f"{context.get('message')}{f': {exc}' if exc else ''}")

        loop.set_exception_handler(on_loop_error)
        tasks = [asyncio.create_task(self.batcher()), asyncio.create_task(self.idle_watch())]
        try:
            await self._serve(ready, sock, stop, host, port)
        finally:
            for task in tasks:
                task.cancel()
            for instance in self._instances:
                instance.thread.shutdown()

    async def _serve(
        self,
        ready: Callable[[int], None],
        sock: Any,
        stop: asyncio.Event | None,
        host: str | None,
        port: int,
    ) -> None:
        from websockets.asyncio.server import serve

        where: dict[str, Any] = {"sock": sock} if sock is not None else {"host": host, "port": port}
        server = await serve(
            self.handle,
            max_size=wire.HELLO_MAX,  # until the welcome; then max_message (see _authenticate)
            max_queue=2,
            compression=None,
            origins=[None],  # browsers send an Origin: refused with 403
            open_timeout=HELLO_TIMEOUT,
            ping_interval=PING_INTERVAL,
            ping_timeout=PING_TIMEOUT,
            close_timeout=2,
            logger=_QUIET,
            create_connection=self._connection_class(),
            **where,
        )
        try:
            ready(int(next(iter(server.sockets)).getsockname()[1]))
            await (stop.wait() if stop is not None else asyncio.Future())
        finally:
            server.close(close_connections=True)  # code 1001 to every client
            with contextlib.suppress(TimeoutError):  # a handler stuck in a hung policy call
                await asyncio.wait_for(server.wait_closed(), 3.0)
