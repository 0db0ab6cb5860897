"""Policies that let a test see inside a trial, loaded by file path
(`tests/probe_policies.py:Name`), through any executor, worker count or service.

* `DigestOracle`: the noisy oracle, reporting a digest of every observation it was given and
  every action it returned (the metric ``trajectory``, a 48-bit integer, exact as a float):
  two trials with the same digest saw the same states and did the same things, step by step.
* `ScaledOracle`: the oracle whose actions are multiplied by the number in its checkpoint file
  (0 never moves, 1 is the expert): checkpoints of known, different quality for the sweep.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from evalharness.policies.oracle import OraclePolicy


def _bytes(obs) -> bytes:
    if isinstance(obs, dict):
        return b"".join(
            k.encode() + np.ascontiguousarray(v).tobytes() for k, v in sorted(obs.items())
        )
    return np.ascontiguousarray(obs).tobytes()


class DigestOracle(OraclePolicy):
    def reset(self, ctx):
        super().reset(ctx)
        self._hash = hashlib.blake2b(digest_size=6)

    def act(self, obs):
        action = super().act(obs)
        self._hash.update(_bytes(obs))
        self._hash.update(np.ascontiguousarray(action, dtype=np.float64).tobytes())
        return action

    def trial_metrics(self) -> dict[str, float]:
        return {"trajectory": float(int.from_bytes(self._hash.digest(), "big"))}


class ScaledOracle(OraclePolicy):
    takes_checkpoint = True  # the action scale is its checkpoint's content

    def __init__(self, checkpoint=None, noise_std=0.0):
        super().__init__(checkpoint, noise_std=noise_std)
        self.scale = float(Path(checkpoint).read_text()) if checkpoint else 1.0

    def act(self, obs):
        return self.scale * super().act(obs)


class ImageDigestOracle(DigestOracle):
    """`DigestOracle` that asks for images (a policy that reads cameras), so the digest covers
    every rendered pixel; its ``image_shape`` metrics say what it was given."""

    needs_images = True

    def act(self, obs):
        self._shape = {k: v.shape for k, v in obs.items() if k.endswith("_image")}
        return super().act(obs)

    def trial_metrics(self):
        shapes = sorted(self._shape.items())
        return {
            **super().trial_metrics(),
            "images": float(len(shapes)),
            "image_pixels": float(sum(h * w * c for _, (h, w, c) in shapes)),
        }
