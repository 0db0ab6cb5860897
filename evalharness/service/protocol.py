"""The policy-service wire protocol, version 1: msgpack frames over a websocket.

Why this transport: a websocket is one long-lived, ordered, message-framed TCP connection per
simulator worker; it passes HTTP proxies and cluster ingresses, has mature asyncio servers, and is
what openpi's policy server uses. msgpack carries typed binary arrays without a schema compiler and
without pickle. ndarrays use openpi's encoding (a map ``{b"__ndarray__": True, b"data": <bytes>,
b"dtype": "<f8", b"shape": [..]}``; numpy scalars ``{b"__npgeneric__": True, b"data": x,
b"dtype": ..}``), so an openpi-style client or server can speak to ours with its own
``msgpack_numpy``. Object, void and other non-numeric dtypes are refused in both directions:
decoding a frame never executes code.

Every frame is one msgpack map with a ``"type"``. The client speaks first; the server answers
each request with exactly one reply, in order, on the same connection:

==========  ===================================================  ==============================
request     fields                                               reply
==========  ===================================================  ==============================
hello       protocol (1), token                                  welcome {protocol, policy,
                                                                 batching, max_message}
validate    adapter, tasks                                       ok
reset       trial (key string), ctx (see `encode_context`)       ok
act         trial, obs (any msgpack value; arrays as above)      action {action: ndarray}
end         trial                                                metrics {metrics: {str: float}}
stats       -                                                    stats {...} (benchmarks)
==========  ===================================================  ==============================

Any request can instead get ``error {error: str}``; a frame that fails authentication,
decoding or the size limit gets that reply and the connection is closed. ``welcome.policy`` is
the served policy's identity (spec, args, checkpoint, checkpoint digest, code identity): run files
record it. ``ctx`` carries the trial's key and both seeds; the server derives the trial's noise
generator from ``noise_seed`` exactly as an in-process run does (`seeding.generator`), so a
trial's actions do not depend on the transport or on which trials share its batch.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import msgpack
import numpy as np

from evalharness.policies import TrialContext
from evalharness.seeding import generator

PROTOCOL_VERSION = 1
DEFAULT_MAX_MESSAGE = 64 << 20  # bytes; camera images fit, a runaway frame does not
_NUMERIC_KINDS = frozenset("biuf?")


class ProtocolError(ValueError):
    """A frame that is not a valid message of this protocol."""


def _pack(obj: Any) -> Any:
    if isinstance(obj, np.ndarray | np.generic):
        if obj.dtype.kind not in _NUMERIC_KINDS:
            raise TypeError(f"cannot send arrays of dtype {obj.dtype} (numeric dtypes only)")
        if isinstance(obj, np.ndarray):
            return {  # tobytes() is C order; shape () stays 0-d (ascontiguousarray would not)
                b"__ndarray__": True,
                b"data": obj.tobytes(),
                b"dtype": obj.dtype.str,
                b"shape": list(obj.shape),
            }
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    if isinstance(obj, tuple):
        return list(obj)
    raise TypeError(f"cannot send a {type(obj).__name__}")


def _dtype(text: Any) -> np.dtype[Any]:
    if not isinstance(text, str | bytes):
        raise ProtocolError("array dtype must be a string")
    dtype = np.dtype(text if isinstance(text, str) else text.decode())
    if dtype.kind not in _NUMERIC_KINDS:
        raise ProtocolError(f"array dtype {dtype} is not numeric")
    return dtype


def _unpack(obj: dict[Any, Any]) -> Any:
    if b"__ndarray__" in obj:
        dtype = _dtype(obj.get(b"dtype"))
        shape, data = obj.get(b"shape"), obj.get(b"data")
        if not isinstance(data, bytes) or not isinstance(shape, list):
            raise ProtocolError("malformed array")
        if not all(isinstance(n, int) and n >= 0 for n in shape):
            raise ProtocolError("malformed array shape")
        if int(np.prod(shape, dtype=np.int64)) * dtype.itemsize != len(data):
            raise ProtocolError("array data does not match its shape and dtype")
        return np.frombuffer(data, dtype=dtype).reshape(tuple(shape)).copy()
    if b"__npgeneric__" in obj:
        return _dtype(obj.get(b"dtype")).type(obj.get(b"data"))
    return obj


def encode(message: Mapping[str, Any]) -> bytes:
    """One frame: the message as msgpack (arrays in openpi's encoding)."""
    return msgpack.packb(message, default=_pack, use_bin_type=True)


def decode(frame: bytes | str, max_size: int = DEFAULT_MAX_MESSAGE) -> dict[str, Any]:
    """Parse and check one frame; ProtocolError for anything that is not a message."""
    if not isinstance(frame, bytes):
        raise ProtocolError("frames are binary msgpack, not text")
    if len(frame) > max_size:
        raise ProtocolError(f"frame of {len(frame)} bytes exceeds the limit of {max_size}")
    try:
        message = msgpack.unpackb(frame, object_hook=_unpack, raw=False, strict_map_key=False)
    except ProtocolError:
        raise
    except Exception as exc:  # msgpack raises many types for garbage
        raise ProtocolError(f"not a msgpack frame ({type(exc).__name__})") from None
    if not isinstance(message, dict) or not isinstance(message.get("type"), str):
        raise ProtocolError("a message is a map with a 'type'")
    return message


def encode_context(ctx: TrialContext, repeat: int = 0) -> dict[str, Any]:
    """The trial context as sent in `reset` (the noise generator travels as its seed)."""
    return {
        "suite": ctx.suite,
        "adapter": ctx.adapter,
        "task": ctx.task,
        "episode": ctx.episode,
        "trial": ctx.trial,
        "repeat": repeat,
        "instruction": ctx.instruction,
        "scene_seed": ctx.scene_seed,
        "noise_seed": ctx.noise_seed,
        "action_low": np.asarray(ctx.action_low, dtype=np.float64),
        "action_high": np.asarray(ctx.action_high, dtype=np.float64),
        "horizon": ctx.horizon,
        "options": dict(ctx.options),
    }


def decode_context(data: Any) -> TrialContext:
    """A TrialContext from `reset`'s ctx, with a fresh noise generator from its noise seed."""
    if not isinstance(data, dict):
        raise ProtocolError("ctx must be a map")
    try:
        low = np.asarray(data["action_low"], dtype=np.float64)
        high = np.asarray(data["action_high"], dtype=np.float64)
        ints = {k: int(data[k]) for k in ("episode", "trial", "scene_seed", "noise_seed")}
        if low.ndim != 1 or low.shape != high.shape or ints["noise_seed"] < 0:
            raise ProtocolError("ctx has malformed action bounds or seeds")
        return TrialContext(
            suite=str(data["suite"]),
            adapter=str(data["adapter"]),
            task=str(data["task"]),
            instruction=str(data.get("instruction", "")),
            noise=generator(ints["noise_seed"]),
            action_low=low,
            action_high=high,
            horizon=int(data["horizon"]),
            options=dict(data.get("options") or {}),
            **ints,
        )
    except ProtocolError:
        raise
    except (KeyError, TypeError, ValueError, OverflowError) as exc:
        raise ProtocolError(f"malformed ctx ({type(exc).__name__}: {exc})") from None


def error(text: str) -> bytes:
    return encode({"type": "error", "error": text})
