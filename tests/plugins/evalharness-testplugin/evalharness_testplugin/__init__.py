"""A minimal third-party policy plugin, packaged and registered like a real one would be.

`plugin:testplugin_noise`: returns action chunks of `chunk` steps whose actions are drawn from
the trial's noise stream, scaled by `scale`; reports the mean absolute action as a metric.
"""

from __future__ import annotations

import numpy as np


class NoisePolicy:
    def __init__(self, checkpoint: str | None = None, scale: float = 0.5, chunk: int = 4):
        self.scale = float(scale)
        self.chunk = int(chunk)
        self._ctx = None
        self._total = 0.0
        self._count = 0

    def reset(self, ctx) -> None:
        self._ctx = ctx
        self._total, self._count = 0.0, 0

    def act(self, obs) -> np.ndarray:
        ctx = self._ctx
        actions = self.scale * ctx.noise.standard_normal((self.chunk, ctx.action_dim))
        actions = np.clip(actions, ctx.action_low, ctx.action_high)
        self._total += float(np.abs(actions).sum())
        self._count += actions.size
        return actions

    def trial_metrics(self) -> dict[str, float]:
        return {"mean_abs_action": self._total / max(self._count, 1)}

    def close(self) -> None:
        self._ctx = None
