"""`--policy openpi:HOST:PORT`: a policy served by openpi's websocket server, reached as
openpi's own clients reach it, with a named convention (`--policy-arg preset=NAME`).

The protocol, as openpi publishes it (openpi@15a9616:
packages/openpi-client/src/openpi_client/websocket_client_policy.py and msgpack_numpy.py,
src/openpi/serving/websocket_policy_server.py): a websocket to ``ws://HOST:PORT`` without
compression; the server first sends its metadata (a msgpack map); then every request is one
observation dict, and every reply a dict with ``actions`` (and the server's ``server_timing``).
Arrays travel as ``{b"__ndarray__": True, b"data", b"dtype", b"shape"}`` (the encoding our own
protocol shares, `service.protocol`); a text frame is the server's traceback, after which it
closes the connection. ``GET /healthz`` answers 200. openpi's server has no episode control (its
client's ``reset()`` sends nothing), so none is sent; and no token: `run` refuses a host that is
not loopback unless ``--allow-remote`` says so, as `serve` does.

One connection per worker. The server answers one request at a time per connection and batches
nothing across connections: N workers give N concurrent requests, served as the server serves
them (openpi's answers them one by one, in one process).

A preset is everything the client decides and the policy was trained to expect: the observation
dict, the state layout, image rotation, resize-with-pad and dtype, the prompt, how many actions
of a returned chunk run before the next request, the wait steps, the step limits. The `libero`
preset reproduces openpi's LIBERO client (examples/libero/main.py at openpi@15a9616, last
changed in 231a1cf); the run file records it. Noise: the sampling noise of an openpi policy lives
in its server, which takes no seed from us, so the run file says ``noise: not controlled``
(common random numbers cover the scenes, not the policy's noise).
"""

from __future__ import annotations

import contextlib
import ipaddress
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from evalharness.errors import EvalHarnessError
from evalharness.policies import NOT_CONTROLLED

OPENPI_COMMIT = "15a9616a00943ada6c20a0f158e3adb39df2ccac"
DEFAULT_PRESET = "libero"
CONNECT_TIMEOUT = 10.0  # s: the TCP and websocket handshake, and the metadata frame
MAX_FRAME = 64 << 20  # bytes a reply may hold (an action chunk is a few KB)


def parse_openpi(spec: str) -> tuple[str, int]:
    """`openpi:HOST:PORT` -> (host, port)."""
    host, sep, port = spec.removeprefix("openpi:").rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise EvalHarnessError(f"bad openpi policy {spec!r}: use openpi:HOST:PORT")
    return host, int(port)


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_host(spec: str, allow_remote: bool) -> None:
    """An openpi server has no token: observations and actions cross the network in clear and
    anyone who can reach the port can act. Loopback only, unless the user says otherwise."""
    host, _ = parse_openpi(spec)
    if not allow_remote and not is_loopback(host):
        raise EvalHarnessError(
            f"{spec}: {host} is not a loopback address and openpi servers have no token; add"
            " --allow-remote if this network is yours (or tunnel the port: ssh -L)"
        )


# -- openpi's client-side transformations (openpi-client image_tools, examples/libero) -----------


def convert_to_uint8(img: np.ndarray) -> np.ndarray:
    """openpi_client.image_tools.convert_to_uint8: a float image times 255, as uint8."""
    if np.issubdtype(img.dtype, np.floating):
        img = (255 * img).astype(np.uint8)
    return img


def resize_with_pad(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """openpi_client.image_tools.resize_with_pad for one H x W x C image: PIL bilinear resize
    keeping the aspect ratio, centred on a black canvas (tf.image.resize_with_pad's rule)."""
    from PIL import Image

    if image.shape[-3:-1] == (height, width):
        return image
    pil = Image.fromarray(image)
    cur_width, cur_height = pil.size
    ratio = max(cur_width / width, cur_height / height)
    resized_height, resized_width = int(cur_height / ratio), int(cur_width / ratio)
    resized = pil.resize((resized_width, resized_height), resample=Image.Resampling.BILINEAR)
    canvas = Image.new(resized.mode, (width, height), 0)
    pad_height = max(0, int((height - resized_height) / 2))
    pad_width = max(0, int((width - resized_width) / 2))
    canvas.paste(resized, (pad_width, pad_height))
    return np.asarray(canvas)


def quat2axisangle(quat: np.ndarray) -> np.ndarray:
    """examples/libero/main.py's _quat2axisangle (robosuite's, x y z w), on a copy."""
    quat = np.array(quat, dtype=np.float64)
    quat[3] = min(1.0, max(-1.0, quat[3]))
    den = np.sqrt(1.0 - quat[3] * quat[3])
    if math.isclose(den, 0.0):
        return np.zeros(3)
    return (quat[:3] * 2.0 * math.acos(quat[3])) / den


def _libero_element(obs: Mapping[str, Any], prompt: str, size: int) -> dict[str, Any]:
    def camera(name: str) -> np.ndarray:
        img = np.ascontiguousarray(np.asarray(obs[name])[::-1, ::-1])  # 180 degrees
        return convert_to_uint8(resize_with_pad(img, size, size))

    return {
        "observation/image": camera("agentview_image"),
        "observation/wrist_image": camera("robot0_eye_in_hand_image"),
        "observation/state": np.concatenate(
            (
                obs["robot0_eef_pos"],
                quat2axisangle(obs["robot0_eef_quat"]),
                obs["robot0_gripper_qpos"],
            )
        ),
        "prompt": str(prompt),
    }


def _raw_element(obs: Any, prompt: str, size: int) -> dict[str, Any]:
    items = dict(obs) if isinstance(obs, Mapping) else {"state": np.asarray(obs)}
    return {**items, "prompt": str(prompt)}


@dataclass(frozen=True)
class Preset:
    """A client convention. `element(obs, prompt, resize)` builds the request; `replan_steps`
    actions of each returned chunk run before the next request (None: the whole chunk);
    `wait_steps`, `options` and `step_limits` (per LIBERO suite) are what the scenario must
    say for the run to be the client's."""

    name: str
    reproduces: str
    element: Callable[[Any, str, int], dict[str, Any]]
    replan_steps: int | None
    resize: int
    adapter: str | None = None
    needs_images: bool = True
    options: Mapping[str, Any] = field(default_factory=dict)
    step_limits: Mapping[str, int] = field(default_factory=dict)
    # options whose other values still run, but not as the client did: (value, what differs)
    advised: Mapping[str, tuple[Any, str]] = field(default_factory=dict)

    def describe(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "reproduces": self.reproduces,
            "replan_steps": self.replan_steps,
            "resize": self.resize,
            "adapter": self.adapter,
            "options": dict(self.options),
            "step_limits": dict(self.step_limits),
        }

    def deviations(self, trials: Any) -> list[str]:
        """What differs from the client in these trials' options (see `advised`)."""
        found = []
        for key, (want, what) in self.advised.items():
            if any(t.options.get(key) != want for t in trials):
                found.append(what)
        return found


PRESETS = {
    "libero": Preset(
        "libero",
        f"openpi@{OPENPI_COMMIT[:7]} examples/libero/main.py (last changed in 231a1cf): cameras"
        " rotated 180 degrees, resize_with_pad to 224, uint8; state = eef position,"
        " axis-angle of the eef quaternion, gripper qpos (8-d); prompt = the task's language;"
        " 5 actions per chunk; 10 wait steps of [0]*6+[-1]; cameras rendered at 256",
        _libero_element,
        replan_steps=5,
        resize=224,
        adapter="libero",
        options={
            "camera_obs": True,
            "cameras": ["agentview", "robot0_eye_in_hand"],
            "camera_size": 256,
            "wait_steps": 10,
        },
        advised={
            "env_seed": (
                7,
                "env seed: each trial seeds LIBERO from its scene seed; openpi calls"
                " env.seed(7) once per task and runs the episodes in order, and LIBERO places"
                " its fixtures from that generator (measured: 13-25% of the camera pixels"
                " differ in libero_spatial and libero_goal scenes, none in the libero_object"
                " and libero_10 scenes checked; the robot state is the same). Set env_seed = 7"
                " in the scenario's [options] for openpi's scenes exactly",
            )
        },
        step_limits={
            "libero_spatial": 220,
            "libero_object": 280,
            "libero_goal": 300,
            "libero_10": 520,
            "libero_90": 400,
        },
    ),
    "raw": Preset(
        "raw",
        "the suite's observation as it is (a dict, or {'state': obs}) plus 'prompt'; every"
        " action of a returned chunk runs",
        _raw_element,
        replan_steps=None,
        resize=0,
    ),
}


def _plain(value: Any, depth: int = 0) -> Any:
    """A JSON-able copy of the server's metadata (arrays as their shape and dtype)."""
    if depth > 8:
        return "..."
    if isinstance(value, Mapping):
        return {str(k): _plain(v, depth + 1) for k, v in list(value.items())[:200]}
    if isinstance(value, list | tuple):
        return [_plain(v, depth + 1) for v in value[:200]]
    if isinstance(value, np.ndarray):
        return {"array": list(value.shape), "dtype": value.dtype.str}
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, bytes):
        return f"<{len(value)} bytes>"
    if isinstance(value, str):
        return value[:1000]
    if value is None or isinstance(value, bool | int | float):
        return value
    return repr(value)[:200]


class OpenPIPolicy:
    """A client of one openpi server (one connection), acting by `preset`."""

    def __init__(
        self,
        spec: str,
        preset: str = DEFAULT_PRESET,
        replan_steps: int | None = None,
        max_steps: int | None = None,
        reply_timeout: float | None = None,
    ) -> None:
        if preset not in PRESETS:
            raise EvalHarnessError(
                f"openpi: unknown preset {preset!r}; presets: {', '.join(PRESETS)}"
            )
        self.spec = spec
        self.host, self.port = parse_openpi(spec)
        self.preset = PRESETS[preset]
        if replan_steps is not None and (
            isinstance(replan_steps, bool) or not isinstance(replan_steps, int) or replan_steps < 1
        ):
            raise EvalHarnessError(
                f"openpi: replan_steps must be an integer >= 1, got {replan_steps!r}"
            )
        if max_steps is not None and (
            isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1
        ):
            raise EvalHarnessError(f"openpi: max_steps must be an integer >= 1, got {max_steps!r}")
        self.replan_steps = replan_steps if replan_steps is not None else self.preset.replan_steps
        self.max_steps = max_steps  # overrides the preset's step limits (recorded in the args)
        self.args: dict[str, Any] = {"preset": preset}
        if replan_steps is not None:
            self.args["replan_steps"] = replan_steps
        if max_steps is not None:
            self.args["max_steps"] = max_steps
        self.reply_timeout = reply_timeout or 120.0
        self.needs_images = self.preset.needs_images
        self._ws: Any = None
        self.metadata: Any = None
        self.deviations: list[str] = []  # from the client, in the scenario (check_scenario)
        self._prompt = ""
        self._connect()

    @property
    def uri(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    def _connect(self) -> None:
        from websockets.sync.client import connect

        from evalharness.service import protocol as wire

        try:
            ws = connect(
                self.uri, compression=None, max_size=MAX_FRAME, open_timeout=CONNECT_TIMEOUT
            )
        except (OSError, TimeoutError) as exc:
            reason = getattr(exc, "strerror", None) or str(exc) or type(exc).__name__
            raise EvalHarnessError(
                f"cannot reach the openpi server at {self.uri}: {reason} (is openpi's"
                " serve_policy.py running there?)"
            ) from None
        except Exception as exc:  # an HTTP answer that is not a websocket upgrade, ...
            raise EvalHarnessError(
                f"{self.uri} is not an openpi policy server: {type(exc).__name__}: {exc}"
            ) from None
        try:
            frame = ws.recv(timeout=CONNECT_TIMEOUT)
            if isinstance(frame, str):
                raise wire.ProtocolError("a text frame")
            metadata = wire.decode_value(frame, MAX_FRAME)
            if not isinstance(metadata, dict):
                raise wire.ProtocolError(f"a {type(metadata).__name__}")
        except TimeoutError:
            ws.close()
            raise EvalHarnessError(
                f"the server at {self.uri} sent no metadata within {CONNECT_TIMEOUT:g} s: an"
                " openpi server sends it on connect"
            ) from None
        except Exception as exc:
            ws.close()
            raise EvalHarnessError(
                f"the server at {self.uri} does not speak openpi's protocol: its first frame"
                f" is not a msgpack metadata map ({exc})"
            ) from None
        self._ws, self.metadata = ws, metadata

    @property
    def identity(self) -> dict[str, Any]:
        """What the run file records: the policy block (spec, the client's args, the preset,
        the server's metadata, noise not controlled) and how it was reached."""
        return {
            "served": {
                "spec": self.spec,
                "args": dict(self.args),
                "checkpoint": None,
                "checkpoint_digest": None,
                "code": {"client": "evalharness openpi client", "preset": self.preset.describe()},
                "server_metadata": _plain(self.metadata),
                "noise": NOT_CONTROLLED,
                "deviations": list(self.deviations),
            },
            "protocol": f"openpi websocket (openpi@{OPENPI_COMMIT[:7]})",
            "batching": {"server": "the openpi server's own; one request per connection at a time"},
        }

    def check_scenario(self, adapter: str, trials: Any) -> None:
        """Refuse a scenario the preset's client would not have run (another suite, other
        camera settings or wait steps, another step limit): the result would not be the
        client's."""
        preset = self.preset
        if preset.adapter is not None and adapter != preset.adapter:
            raise EvalHarnessError(
                f"openpi: the {preset.name} preset is openpi's {preset.adapter} client; this is a"
                f" {adapter} suite (use --policy-arg preset=raw, or a {preset.adapter} suite)"
            )
        trials = list(trials)
        self.deviations = preset.deviations(trials)
        for trial in trials:
            for key, want in preset.options.items():
                got = trial.options.get(key)
                if got is not None and got != want:
                    raise EvalHarnessError(
                        f"openpi: the {preset.name} preset needs scenario option {key} = {want!r}"
                        f" (openpi's client); {trial.key.task} has {got!r}"
                    )
            limit = self._step_limit(trial.key.task)
            if limit is not None and trial.horizon != limit:
                whose = (
                    "--policy-arg max_steps"
                    if self.max_steps is not None
                    else "openpi's max_steps for its suite; --policy-arg max_steps=N sets another"
                )
                raise EvalHarnessError(
                    f"openpi: the {preset.name} preset runs {trial.key.task} for {limit} steps"
                    f" ({whose}); the scenario's horizon is {trial.horizon}"
                )

    def _step_limit(self, task: str) -> int | None:
        if self.max_steps is not None:
            return self.max_steps
        if not self.preset.step_limits:
            return None
        from evalharness.suites.libero import task_table

        suite = task_table().get(task, {}).get("suite")
        return None if suite is None else self.preset.step_limits.get(str(suite))

    def _reconnect(self) -> None:
        """A new connection during a run (the server closed the last one after an error, as
        openpi's does); unreachable is the infrastructure's failure (ServiceError)."""
        from evalharness.service.local import ServiceError

        try:
            self._connect()
        except EvalHarnessError as exc:
            raise ServiceError(str(exc)) from None

    def reset(self, ctx: Any) -> None:
        self._prompt = ctx.instruction
        if self._ws is None:
            self._reconnect()

    def act(self, obs: Any) -> np.ndarray:
        from evalharness.service import protocol as wire
        from evalharness.service.local import ServiceError

        if self._ws is None:
            self._reconnect()
        element = self.preset.element(obs, self._prompt, self.preset.resize)
        try:
            self._ws.send(wire.encode(element))
            reply = self._ws.recv(timeout=self.reply_timeout)
        except TimeoutError:
            self._drop()
            raise ServiceError(
                f"openpi server at {self.uri} did not answer within {self.reply_timeout:g} s"
            ) from None
        except Exception as exc:
            self._drop()
            raise ServiceError(f"openpi server at {self.uri} is gone: {exc}") from None
        if isinstance(reply, str):  # openpi's server sends its traceback, then closes
            self._drop()
            last = [line for line in reply.strip().splitlines() if line.strip()][-1:] or [""]
            raise RuntimeError(f"openpi server error: {last[0][:300]}")
        try:
            answer = wire.decode_value(reply, MAX_FRAME)
        except wire.ProtocolError as exc:
            self._drop()
            raise RuntimeError(f"openpi server sent a frame that is not msgpack: {exc}") from None
        if not isinstance(answer, dict) or "actions" not in answer:
            keys = sorted(map(str, answer)) if isinstance(answer, dict) else type(answer).__name__
            raise RuntimeError(f"openpi server reply has no 'actions' (got {keys})")
        try:
            chunk = np.asarray(answer["actions"], dtype=np.float64)
        except (TypeError, ValueError):
            raise RuntimeError("openpi server's 'actions' are not numbers") from None
        n = self.replan_steps
        if n is None:
            return chunk
        if chunk.ndim != 2:
            raise RuntimeError(
                f"openpi server returned actions of shape {chunk.shape}; the {self.preset.name}"
                f" preset expects a chunk (H, action_dim) with H >= {n}"
            )
        if len(chunk) < n:
            raise RuntimeError(
                f"openpi server returned a chunk of {len(chunk)} actions; the"
                f" {self.preset.name} preset executes {n} per request (openpi's replan_steps)"
            )
        return chunk[:n]

    def _drop(self) -> None:
        ws, self._ws = self._ws, None
        if ws is not None:
            with contextlib.suppress(Exception):  # it may be gone already
                ws.close()

    def close(self) -> None:
        self._drop()
