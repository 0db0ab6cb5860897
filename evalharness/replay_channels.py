"""The replay channels: the per-step channels of a replayed trial, in Foxglove's well-known JSON
schemas (see `evalharness.replay` for the channels), written through a RunWriter or forwarded
from a runtime's child (`replay._Forward`). It only reads the env and the rollout's steps, so a
trial is the same with or without it."""

from __future__ import annotations

import base64
import io
import json
import math
from collections.abc import Mapping, Sequence
from importlib import resources
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # the writer needs mcap, which a runtime may lack
    from evalharness.record.writer import RunWriter
    from evalharness.replay_video import VideoSink

_TIME = {  # as Foxglove's time (uint32 seconds and nanoseconds)
    "type": "object",
    "title": "time",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
    },
    "required": ["sec", "nsec"],
}
SCHEMAS: dict[str, dict[str, Any]] = {
    "evalharness.Values": {
        "type": "object",
        "description": "a numeric vector at a step of a replayed trial",
        "properties": {
            "timestamp": _TIME,
            "step": {"type": "integer"},
            "values": {
                "type": "array",
                # JSON has no NaN: a value that is not finite is written as null (a gap in a
                # plot). The schema says number only: Foxglove Studio's JSON-schema reader takes
                # one type per array item (["number", "null"] drops the topic)
                "description": "null where the value is not finite (NaN, inf): a gap in a plot",
                "items": {"type": "number"},
            },
        },
    },
    "evalharness.Stages": {
        "type": "object",
        "description": "stage flags (reached at this step) and success of a replayed trial",
        "properties": {
            "timestamp": _TIME,
            "step": {"type": "integer"},
            "key": {"type": "string"},
            "success": {"type": "boolean"},
            "stages": {
                "type": "array",
                "items": {
                    "type": "object",
                    "properties": {"name": {"type": "string"}, "reached": {"type": "boolean"}},
                },
            },
        },
    },
}
for _name, _schema in SCHEMAS.items():
    _schema["title"] = _name
# Foxglove's well-known schemas, verbatim as @foxglove/schemas 2.1.0 publishes them (required
# lists, the LogLevel enum, time bounds): viewers know them by name and by content
SCHEMAS.update(
    json.loads(resources.files("evalharness").joinpath("foxglove_schemas.json").read_text())[
        "schemas"
    ]
)


class Recorder:
    """The rollout observer: writes the per-step channels of one trial."""

    def __init__(self, out: Channels, env: Any, key: str, base_ns: int, cameras: Sequence[str]):
        self.out, self.env, self.key, self.base_ns = out, env, key, base_ns
        self.cameras = cameras
        self.mujoco = env.mujoco() if callable(getattr(env, "mujoco", None)) else None
        self.t0 = 0.0
        self.stages: dict[str, bool] = {}
        self.success = False
        self.last_ns = base_ns
        self.renderers: dict[str, Any] = {}
        self.scene: Any = None  # replay_scene.SceneBuilder of the trial's model

    def now(self, step: int) -> int:
        if self.mujoco is not None:
            return self.base_ns + round((float(self.mujoco[1].time) - self.t0) * 1e9)
        return self.base_ns + step * 50_000_000  # 20 Hz when the env gives no time

    def reset(self, obs: Any) -> None:
        if self.mujoco is not None:  # after the reset: an env may build a new simulator in it
            self.mujoco = self.env.mujoco()
            self.t0 = float(self.mujoco[1].time)
            from evalharness.replay_scene import SceneBuilder

            self.scene = SceneBuilder(*self.mujoco)
        self.stages = dict.fromkeys(self.env.stage_names, False)
        t = self.now(0)
        self.out.log(t, f"{self.key}: {self.env.instruction}")
        if self.scene is not None:  # the whole scene, once per trial (its poses every step)
            self.out.message(
                "/replay/scene", "foxglove.SceneUpdate", t, self.scene.update(stamp(t))
            )
        self._observe(t, 0, obs)
        self._stages(t, 0)

    def step(self, step: int, action: np.ndarray, result: Any) -> None:
        t = self.now(step)
        self.last_ns = t
        self.out.values("/replay/action", t, step, action)
        self._observe(t, step, result.obs)
        changed = False
        for name, reached in result.stages.items():
            if reached and not self.stages.get(name, False):
                self.stages[name] = changed = True
        if result.success != self.success:
            self.success, changed = bool(result.success), True
        if changed:
            self._stages(t, step)

    def _stages(self, t: int, step: int) -> None:
        self.out.message(
            "/replay/stages",
            "evalharness.Stages",
            t,
            {
                "timestamp": stamp(t),
                "step": step,
                "key": self.key,
                "success": self.success,
                "stages": [{"name": k, "reached": v} for k, v in self.stages.items()],
            },
        )

    def _observe(self, t: int, step: int, obs: Any) -> None:
        parts = obs.items() if isinstance(obs, Mapping) else [("state", obs)]
        for name, value in parts:
            arr = np.asarray(value)
            if arr.dtype.kind in "fiub" and arr.ndim <= 1:
                self.out.values(f"/replay/obs/{name}", t, step, arr.reshape(-1))
        transforms = []
        poses = getattr(self.env, "poses", None)
        if callable(poses):  # the adapter's named poses (hand, object, goal)
            transforms = [
                {
                    "timestamp": stamp(t),
                    "parent_frame_id": "world",
                    "child_frame_id": name,
                    "translation": dict(zip("xyz", map(float, pos), strict=True)),
                    "rotation": dict(zip("xyzw", map(float, quat), strict=True)),
                }
                for name, (pos, quat) in poses(obs).items()
                # a pose with NaN or inf is left out at that step (JSON has no such number)
                if np.all(np.isfinite(pos)) and np.all(np.isfinite(quat))
            ]
        if self.scene is not None and self.mujoco is not None:  # the frames the scene draws in
            transforms += self.scene.transforms(self.mujoco[1], stamp(t))
        if transforms or callable(poses):
            self.out.message(
                "/replay/tf", "foxglove.FrameTransforms", t, {"transforms": transforms}
            )
        for camera in self.cameras:
            self.out.image(f"/replay/camera/{camera}", t, self._render(camera))

    def _render(self, camera: str) -> np.ndarray:
        import mujoco

        assert self.mujoco is not None
        model, data = self.mujoco
        renderer = self.renderers.get(camera)
        if renderer is None:
            renderer = self.renderers[camera] = mujoco.Renderer(model, self.out.size, self.out.size)
        renderer.update_scene(data, camera)
        for flag in _FAST:  # software GL on a CPU: ~6x the frame rate, at the cost of the looks
            renderer.scene.flags[getattr(mujoco.mjtRndFlag, flag)] = 0
        pixels = np.asarray(renderer.render())
        return pixels[::-1] if getattr(self.env, "flip_cameras", False) else pixels

    def close(self) -> None:
        for renderer in self.renderers.values():
            renderer.close()


_FAST = ("mjRND_SHADOW", "mjRND_REFLECTION", "mjRND_SKYBOX")


class Channels:
    """The replay file's extra channels on a RunWriter."""

    def __init__(self, writer: RunWriter, size: int, video: VideoSink | None = None) -> None:
        self.writer, self.size, self.video = writer, size, video
        self.ids: dict[str, int] = {}
        self.schemas: dict[str, int] = {}
        self.action_dim = 0  # the largest action written (the layout plots that many)

    def message(self, topic: str, schema: str, t: int, data: Mapping[str, Any]) -> None:
        if topic == "/replay/action":
            self.action_dim = max(self.action_dim, len(data["values"]))
        channel = self.ids.get(topic)
        if channel is None:
            if schema not in self.schemas:
                self.schemas[schema] = self.writer.register_schema(schema, SCHEMAS[schema])
            channel = self.ids[topic] = self.writer.register_channel(topic, self.schemas[schema])
        # never a NaN or Infinity literal: that is not JSON, and viewers refuse the message
        self.writer.add_message(
            channel, t, json.dumps(data, allow_nan=False, separators=(",", ":")).encode()
        )

    def values(self, topic: str, t: int, step: int, values: Any) -> None:
        vals = [float(v) if math.isfinite(float(v)) else None for v in np.asarray(values).ravel()]
        self.message(
            topic, "evalharness.Values", t, {"timestamp": stamp(t), "step": step, "values": vals}
        )

    def log(self, t: int, text: str, level: int = 2) -> None:
        self.message(
            "/replay/log",
            "foxglove.Log",
            t,
            {
                "timestamp": stamp(t),
                "level": level,
                "message": text,
                "name": "evalharness.replay",
                "file": "",
                "line": 0,
            },
        )

    def image(self, topic: str, t: int, pixels: np.ndarray) -> None:
        from PIL import Image

        if self.video is not None:  # the same frame, into the trial's mp4
            self.video.frame(topic.rsplit("/", 1)[-1], t, pixels)

        buf = io.BytesIO()
        Image.fromarray(pixels).save(buf, format="JPEG", quality=90)
        self.message(
            topic,
            "foxglove.CompressedImage",
            t,
            {
                "timestamp": stamp(t),
                "frame_id": topic.rsplit("/", 1)[-1],
                "data": base64.b64encode(buf.getvalue()).decode(),
                "format": "jpeg",
            },
        )


def stamp(t: int) -> dict[str, int]:
    return {"sec": t // 1_000_000_000, "nsec": t % 1_000_000_000}
