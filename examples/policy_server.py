"""A policy server speaking evalharness's wire protocol 1, without evalharness. Swap `Policy`
for a GR00T or openpi model: load it once, turn `obs` into its inputs, draw its noise from `rng`
(seeded by the trial's noise seed: trials stay reproducible), return the action (chunk). Run:
EVALHARNESS_TOKEN=s python examples/policy_server.py 8000 & EVALHARNESS_TOKEN=s \
evalharness run --policy remote:127.0.0.1:8000 --suite smoke"""

import asyncio
import hmac
import os
import sys

import msgpack
import numpy as np
from websockets.asyncio.server import serve


def pack(obj):  # openpi's ndarray encoding
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str,
                b"shape": list(obj.shape)}  # fmt: skip
    raise TypeError(type(obj))


def unpack(obj):
    if b"__ndarray__" in obj:
        if np.dtype(obj[b"dtype"]).kind not in "biuf?":
            raise ValueError("numeric arrays only")
        return np.frombuffer(obj[b"data"], obj[b"dtype"]).reshape(tuple(obj[b"shape"]))
    return obj


class Policy:  # uniform random actions in the bounds, from the trial's own noise stream
    def act(self, obs, rng, low, high):
        return rng.uniform(low, high)


async def handler(ws, policy, token):
    trials = {}
    async for frame in ws:
        try:
            msg = msgpack.unpackb(frame, object_hook=unpack, raw=False, strict_map_key=False)
            kind = msg["type"]
            if kind == "hello":
                if not hmac.compare_digest(str(msg.get("token", "")), token):
                    await ws.send(msgpack.packb({"type": "error", "error": "unauthorized"}))
                    return
                reply = {"type": "welcome", "protocol": 1, "batching": {"batched": False},
                         "policy": {"spec": "examples/policy_server.py:Policy", "args": {},
                                    "checkpoint": None, "checkpoint_digest": None,
                                    "code": {"file": "policy_server.py"}}}  # fmt: skip
            elif kind == "reset":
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
                reply = {"type": "ok"}
            else:
                reply = {"type": "error", "error": f"unknown request {kind!r}"}
        except Exception as exc:  # a bad request gets an error reply; the server goes on
            reply = {"type": "error", "error": f"{type(exc).__name__}: {exc}"}
        await ws.send(msgpack.packb(reply, default=pack))


async def main(port):
    policy, token = Policy(), os.environ["EVALHARNESS_TOKEN"]
    async with serve(lambda ws: handler(ws, policy, token), "127.0.0.1", port, max_size=64 << 20):
        print(f"serving on ws://127.0.0.1:{port}", flush=True)
        await asyncio.Future()


if __name__ == "__main__":
    asyncio.run(main(int(sys.argv[1])))
