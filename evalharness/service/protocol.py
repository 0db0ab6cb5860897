"""The policy-service wire protocol, version 2: msgpack frames over a websocket.

Why this transport: a websocket is one long-lived, ordered, message-framed TCP connection per
simulator worker; it passes HTTP proxies and cluster ingresses, has mature asyncio servers, and is
what openpi's policy server uses. msgpack carries typed binary arrays without a schema compiler and
without pickle. ndarrays use openpi's encoding (a map ``{b"__ndarray__": True, b"data": <bytes>,
b"dtype": "<f8", b"shape": [..]}``; numpy scalars ``{b"__npgeneric__": True, b"data": x,
b"dtype": ..}``), so an openpi-style client or server can speak to ours with its own
``msgpack_numpy``. Object, void and other non-numeric dtypes are refused in both directions:
decoding a frame never executes code.

Every frame is one msgpack map with a ``"type"``. The server speaks first, with a
``challenge {protocol: 2, nonce: <32 random bytes>}``; the client answers with a ``hello`` that
proves it knows the token without sending it (``proof`` = HMAC-SHA256 keyed by the token's UTF-8
bytes, of ``b"evalharness-hello-v2\\0" + nonce``; see `proof`), so a captured hello is worth
nothing on another connection. Then the server answers each request with exactly one reply, in
order, on the same connection (a `reset` waiting for a busy non-batched policy first gets
``wait`` frames, one every few seconds, which only say that the server is alive):

==========  ===================================================  ==============================
request     fields                                               reply
==========  ===================================================  ==============================
hello       protocol (2), proof                                  welcome {protocol, policy,
                                                                 batching, max_message}
validate    adapter, tasks                                       ok
reset       trial (key string), ctx (see `encode_context`)       ok
act         trial, obs (any msgpack value; arrays as above)      action {action: ndarray}
end         trial                                                metrics {metrics: {str: float}}
stats       -                                                    stats {...} (benchmarks)
==========  ===================================================  ==============================

Any request can instead get ``error {error: str}``; a frame that fails authentication or
decoding gets that reply and the connection is closed; an oversized frame closes it (code 1009)
without one. Until the welcome a
frame may hold at most `HELLO_MAX` bytes and is decoded by `decode_hello` (plain msgpack, small
length limits, no array hook); after it, frames are bounded by the server's ``max_message`` and
every decode by `MAX_ELEMENTS` container elements, `MAX_DIMS` dimensions and short dtype
strings. ``welcome.policy`` is the served policy's identity (spec, args, checkpoint, checkpoint
digest, code identity): run files record it. ``ctx`` carries the trial's key and both seeds;
the server derives the trial's noise generator from ``noise_seed`` exactly as an in-process run
does (`seeding.generator`), so a trial's actions do not depend on the transport or on which
trials share its batch.
"""

from __future__ import annotations

import hashlib
import hmac
import math
import re
from collections.abc import Mapping
from typing import Any

import msgpack
import numpy as np

from evalharness.policies import TrialContext
from evalharness.seeding import generator

PROTOCOL_VERSION = 2
DEFAULT_MAX_MESSAGE = 64 << 20  # bytes; camera images fit, a runaway frame does not
HELLO_MAX = 4096  # bytes of any frame before the welcome (a hello is ~100)
NONCE_BYTES = 32
MAX_ELEMENTS = 1 << 20  # list items + map entries in one decoded frame (arrays travel as bytes)
MAX_DIMS = 32
MIN_TOKEN = 16  # characters
_NUMERIC_KINDS = frozenset("biuf?")
_DTYPE = re.compile(r"[<>|=]?[?biuf][0-9]{0,2}")
_PROOF_CONTEXT = b"evalharness-hello-v2\0"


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
    if isinstance(text, bytes):
        text = text.decode("ascii", errors="replace")
    if not isinstance(text, str) or not _DTYPE.fullmatch(text):
        raise ProtocolError("array dtype must be a short numeric dtype string such as '<f4'")
    dtype = np.dtype(text)
    if dtype.kind not in _NUMERIC_KINDS:
        raise ProtocolError(f"array dtype {dtype} is not numeric")
    return dtype


def _unpack(obj: dict[Any, Any]) -> Any:
    if b"__ndarray__" in obj:
        dtype = _dtype(obj.get(b"dtype"))
        shape, data = obj.get(b"shape"), obj.get(b"data")
        if not isinstance(data, bytes) or not isinstance(shape, list):
            raise ProtocolError("malformed array")
        if len(shape) > MAX_DIMS or not all(type(n) is int and n >= 0 for n in shape):
            raise ProtocolError("malformed array shape")
        if math.prod(shape) * dtype.itemsize != len(data):  # exact: no int64 overflow
            raise ProtocolError("array data does not match its shape and dtype")
        return np.frombuffer(data, dtype=dtype).reshape(tuple(shape)).copy()
    if b"__npgeneric__" in obj:
        return _dtype(obj.get(b"dtype")).type(obj.get(b"data"))
    return obj


def encode(message: Mapping[str, Any]) -> bytes:
    """One frame: the message as msgpack (arrays in openpi's encoding)."""
    return msgpack.packb(message, default=_pack, use_bin_type=True)


def decode(
    frame: bytes | str, max_size: int = DEFAULT_MAX_MESSAGE, max_elements: int = MAX_ELEMENTS
) -> dict[str, Any]:
    """Parse and check one frame; ProtocolError for anything that is not a message, or that
    holds more than `max_elements` list items and map entries in all."""
    message = decode_value(frame, max_size, max_elements)
    if not isinstance(message, dict) or not isinstance(message.get("type"), str):
        raise ProtocolError("a message is a map with a 'type'")
    return message


def decode_value(
    frame: bytes | str, max_size: int = DEFAULT_MAX_MESSAGE, max_elements: int = MAX_ELEMENTS
) -> Any:
    """One msgpack frame, with the same bounds as `decode`, whatever its value (an openpi
    server's metadata and replies have no 'type')."""
    if not isinstance(frame, bytes):
        raise ProtocolError("frames are binary msgpack, not text")
    if len(frame) > max_size:
        raise ProtocolError(f"frame of {len(frame)} bytes exceeds the limit of {max_size}")
    budget = [max_elements]

    def spend(n: int) -> None:
        budget[0] -= n + 1
        if budget[0] < 0:
            raise ProtocolError(
                f"a frame may hold at most {max_elements} list items and map entries"
            )

    def on_map(obj: dict[Any, Any]) -> Any:
        spend(len(obj))
        return _unpack(obj)

    def on_list(obj: list[Any]) -> list[Any]:
        spend(len(obj))
        return obj

    try:
        message = msgpack.unpackb(
            frame,
            object_hook=on_map,
            list_hook=on_list,
            raw=False,
            strict_map_key=False,
            max_array_len=max_elements,
            max_map_len=max_elements,
            max_ext_len=0,
        )
    except ProtocolError:
        raise
    except Exception as exc:  # msgpack raises many types for garbage
        raise ProtocolError(f"not a msgpack frame ({type(exc).__name__})") from None
    return message


def decode_hello(frame: bytes | str) -> dict[str, Any]:
    """The first frame of a connection, before the token is known to be right: at most
    HELLO_MAX bytes, decoded without the array hook and with small limits on every length."""
    if not isinstance(frame, bytes):
        raise ProtocolError("frames are binary msgpack, not text")
    if len(frame) > HELLO_MAX:
        raise ProtocolError(f"a hello may hold at most {HELLO_MAX} bytes")
    try:
        message = msgpack.unpackb(
            frame,
            raw=False,
            max_str_len=256,
            max_bin_len=256,
            max_array_len=8,
            max_map_len=16,
            max_ext_len=0,
        )
    except Exception as exc:
        raise ProtocolError(f"not a msgpack frame ({type(exc).__name__})") from None
    if not isinstance(message, dict) or not isinstance(message.get("type"), str):
        raise ProtocolError("a message is a map with a 'type'")
    return message


def check_token(token: str) -> bytes:
    """The token's bytes; ValueError for one a client could not present (see MIN_TOKEN)."""
    try:
        raw = token.encode("utf-8")
    except UnicodeEncodeError:
        raise ValueError("the token is not valid UTF-8 text") from None
    if len(token) < MIN_TOKEN or not token.isprintable() or token != token.strip():
        raise ValueError(
            f"the token must be at least {MIN_TOKEN} printable characters without surrounding"
            " spaces"
        )
    return raw


def proof(token: bytes, nonce: bytes) -> bytes:
    """The hello's proof that the client knows the token: HMAC-SHA256(token, context + nonce)."""
    return hmac.new(token, _PROOF_CONTEXT + nonce, hashlib.sha256).digest()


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
