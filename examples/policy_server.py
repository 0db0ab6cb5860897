"""A policy server speaking evalharness's wire protocol 2, without evalharness. Swap `Policy`
for a GR00T or openpi model: load it once, turn `obs` into its inputs, draw its noise from `rng`
(seeded by the trial's noise seed: trials stay reproducible), return the action (chunk). Run:
export EVALHARNESS_TOKEN=a-long-secret-token; python examples/policy_server.py 8000 &
evalharness run --policy remote:127.0.0.1:8000 --suite smoke"""

import asyncio
import hashlib
import hmac
import os
import secrets
import sys

import msgpack
import numpy as np
from websockets.asyncio.server import serve

IDENTITY = {"spec": "examples/policy_server.py:Policy", "args": {}, "checkpoint": None,
            "checkpoint_digest": None, "code": {"file": "policy_server.py"}}  # fmt: skip


def pack(obj):  # openpi's ndarray encoding
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str,
                b"shape": list(obj.shape)}  # fmt: skip
    raise TypeError(type(obj))


def unpack(obj):
    if b"__ndarray__" in obj:
        assert np.dtype(obj[b"dtype"]).kind in "biuf?", "numeric arrays only"
        return np.frombuffer(obj[b"data"], obj[b"dtype"]).reshape(tuple(obj[b"shape"]))
    return obj


class Policy:  # uniform random actions in the bounds, from the trial's own noise stream
    def act(self, obs, rng, low, high): return rng.uniform(low, high)  # fmt: skip


async def handler(ws, policy, token):
    send = lambda m: ws.send(msgpack.packb(m, default=pack))  # noqa: E731
    nonce = secrets.token_bytes(32)  # challenge-response: the token never crosses the wire
    await send({"type": "challenge", "protocol": 2, "nonce": nonce})
    try:  # the first frame must be the hello, small, within 5 s, and prove the token
        hello = msgpack.unpackb(await asyncio.wait_for(ws.recv(), 5), max_bin_len=64)
        good = hmac.new(token, b"evalharness-hello-v2\0" + nonce, hashlib.sha256).digest()
        assert hello["type"] == "hello" and hmac.compare_digest(hello["proof"], good)
    except Exception:
        return await send({"type": "error", "error": "unauthorized"})  # then the socket closes
    ws.protocol.max_message_size = 16 << 20  # authenticated: observations may be large
    await send({"type": "welcome", "protocol": 2, "batching": {}, "policy": IDENTITY})
    trials = {}
    async for frame in ws:
        try:
            msg = msgpack.unpackb(frame, object_hook=unpack, raw=False, strict_map_key=False)
            kind = msg["type"]
            if kind == "reset" and len(trials) < 4:  # bounded (a client runs one at a time)
                ctx = msg["ctx"]
                rng = np.random.Generator(np.random.PCG64(ctx["noise_seed"]))
                trials[msg["trial"]] = (rng, ctx["action_low"], ctx["action_high"])
                reply = {"type": "ok"}
            elif kind == "act":
                rng, low, high = trials[msg["trial"]]
                action = policy.act(msg["obs"], rng, low, high)
                reply = {"type": "action", "action": np.asarray(action, dtype=np.float64)}
            elif kind == "end":
                trials.pop(msg["trial"], None)
                reply = {"type": "metrics", "metrics": {}}
            elif kind == "validate":  # refuse suites or tasks the model cannot act in here
                reply = {"type": "ok"}  # (with an error reply)
            else:
                reply = {"type": "error", "error": f"cannot serve request {kind!r} now"}
        except Exception as exc:  # a bad request gets an error reply; the server goes on
            reply = {"type": "error", "error": f"{type(exc).__name__}: {exc}"}
        await send(reply)


async def main(port):
    policy, token = Policy(), os.environ["EVALHARNESS_TOKEN"].encode()
    async with serve(lambda ws: handler(ws, policy, token), "127.0.0.1", port, max_size=4096):
        print(f"serving on ws://127.0.0.1:{port}", flush=True)
        await asyncio.Future()


if __name__ == "__main__":
    asyncio.run(main(int(sys.argv[1])))
