"""An openpi policy server written from openpi's published protocol, for the tests: no
evalharness import. openpi@15a9616: src/openpi/serving/websocket_policy_server.py (metadata
first, one observation dict per request, the action dict back, a text traceback then close on
an error, GET /healthz) and packages/openpi-client/src/openpi_client/msgpack_numpy.py (the
array encoding, copied below).

    python tests/openpi_server.py [--mode ok|garbage|short|shape|error|silent|text-metadata]
        [--record DIR] [--horizon H] [--action-dim D] [--port P] [--die-after N]

Prints its port on the first line of stdout. The policy is deterministic: every action of a
chunk is ``0.1 * tanh(state[:D])`` with the last component -1 (gripper open), so the same
observations give the same chunks. With --record, every element received is saved as
DIR/<connection>-<request>.npz (its arrays, and the prompt as `prompt`). With --die-after N
the process exits when request N + 1 arrives (a server that dies mid-run).
"""

from __future__ import annotations

import argparse
import asyncio
import functools
import http
import itertools
import os
import sys
import traceback
from pathlib import Path

import msgpack
import numpy as np
import websockets
import websockets.asyncio.server as _server


def pack_array(obj):
    if (isinstance(obj, (np.ndarray, np.generic))) and obj.dtype.kind in ("V", "O", "c"):
        raise ValueError(f"Unsupported dtype: {obj.dtype}")
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str,
                b"shape": obj.shape}  # fmt: skip
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    return obj


def unpack_array(obj):
    if b"__ndarray__" in obj:
        return np.ndarray(buffer=obj[b"data"], dtype=np.dtype(obj[b"dtype"]), shape=obj[b"shape"])
    if b"__npgeneric__" in obj:
        return np.dtype(obj[b"dtype"]).type(obj[b"data"])
    return obj


Packer = functools.partial(msgpack.Packer, default=pack_array)
unpackb = functools.partial(msgpack.unpackb, object_hook=unpack_array)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--mode", default="ok")
    parser.add_argument("--record", type=Path)
    parser.add_argument("--horizon", type=int, default=10)
    parser.add_argument("--action-dim", type=int, default=7)
    parser.add_argument("--port", type=int, default=0)
    parser.add_argument("--die-after", type=int, default=None)  # requests; then the process exits
    args = parser.parse_args()
    connections = itertools.count()
    answered = itertools.count(1)

    def infer(obs: dict) -> dict:
        state = np.asarray(obs.get("observation/state", obs.get("state")), dtype=np.float64)
        d = args.action_dim
        action = np.zeros(d)
        action[: d - 1] = 0.1 * np.tanh(state.ravel()[: d - 1])
        action[-1] = -1.0
        horizon = 3 if args.mode == "short" else args.horizon
        if args.mode == "shape":
            return {"actions": np.zeros((horizon, d + 2))}
        return {"actions": np.tile(action, (horizon, 1))}

    async def handler(websocket):
        conn = next(connections)
        packer = Packer()
        if args.mode == "text-metadata":
            await websocket.send("not msgpack")
            return
        await websocket.send(packer.pack({"policy": "test-openpi-server", "action_horizon": 10}))
        for request in itertools.count():
            try:
                obs = unpackb(await websocket.recv())
                if args.record is not None:
                    arrays = {k.replace("/", "__"): v for k, v in obs.items() if k != "prompt"}
                    np.savez(args.record / f"{conn}-{request:05d}.npz", prompt=obs.get("prompt"),
                             **arrays)  # fmt: skip
                if args.mode == "silent":
                    await asyncio.sleep(3600)
                if args.mode == "garbage":
                    await websocket.send(b"\xc1\xc1 not msgpack")
                    continue
                if args.mode == "error":
                    raise RuntimeError("the model failed on purpose")
                action = infer(obs)
                action["server_timing"] = {"infer_ms": 0.0}
                if args.die_after is not None and next(answered) > args.die_after:
                    os._exit(0)  # the server dies with a request in flight (no close frame)
                await websocket.send(packer.pack(action))
            except websockets.ConnectionClosed:
                break
            except Exception:
                await websocket.send(traceback.format_exc())
                await websocket.close(code=1011, reason="Internal server error.")
                break

    def health(connection, request):
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        return None

    async def run():
        async with _server.serve(handler, "127.0.0.1", args.port, compression=None, max_size=None,
                                 process_request=health) as server:  # fmt: skip
            print(server.sockets[0].getsockname()[1], flush=True)
            await server.serve_forever()

    asyncio.run(run())


if __name__ == "__main__":
    sys.exit(main())
