"""An image policy's contract on Meta-World, as small as it gets (README, "Writing a policy
plugin"): run it with

    evalharness run --policy examples/image_policy.py:ImagePolicy --suite metaworld-mt10-cameras

It reads the `corner` camera (64 x 64 x 3 uint8, upright) and the hand's position from `state`,
and moves the hand towards the reddest pixel's direction with noise from `ctx.noise`: a
stand-in for a network, not a good policy. `trial_metrics` records what it saw."""

from __future__ import annotations

import numpy as np


class ImagePolicy:
    needs_images = True  # the default; the workers render the scenario's cameras for it

    def __init__(self, checkpoint: str | None = None, gain: float = 1.0) -> None:
        self.gain = float(gain)

    def reset(self, ctx) -> None:
        self.ctx = ctx
        self.seen: tuple[int, ...] = ()

    def act(self, obs) -> np.ndarray:
        pixels = obs["corner_image"].astype(np.float32) / 255  # H x W x 3, upright
        self.seen = pixels.shape
        redness = pixels[..., 0] - pixels[..., 1:].mean(-1)
        row, col = np.unravel_index(np.argmax(redness), redness.shape)
        h, w = redness.shape
        direction = np.array([(col - w / 2) / w, 0.0, (h / 2 - row) / h])  # image -> world-ish
        noise = self.ctx.noise.normal(0.0, 0.1, size=3)  # all randomness from ctx.noise
        move = np.clip(self.gain * direction + noise, -1, 1)
        return np.append(move, -1.0)  # (dx, dy, dz, gripper)

    def trial_metrics(self) -> dict[str, float]:
        return {"image_height": float(self.seen[0]), "image_width": float(self.seen[1])}
