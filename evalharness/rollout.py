"""Running one trial: reset to its scene, query the policy, step until success or horizon."""

from __future__ import annotations

import math
import time
import traceback
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from evalharness.policies import TrialContext
from evalharness.scenarios import Trial, TrialKey
from evalharness.seeding import generator
from evalharness.suites import TaskEnv

OK, ERROR, TIMEOUT = "ok", "error", "timeout"


@dataclass(frozen=True)
class TrialRecord:
    """The outcome of one trial, as written to the run file.

    status: "ok" (ran to success or horizon), "error" (the env or policy raised, or the worker
        died; `error` holds the reason) or "timeout" (exceeded --trial-timeout). A trial that is
        not "ok" has success False; it is recorded, never dropped.
    stages: per stage flag, whether it was reached at any step of the trial.
    metrics: numeric values: the suite's end-of-trial metrics() and the policy's trial_metrics().
    steps: env steps executed. duration_s: wall-clock seconds (informational only).
    """

    key: TrialKey
    scene_seed: int
    noise_seed: int
    status: str
    success: bool
    stages: dict[str, bool] = field(default_factory=dict)
    metrics: dict[str, float] = field(default_factory=dict)
    steps: int = 0
    duration_s: float = 0.0
    error: str | None = None
    repeat: int = 0

    def to_json(self) -> dict[str, Any]:
        data = asdict(self)
        data["key"] = asdict(self.key)
        data["metrics"] = {
            k: (None if isinstance(v, float) and not math.isfinite(v) else v)
            for k, v in self.metrics.items()
        }
        return data

    @classmethod
    def of(cls, trial: Trial, status: str, success: bool, **fields: Any) -> TrialRecord:
        """A record for `trial`: its key, seeds and repeat, plus the given outcome fields."""
        return cls(
            key=trial.key,
            scene_seed=trial.seeds.scene,
            noise_seed=trial.seeds.noise,
            status=status,
            success=success,
            repeat=trial.repeat,
            **fields,
        )

    @classmethod
    def failed(cls, trial: Trial, status: str, error: str, duration_s: float = 0.0) -> TrialRecord:
        return cls.of(trial, status, False, error=error, duration_s=duration_s)


def make_context(trial: Trial, env: TaskEnv, adapter: str) -> TrialContext:
    return TrialContext(
        suite=trial.key.suite,
        adapter=adapter,
        task=trial.key.task,
        episode=trial.key.episode,
        trial=trial.key.trial,
        instruction=trial.instruction or env.instruction,
        scene_seed=trial.seeds.scene,
        noise_seed=trial.seeds.noise,
        noise=generator(trial.seeds.noise),
        action_low=env.action_low,
        action_high=env.action_high,
        horizon=trial.horizon,
        options=trial.options,
    )


def _actions(raw: Any, action_dim: int) -> np.ndarray:
    """Normalise a policy output to a chunk of shape (H, action_dim)."""
    chunk = (
        raw
        if type(raw) is np.ndarray and raw.dtype == np.float64
        else np.asarray(raw, dtype=np.float64)
    )
    if chunk.ndim == 1:
        chunk = chunk[None, :]
    if chunk.ndim != 2 or chunk.shape[1] != action_dim or chunk.shape[0] == 0:
        raise ValueError(
            f"policy returned actions of shape {np.shape(raw)};"
            f" expected ({action_dim},) or (H, {action_dim})"
        )
    if not np.all(np.isfinite(chunk)):
        raise ValueError("policy returned non-finite actions")
    return chunk


def run_trial(
    trial: Trial, env: TaskEnv, policy: Any, adapter: str, observer: Any = None
) -> TrialRecord:
    """Run one trial to success or horizon. Exceptions from the env or the policy become an
    ``error`` record carrying the exception text; they never propagate.

    observer (replay): ``observer.reset(obs)`` after the reset and ``observer.step(steps,
    action, result)`` after every env step; it only reads, so the trial is the same with or
    without it."""
    start = time.perf_counter()
    steps = 0
    success = False
    stages: dict[str, bool] = dict.fromkeys(env.stage_names, False)
    pending = set(env.stage_names)  # stages not reached yet
    metrics: dict[str, float] = {}
    try:
        obs = env.reset(trial)
        policy.reset(make_context(trial, env, adapter))
        if observer is not None:
            observer.reset(obs)
        action_dim = env.action_low.shape[0]
        while steps < trial.horizon and not success:
            for action in _actions(policy.act(obs), action_dim):
                result = env.step(action)
                steps += 1
                if observer is not None:
                    observer.step(steps, action, result)
                obs = result.obs
                success = result.success
                if pending:
                    for name, reached in result.stages.items():
                        if reached and name in pending:
                            stages[name] = True
                            pending.discard(name)
                if success or steps >= trial.horizon:
                    break
        metrics.update(env.metrics())
        extra = getattr(policy, "trial_metrics", None)
        if callable(extra):
            metrics.update({k: float(v) for k, v in extra().items()})
    except Exception as exc:
        text = f"{type(exc).__name__}: {exc}"
        tb = traceback.extract_tb(exc.__traceback__)
        if tb:
            text += f" (at {tb[-1].filename}:{tb[-1].lineno})"
        abort = getattr(policy, "abort", None)  # optional: release the failed trial
        if callable(abort):
            try:
                abort()
            except Exception:
                pass
        return TrialRecord.failed(trial, ERROR, text, time.perf_counter() - start)
    return TrialRecord.of(
        trial,
        OK,
        success,
        stages=stages,
        metrics=metrics,
        steps=steps,
        duration_s=time.perf_counter() - start,
    )
