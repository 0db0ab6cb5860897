"""`plugin:random`: uniform random actions drawn from the trial's noise stream."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from evalharness.policies import (
    ActRequest,
    TrialContext,
    batched_unless_overridden,
    refuse_checkpoint,
)


class RandomPolicy:
    """Uniform actions in the action bounds, drawn from ``ctx.noise`` (so seeded per trial)."""

    def __init__(self, checkpoint: str | None = None) -> None:
        refuse_checkpoint("plugin 'random'", checkpoint)
        self._ctx: TrialContext | None = None

    def reset(self, ctx: TrialContext) -> None:
        self._ctx = ctx

    def act(self, obs: Any) -> np.ndarray:
        assert self._ctx is not None, "reset() must be called before act()"
        ctx = self._ctx
        return ctx.noise.uniform(ctx.action_low, ctx.action_high)

    @property
    def act_batch(self) -> Any:
        """The batched contract for the policy service (see `batched_unless_overridden`)."""
        return batched_unless_overridden(self, RandomPolicy, self._act_batch)

    def _act_batch(self, requests: Sequence[ActRequest]) -> list[np.ndarray]:
        """Served: each request's action from its own trial's stream (as `act`)."""
        return [r.ctx.noise.uniform(r.ctx.action_low, r.ctx.action_high) for r in requests]

    def close(self) -> None:
        self._ctx = None
