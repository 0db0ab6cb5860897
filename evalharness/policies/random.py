"""`plugin:random`: uniform random actions drawn from the trial's noise stream."""

from __future__ import annotations

from typing import Any

import numpy as np

from evalharness.policies import TrialContext


class RandomPolicy:
    """Uniform actions in the action bounds, drawn from ``ctx.noise`` (so seeded per trial)."""

    def __init__(self, checkpoint: str | None = None) -> None:
        self._ctx: TrialContext | None = None

    def reset(self, ctx: TrialContext) -> None:
        self._ctx = ctx

    def act(self, obs: Any) -> np.ndarray:
        assert self._ctx is not None, "reset() must be called before act()"
        ctx = self._ctx
        return ctx.noise.uniform(ctx.action_low, ctx.action_high)

    def close(self) -> None:
        self._ctx = None
