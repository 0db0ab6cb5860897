"""`replay --video DIR`: an mp4 per replayed trial and camera, from the frames the replay renders.

H.264 (libx264 through PyAV, FFmpeg's own encoder), yuv420p (any player), the frames as the
replay file has them (upright), one per control step at the simulation's control rate (the time
between the first two frames, in simulation time: 80 fps for Meta-World, 20 for robosuite and
LIBERO), the reset frame first. A trial's file is written under a temporary name while it plays
and named when its outcome is known:

    DIR/<suite>_<task>_<episode>_<trial>[_r<repeat>]-<camera>-<outcome>.mp4

with outcome ``success``, ``failure``, ``timeout`` or ``error``: a directory listing sorts the
trials and shows the failures. A replay interrupted mid-trial leaves no half-named file.
"""

from __future__ import annotations

import re
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

DEFAULT_RATE = Fraction(20)  # a trial of a single frame: no step to measure the rate by


def video_name(key: str, camera: str, outcome: str) -> str:
    """The file of trial `key` (as `scenarios.key_string`: suite/task/episode/trial[#repeat])."""
    suite_task_episode_trial, _, repeat = key.partition("#")
    stem = re.sub(r"[^A-Za-z0-9._-]+", "-", suite_task_episode_trial.replace("/", "_"))
    return f"{stem}{f'_r{repeat}' if repeat else ''}-{camera}-{outcome}.mp4"


def outcome(status: str, success: bool) -> str:
    if status == "ok":
        return "success" if success else "failure"
    return status  # timeout, error


class VideoSink:
    """Encodes the camera frames of the trial being replayed; `finish` names its files."""

    def __init__(self, directory: Path) -> None:
        self.directory = directory
        self.open: dict[str, _Encoder] = {}

    def frame(self, camera: str, t_ns: int, pixels: np.ndarray) -> None:
        encoder = self.open.get(camera)
        if encoder is None:
            partial = self.directory / f".partial-{camera}.mp4"
            encoder = self.open[camera] = _Encoder(partial)
        encoder.add(t_ns, pixels)

    def finish(self, key: str, status: str, success: bool) -> list[Path]:
        """Close the trial's files and name them by its key and outcome."""
        written = []
        for camera, encoder in self.open.items():
            encoder.close()
            final = self.directory / video_name(key, camera, outcome(status, success))
            encoder.path.replace(final)
            written.append(final)
        self.open = {}
        return written

    def abandon(self) -> None:
        """An interrupted trial: its partial files are removed."""
        for encoder in self.open.values():
            try:
                encoder.close()
            except Exception:  # an encoder already broken: the file goes anyway
                pass
            encoder.path.unlink(missing_ok=True)
        self.open = {}


class _Encoder:
    def __init__(self, path: Path) -> None:
        self.path = path
        self.first: tuple[int, np.ndarray] | None = None
        self.container: Any = None
        self.stream: Any = None

    def add(self, t_ns: int, pixels: np.ndarray) -> None:
        if self.container is None:
            if self.first is None:  # the rate is the time to the next frame
                self.first = (t_ns, np.array(pixels))
                return
            dt = t_ns - self.first[0]
            rate = Fraction(1_000_000_000, dt).limit_denominator(1000) if dt > 0 else DEFAULT_RATE
            self._start(rate, self.first[1])
            self._encode(self.first[1])
        self._encode(pixels)

    def _start(self, rate: Fraction, pixels: np.ndarray) -> None:
        import av

        height, width = pixels.shape[:2]
        self.container = av.open(str(self.path), mode="w", format="mp4")
        self.stream = self.container.add_stream("libx264", rate=rate)
        self.stream.width, self.stream.height = width, height
        self.stream.pix_fmt = "yuv420p"
        # a fixed quality and no threads: the same frames give the same file
        self.stream.options = {"crf": "18", "threads": "1"}
        self.stream.thread_count = 1

    def _encode(self, pixels: np.ndarray) -> None:
        import av

        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(pixels[..., :3]), format="rgb24")
        for packet in self.stream.encode(frame):
            self.container.mux(packet)

    def close(self) -> None:  # an encoder has a frame at least (`VideoSink.frame` made it)
        if self.container is None and self.first is not None:  # a single frame
            self._start(DEFAULT_RATE, self.first[1])
            self._encode(self.first[1])
        if self.container is not None:
            for packet in self.stream.encode(None):
                self.container.mux(packet)
            self.container.close()
