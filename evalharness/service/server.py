"""The policy server: one policy instance, many simulator workers, dynamic batching.

One asyncio event loop accepts websocket connections (one per simulator worker) and keeps, per
connection, the trials it has open. The policy itself runs on one dedicated thread, so it is
never called concurrently and the event loop keeps serving while it computes.

* A policy with ``act_batch`` (see `policies.BatchPolicy`) gets batches: the batcher takes the
  first waiting `act`, then waits up to ``max_wait_ms`` for more, and stops early once every
  open trial is waiting (nobody else can send) or ``max_batch`` is reached. Each trial keeps its
  own context (its own noise generator) and state dict, so batching cannot change its actions.
* A policy without it is driven trial by trial, as in-process: ``reset(ctx)``, ``act(obs)``
  per request, ``trial_metrics()`` at the end. Its per-trial state lives in the instance, so one
  trial owns the policy from `reset` to `end` and other trials wait for it (correct, but only
  batched policies serve workers in parallel).

Security: the server binds loopback unless told otherwise (the CLI refuses a non-loopback host
without --allow-remote), the first frame must be a `hello` with the token (compared in constant
time) within `HELLO_TIMEOUT` seconds, frames are size-limited and decoded without pickle, and a
bad frame costs only its own connection. A client that disappears mid-request loses its trials;
the server goes on.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import itertools
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from evalharness.errors import EvalHarnessError
from evalharness.policies import ActRequest, TrialContext
from evalharness.service import protocol as wire

HELLO_TIMEOUT = 10.0  # seconds a connection may take to authenticate


class _PolicyThread:
    """One daemon thread that runs the policy's calls in order. Daemon: a policy that hangs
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
                loop.call_soon_threadsafe(_settle, future, None, exc)
            else:
                loop.call_soon_threadsafe(_settle, future, result, None)

    def submit(self, fn: Callable[..., Any], *args: Any) -> asyncio.Future[Any]:
        loop = asyncio.get_running_loop()
        future: asyncio.Future[Any] = loop.create_future()
        self._jobs.put((fn, args, loop, future))
        return future

    def shutdown(self) -> None:
        self._jobs.put(None)


def _settle(future: asyncio.Future[Any], result: Any, exc: BaseException | None) -> None:
    if future.done():  # its requester is gone
        return
    if exc is not None:
        future.set_exception(exc)
    else:
        future.set_result(result)


@dataclass
class _Trial:
    ctx: TrialContext
    state: dict[str, Any] = field(default_factory=dict)


@dataclass
class _Pending:
    trial: _Trial
    obs: Any
    future: asyncio.Future[np.ndarray]


@dataclass
class Stats:
    """What the server measured (reported by the `stats` request; benchmarks read it)."""

    batches: int = 0
    requests: int = 0
    max_batch_seen: int = 0
    connections: int = 0
    rejected: int = 0
    act_seconds: list[float] = field(default_factory=list)  # policy time per batch

    def to_json(self) -> dict[str, Any]:
        return {
            "batches": self.batches,
            "requests": self.requests,
            "mean_batch": self.requests / self.batches if self.batches else 0.0,
            "max_batch": self.max_batch_seen,
            "connections": self.connections,
            "rejected": self.rejected,
            "policy_seconds": float(sum(self.act_seconds)),
        }


class PolicyServer:
    """Serve `policy` (built once by the caller) to authenticated websocket clients."""

    def __init__(
        self,
        policy: Any,
        identity: dict[str, Any],
        token: str,
        max_batch: int = 16,
        max_wait_ms: float = 0.0,
        max_message: int = wire.DEFAULT_MAX_MESSAGE,
    ) -> None:
        self.policy = policy
        self.identity = identity
        self.token = token
        self.max_batch = max_batch
        self.max_wait = max_wait_ms / 1000
        self.max_message = max_message
        self.batched = callable(getattr(policy, "act_batch", None))
        self.stats = Stats()
        self._thread = _PolicyThread()
        self._queue: asyncio.Queue[_Pending] = asyncio.Queue()
        self._open: dict[tuple[int, str], _Trial] = {}
        self._owner: tuple[int, str] | None = None  # trial driving a non-batched policy
        self._owner_free = asyncio.Event()
        self._owner_free.set()
        self._ids = itertools.count()

    async def _call(self, fn: Callable[..., Any], *args: Any) -> Any:
        return await self._thread.submit(fn, *args)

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
                    message = wire.decode(frame, self.max_message)
                    reply = await self._dispatch(conn, message)
                except wire.ProtocolError as exc:
                    await ws.send(wire.error(f"bad frame: {exc}"))
                    return  # a client that speaks garbage loses its connection, nobody else
                except EvalHarnessError as exc:  # the policy refused (validate)
                    reply = {"type": "error", "error": str(exc)}
                except Exception as exc:  # the policy raised: the trial records it
                    reply = {"type": "error", "error": f"{type(exc).__name__}: {exc}"}
                await ws.send(wire.encode(reply))
        except Exception:  # connection lost mid-request, oversized frame, ...: drop the client
            pass
        finally:
            await self._drop(conn)

    async def _authenticate(self, ws: Any) -> bool:
        try:
            frame = await asyncio.wait_for(ws.recv(), HELLO_TIMEOUT)
            hello = wire.decode(frame, self.max_message)
        except Exception as exc:
            with contextlib.suppress(Exception):
                await ws.send(wire.error(f"expected a hello frame: {exc}"))
            return False
        token = hello.get("token")
        good = isinstance(token, str) and hmac.compare_digest(
            token.encode("utf-8"), self.token.encode("utf-8")
        )
        if hello.get("type") != "hello" or not good:
            await ws.send(wire.error("unauthorized: bad or missing token"))
            return False
        if hello.get("protocol") != wire.PROTOCOL_VERSION:
            await ws.send(
                wire.error(
                    f"protocol version {hello.get('protocol')!r} not supported"
                    f" (this server speaks {wire.PROTOCOL_VERSION})"
                )
            )
            return False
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
                    },
                    "max_message": self.max_message,
                }
            )
        )
        return True

    async def _drop(self, conn: int) -> None:
        for key in [k for k in self._open if k[0] == conn]:
            del self._open[key]
            if self._owner == key:
                self._release()

    def _release(self) -> None:
        self._owner = None
        self._owner_free.set()

    # -- requests ----------------------------------------------------------------------------

    async def _dispatch(self, conn: int, message: dict[str, Any]) -> dict[str, Any]:
        kind = message["type"]
        if kind == "act":
            trial = self._trial(conn, message)
            if self.batched:
                future = asyncio.get_running_loop().create_future()
                await self._queue.put(_Pending(trial, message.get("obs"), future))
                action = await future
            else:
                action = await self._call(self.policy.act, message.get("obs"))
            return {"type": "action", "action": np.asarray(action)}
        if kind == "reset":
            key = (conn, self._key(message))
            ctx = wire.decode_context(message.get("ctx"))
            for earlier in [k for k in self._open if k[0] == conn]:
                await self._end(earlier)  # a connection runs one trial at a time
            if not self.batched:
                while self._owner is not None:
                    self._owner_free.clear()
                    await self._owner_free.wait()
                self._owner = key
                try:
                    await self._call(self.policy.reset, ctx)
                except BaseException:
                    self._release()
                    raise
            self._open[key] = _Trial(ctx)
            return {"type": "ok"}
        if kind == "end":
            key = (conn, self._key(message))
            if key not in self._open:
                raise wire.ProtocolError(f"trial {key[1]!r} is not open")
            return {"type": "metrics", "metrics": await self._end(key)}
        if kind == "validate":
            validate = getattr(self.policy, "validate", None)
            if callable(validate):
                tasks = tuple(str(t) for t in message.get("tasks") or ())
                await self._call(validate, str(message.get("adapter")), tasks)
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
        if key not in self._open:
            raise wire.ProtocolError(f"trial {key[1]!r} is not open (send reset first)")
        return self._open[key]

    async def _end(self, key: tuple[int, str]) -> dict[str, float]:
        trial = self._open.pop(key)
        try:
            if self.batched:
                end = getattr(self.policy, "end_trial", None)
                metrics = await self._call(end, trial.ctx, trial.state) if callable(end) else {}
            else:
                extra = getattr(self.policy, "trial_metrics", None)
                metrics = await self._call(extra) if callable(extra) else {}
        finally:
            if self._owner == key:
                self._release()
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
                actions = await self._call(self.policy.act_batch, requests)
                if len(actions) != len(batch):
                    raise RuntimeError(
                        f"act_batch returned {len(actions)} actions for {len(batch)} requests"
                    )
            except Exception as exc:
                for p in batch:
                    if not p.future.done():
                        p.future.set_exception(exc)
                continue
            finally:
                self.stats.act_seconds.append(time.perf_counter() - started)
            self.stats.batches += 1
            self.stats.requests += len(batch)
            self.stats.max_batch_seen = max(self.stats.max_batch_seen, len(batch))
            for p, action in zip(batch, actions, strict=True):
                if not p.future.done():
                    p.future.set_result(action)

    async def serve_forever(
        self, host: str, port: int, ready: Callable[[int], None] = lambda port: None
    ) -> None:
        """Listen on host:port (0: any free port), call `ready(port)`, serve until cancelled."""
        from websockets.asyncio.server import serve

        batcher = asyncio.create_task(self.batcher())
        try:
            async with serve(
                self.handle,
                host,
                port,
                max_size=self.max_message,
                compression=None,
                ping_interval=None,
            ) as server:
                bound = next(iter(server.sockets)).getsockname()[1]
                ready(int(bound))
                await asyncio.Future()  # until cancelled
        finally:
            batcher.cancel()
            self._thread.shutdown()
