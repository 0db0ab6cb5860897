"""The policy contract.

A policy plugin is a callable ``factory(checkpoint: str | None, **args) -> Policy`` (a class or a
function). The harness builds one policy per worker process and reuses it across trials; it calls
``reset(ctx)`` at the start of every trial, then ``act(obs)`` until the trial ends, then
``close()`` (optional) once when the worker shuts down.

Randomness: a policy must take all of its randomness from ``ctx.noise`` (a fresh
``numpy.random.Generator`` per trial), or seed its own torch/jax generator from
``ctx.noise_seed``. Then the same trial, policy and checkpoint always give the same actions, and
two checkpoints evaluated on the same scenario see the same noise at the same trial (common random
numbers), which is what makes paired tests powerful. Never use a global RNG.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True)
class TrialContext:
    """What a policy learns about the trial it is about to act in.

    Attributes:
        suite, task, episode, trial: the trial key.
        adapter: the suite adapter running the trial ('metaworld', 'robosuite', ...).
        instruction: the task's language prompt ('' when the suite has none).
        scene_seed: seed of the scene (shared by all trials of the episode). Policies normally
            ignore it; it is here for logging.
        noise_seed: seed of this trial's noise stream.
        noise: a Generator seeded from noise_seed, fresh for this trial. Draw all policy
            randomness (diffusion initial noise, sampling, exploration noise) from it.
        action_low, action_high: bounds of one action (shape (action_dim,)).
        horizon: the maximum number of env steps of the trial.
        options: the suite's per-task options (cameras, controller, ...), read-only.
    """

    suite: str
    adapter: str
    task: str
    episode: int
    trial: int
    instruction: str
    scene_seed: int
    noise_seed: int
    noise: np.random.Generator
    action_low: np.ndarray
    action_high: np.ndarray
    horizon: int
    options: Mapping[str, Any] = field(default_factory=dict)

    @property
    def action_dim(self) -> int:
        return int(self.action_low.shape[0])


CONTROLLED = "controlled"  # the policy draws its noise from ctx.noise (common random numbers)
NOT_CONTROLLED = "not controlled"  # it draws its own (an openpi server): recorded in run files


def refuse_checkpoint(name: str, checkpoint: str | None) -> None:
    """A policy that reads no checkpoint refuses one: ignored silently, a `sweep` over two
    checkpoint files would report two identical "epochs" as if they were two models."""
    if checkpoint is not None:
        from evalharness.errors import EvalHarnessError

        raise EvalHarnessError(
            f"{name} takes no checkpoint (it would ignore {checkpoint}); drop --checkpoint,"
            " or evaluate a policy that loads one"
        )


def state_of(obs: Any) -> Any:
    """The state vector of an observation: ``obs["state"]`` when the suite gives a dict with
    one (Meta-World with ``camera_obs``), else the observation itself."""
    if isinstance(obs, Mapping) and "state" in obs:
        return obs["state"]
    return obs


@runtime_checkable
class Policy(Protocol):
    """What a policy implements. `act` may return one action of shape (action_dim,) or an
    action chunk of shape (H, action_dim); a chunk is executed step by step until it is used up,
    the task succeeds, or the horizon is reached, and then `act` is called again.

    Optional: ``trial_metrics() -> dict[str, float]``, called at the end of every trial; its
    values are recorded in the trial's ``metrics`` (e.g. a geometry-reconstruction error).
    Optional: ``validate(adapter: str, tasks: tuple[str, ...]) -> None``, called once before
    any trial runs; raise (any exception; its message is shown) to refuse a suite or tasks the
    policy cannot act in: the run then exits 2 with that one line and records nothing.
    """

    def reset(self, ctx: TrialContext) -> None: ...

    def act(self, obs: Any) -> np.ndarray: ...

    def close(self) -> None: ...


@dataclass(frozen=True)
class ActRequest:
    """One observation of one trial, as a batched policy receives it.

    ctx: the trial's context; ``ctx.noise`` is that trial's own generator, advanced only by
        this trial's requests, so a trial's actions never depend on its batch companions.
    obs: the observation, as the suite adapter returned it.
    state: a dict the caller keeps for this trial from its first request to its last (the
        policy's per-trial memory: an observation history, running sums for trial_metrics).
    """

    ctx: TrialContext
    obs: Any
    state: dict[str, Any]


@runtime_checkable
class BatchPolicy(Protocol):
    """The optional batched contract (the policy service prefers it when present).

    ``act_batch(requests)`` returns one action (or action chunk) per request, in order; a batch
    may mix trials at different steps. All per-trial memory lives in ``request.state``.
    Optional: ``end_trial(ctx, state) -> dict[str, float]``, the trial's metrics when it ends.
    The results for a request must be bit-identical whatever else is in the batch (see
    the reference policies: they evaluate fixed-size padded blocks)."""

    def act_batch(self, requests: Sequence[ActRequest]) -> list[np.ndarray]: ...


def batched_unless_overridden(policy: Any, base: type, batch: Any) -> Any:
    """`batch` (an act_batch for the policy service) for an instance of `base`, or None when a
    subclass changed `act` or `reset`: it is then served as it acts in-process, one trial at a
    time, never silently bypassed (the fault policies of the tests subclass the oracle)."""
    cls = type(policy)
    changed = [name for name in ("act", "reset") if getattr(cls, name) is not getattr(base, name)]
    return None if changed else batch
