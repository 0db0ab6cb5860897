"""The `baseline`, `early_fusion` and `late_fusion` policy plugins (load a checkpoint, act).

Checkpoint layout (written by `evalharness-train`): ``<dir>/<variant>/epoch_<N>.pt``, each a
``torch.save`` dict with ``config`` (the ModelConfig), ``state_dict``, ``epoch`` and
``training`` (the training arguments). Import of this module does not import torch.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from evalharness.errors import EvalHarnessError
from evalharness.policies import TrialContext
from evalharness.policies.learned import torch_missing
from evalharness.policies.learned.tokens import geometric_tokens, visual_tokens


def load_checkpoint(path: str) -> dict[str, Any]:
    import torch

    try:
        data = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:
        raise EvalHarnessError(
            f"cannot load checkpoint {path}: {type(exc).__name__}: {exc}"
        ) from None
    if not isinstance(data, dict) or "config" not in data or "state_dict" not in data:
        raise EvalHarnessError(f"{path} is not an evalharness reference-policy checkpoint")
    return data


class LearnedPolicy:
    """A trained flow-matching policy. All randomness comes from ``ctx.noise``: the initial
    action noise of every chunk and the geometric reconstruction noise (``geom_noise``, metres
    of Gaussian error on the 3D points; recorded per trial as the metric ``geom_rmse``)."""

    variant = ""

    def __init__(
        self, checkpoint: str | None = None, geom_noise: float = 0.0, euler_steps: int | None = None
    ) -> None:
        reason = torch_missing()
        if reason:
            raise EvalHarnessError(f"plugin {self.variant!r} {reason}")
        if checkpoint is None:
            raise EvalHarnessError(
                f"plugin {self.variant!r} needs --checkpoint (train one with `evalharness-train"
                f" --policy {self.variant}`)"
            )
        import torch

        from evalharness.policies.learned.model import FlowPolicyNet, ModelConfig

        data = load_checkpoint(checkpoint)
        cfg = ModelConfig(**{**data["config"], "tasks": tuple(data["config"]["tasks"])})
        if cfg.variant != self.variant:
            raise EvalHarnessError(
                f"{checkpoint} holds a {cfg.variant!r} model, not {self.variant!r}"
            )
        if euler_steps is not None:
            cfg = dataclasses.replace(cfg, euler_steps=int(euler_steps))
        torch.set_num_threads(1)  # parallelism comes from workers; fixed threads, fixed numerics
        self.net = FlowPolicyNet(cfg)
        self.net.load_state_dict(data["state_dict"])
        self.net.eval()
        self.cfg = cfg
        self.geom_noise = float(geom_noise)
        self.epoch = data.get("epoch")
        self._ctx: TrialContext | None = None
        self._sq_err: list[float] = []

    @classmethod
    def unavailable_reason(cls) -> str | None:
        return torch_missing()

    def validate(self, adapter: str, tasks: tuple[str, ...]) -> None:
        """Refuse, before any trial, a suite this checkpoint cannot act in."""
        if adapter != "metaworld":
            raise EvalHarnessError(
                f"plugin {self.variant!r} reads Meta-World observations; suite adapter"
                f" {adapter!r} is not supported (a RoboCasa-capable policy registers its own"
                " plugin)"
            )
        unknown = [t for t in tasks if t not in self.cfg.tasks]
        if unknown:
            raise EvalHarnessError(
                f"plugin {self.variant!r}: the checkpoint was trained on"
                f" {', '.join(self.cfg.tasks)}, not {', '.join(unknown)} (use --tasks)"
            )

    def reset(self, ctx: TrialContext) -> None:
        self.validate(ctx.adapter, (ctx.task,))
        self._ctx = ctx
        self._task = self.cfg.tasks.index(ctx.task)
        self._sq_err = []

    def act(self, obs: Any) -> np.ndarray:
        import torch

        assert self._ctx is not None, "reset() must be called before act()"
        ctx = self._ctx
        visual = torch.as_tensor(visual_tokens(obs), dtype=torch.float32)[None]
        geometric = None
        if self.cfg.variant != "baseline":
            tokens, rmse = geometric_tokens(obs, self.geom_noise, ctx.noise)
            self._sq_err.append(rmse**2)
            geometric = torch.as_tensor(tokens, dtype=torch.float32)[None]
        eps = torch.as_tensor(
            ctx.noise.standard_normal((1, self.cfg.chunk, 4)), dtype=torch.float32
        )
        task = torch.tensor([self._task])
        chunk = self.net.sample(visual, geometric, task, eps)[0].double().numpy()
        return np.clip(chunk, ctx.action_low, ctx.action_high)

    def trial_metrics(self) -> dict[str, float]:
        if self.cfg.variant == "baseline":
            return {}
        rmse = float(np.sqrt(np.mean(self._sq_err))) if self._sq_err else 0.0
        return {"geom_rmse": rmse, "geom_noise_std": self.geom_noise}

    def close(self) -> None:
        self._ctx = None


class Baseline(LearnedPolicy):
    """Visual tokens only."""

    variant = "baseline"


class EarlyFusion(LearnedPolicy):
    """Geometric tokens fused into the visual tokens before the trunk."""

    variant = "early_fusion"


class LateFusion(LearnedPolicy):
    """Geometric tokens fused into the trunk's output before the action head."""

    variant = "late_fusion"
