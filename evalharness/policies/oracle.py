"""`plugin:oracle`: the benchmarks' scripted expert policies, with optional action noise.

For Meta-World it wraps the expert of each task (``metaworld.policies.ENV_POLICY_MAP``); for
robosuite it uses the state machines of `scripted_robosuite` (Lift, Stack, PickPlaceCan,
NutAssemblySquare, Door), and for LIBERO its pick-and-place machine on every task whose goal puts
one object in or on another (all of LIBERO-Object and -Spatial, 8 of LIBERO-Goal, 69 of -90/-10).
``noise_std`` adds i.i.d. Gaussian noise N(0, noise_std^2) to every action component, drawn from
the trial's noise stream ``ctx.noise``, then clips to the action bounds: at 0 the oracle is the
deterministic expert, and its success falls as the noise grows. Same trial, same noise_std ->
same actions.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np

from evalharness.errors import EvalHarnessError
from evalharness.policies import (
    ActRequest,
    TrialContext,
    batched_unless_overridden,
    refuse_checkpoint,
    state_of,
)


def _metaworld_expert(task: str) -> Any:
    from metaworld.policies import ENV_POLICY_MAP

    if task not in ENV_POLICY_MAP:
        raise EvalHarnessError(f"oracle: Meta-World has no scripted expert for {task!r}")
    return ENV_POLICY_MAP[task]()  # type: ignore[abstract]


def _robosuite_expert(task: str) -> Any:
    from evalharness.policies.scripted_robosuite import robosuite_expert

    try:
        return robosuite_expert(task)
    except KeyError:
        raise EvalHarnessError(f"oracle: no scripted expert for robosuite task {task!r}") from None


def _libero_expert(task: str) -> Any:
    from evalharness.policies.scripted_robosuite import libero_expert

    return libero_expert(task)


_EXPERTS = {
    "metaworld": _metaworld_expert,
    "robosuite": _robosuite_expert,
    "libero": _libero_expert,
}


def quiet_metaworld_warnings() -> None:
    # Meta-World's experts warn on every step that their gains are high; one targeted filter
    # (not a catch_warnings per step, which resets the warnings cache and costs ~3% speed).
    warnings.filterwarnings(
        "ignore", message=r"Constant\(s\) may be too high", category=UserWarning, module="metaworld"
    )


class OraclePolicy:
    """Scripted expert + Gaussian action noise from ``ctx.noise``."""

    needs_images = False  # it reads the simulator's state: suites may skip rendering
    takes_checkpoint = False  # a subclass that reads one says True

    def __init__(self, checkpoint: str | None = None, noise_std: float = 0.0) -> None:
        if not type(self).takes_checkpoint:
            refuse_checkpoint("plugin 'oracle'", checkpoint)
        if not isinstance(noise_std, int | float) or noise_std < 0:
            raise EvalHarnessError(f"oracle: noise_std must be a number >= 0, got {noise_std!r}")
        self.noise_std = float(noise_std)
        quiet_metaworld_warnings()
        self._experts: dict[tuple[str, str], Any] = {}
        self._expert: Any = None
        self._ctx: TrialContext | None = None

    def validate(self, adapter: str, tasks: tuple[str, ...]) -> None:
        """Refuse LIBERO tasks that no scripted expert covers (before any trial runs)."""
        if adapter != "libero":
            return
        from evalharness.suites.libero import pick_and_place

        uncovered = [t for t in tasks if pick_and_place(t) is None]
        if uncovered:
            raise EvalHarnessError(
                f"oracle: no scripted expert for {len(uncovered)} LIBERO task(s) whose goal is"
                f" not to put one object in or on another: {', '.join(uncovered[:3])}"
                f"{' ...' if len(uncovered) > 3 else ''} (choose others with --tasks)"
            )

    @staticmethod
    def _new_expert(ctx: TrialContext) -> Any:
        make = _EXPERTS.get(ctx.adapter)
        if make is None:
            raise EvalHarnessError(f"oracle: no scripted experts for adapter {ctx.adapter!r}")
        return make(ctx.task)

    def reset(self, ctx: TrialContext) -> None:
        key = (ctx.adapter, ctx.task)
        if key not in self._experts:
            self._experts[key] = self._new_expert(ctx)
        self._expert = self._experts[key]
        if hasattr(self._expert, "reset"):
            self._expert.reset()
        self._ctx = ctx

    def _act(self, expert: Any, ctx: TrialContext, obs: Any) -> np.ndarray:
        if ctx.adapter == "metaworld":  # its experts read the 39-d vector
            obs = state_of(obs)
        action = np.asarray(expert.get_action(obs), dtype=np.float64)
        if self.noise_std > 0:
            action = action + ctx.noise.normal(0.0, self.noise_std, size=action.shape)
        return np.clip(action, ctx.action_low, ctx.action_high)

    def act(self, obs: Any) -> np.ndarray:
        assert self._ctx is not None, "reset() must be called before act()"
        return self._act(self._expert, self._ctx, obs)

    @property
    def act_batch(self) -> Any:
        """The batched contract for the policy service (see `batched_unless_overridden`)."""
        return batched_unless_overridden(self, OraclePolicy, self._act_batch)

    def _act_batch(self, requests: Sequence[ActRequest]) -> list[np.ndarray]:
        """Served: every trial has its own expert (its state machine) in its state dict, made
        and reset at its first request as `reset` does in-process."""
        actions = []
        for r in requests:
            if "expert" not in r.state:
                r.state["expert"] = self._new_expert(r.ctx)
                if hasattr(r.state["expert"], "reset"):
                    r.state["expert"].reset()
            actions.append(self._act(r.state["expert"], r.ctx, r.obs))
        return actions

    def close(self) -> None:
        self._experts.clear()
