"""The `baseline`, `early_fusion`, `late_fusion` and `image_flow` policy plugins (load a
checkpoint, act).

Checkpoint layout (written by `evalharness-train`): ``<dir>/<variant>/epoch_<N>.pt``, each a
``torch.save`` dict with ``config`` (the ModelConfig), ``state_dict``, ``epoch`` and
``training`` (the training arguments). Import of this module does not import torch.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from evalharness.errors import EvalHarnessError
from evalharness.policies import ActRequest, TrialContext, state_of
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


BLOCK = 8  # rows of every network evaluation (see LearnedPolicy)


class LearnedPolicy:
    """A trained flow-matching policy. All randomness comes from ``ctx.noise``: the initial
    action noise of every chunk and the geometric reconstruction noise (``geom_noise``, metres
    of Gaussian error on the 3D points, or ``geom_noise_by_episode``, one value per episode;
    recorded per trial as the metrics ``geom_rmse`` and ``geom_noise_std``).

    Batched and batch-invariant: ``act_batch`` evaluates the network on blocks of exactly
    ``BLOCK`` rows, padding the last block with zeros, and ``act`` is a batch of one. A batched
    matmul's rounding depends on its shapes (measured here: rows of a batch of 2 differ from
    the same rows alone by up to 3e-7), never on the other rows' values, so fixed shapes make a
    trial's actions identical whether it is evaluated alone, in-process, or batched with any
    other trials by the policy service. ``device`` ("cpu", "cuda", "cuda:1", ...) places the
    model; bit-identity across devices is not promised."""

    variant = ""
    needs_images = False  # it reads the state vector: suites may skip rendering

    def __init__(
        self,
        checkpoint: str | None = None,
        geom_noise: float = 0.0,
        euler_steps: int | None = None,
        device: str = "cpu",
        geom_noise_by_episode: Sequence[float] | None = None,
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

        from evalharness.policies.learned.model import ModelConfig, build_net

        data = load_checkpoint(checkpoint)
        cfg = ModelConfig(**{**data["config"], "tasks": tuple(data["config"]["tasks"])})
        if cfg.variant != self.variant:
            raise EvalHarnessError(
                f"{checkpoint} holds a {cfg.variant!r} model, not {self.variant!r}"
            )
        if euler_steps is not None:
            cfg = dataclasses.replace(cfg, euler_steps=int(euler_steps))
        try:
            self.device = torch.device(device)
        except RuntimeError as exc:
            raise EvalHarnessError(
                f"plugin {self.variant!r}: bad device {device!r}: {exc}"
            ) from None
        torch.set_num_threads(1)  # parallelism comes from workers; fixed threads, fixed numerics
        self.net: Any = build_net(cfg)
        self.net.load_state_dict(data["state_dict"])
        self.net.eval()
        self.net.to(self.device)
        self.cfg = cfg
        self.geom_noise = float(geom_noise)
        self.by_episode: tuple[float, ...] | None = None
        if geom_noise_by_episode is not None:
            values = list(geom_noise_by_episode) if isinstance(geom_noise_by_episode, list) else []
            if not values or not all(
                isinstance(v, int | float) and not isinstance(v, bool) and v >= 0 for v in values
            ):
                raise EvalHarnessError(
                    f"plugin {self.variant!r}: geom_noise_by_episode must be a non-empty list of"
                    f" numbers >= 0, got {geom_noise_by_episode!r}"
                )
            self.by_episode = tuple(float(v) for v in values)
        self.epoch = data.get("epoch")
        self._request: ActRequest | None = None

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
        self._request = ActRequest(ctx, None, {})

    def act(self, obs: Any) -> np.ndarray:
        assert self._request is not None, "reset() must be called before act()"
        return self.act_batch([dataclasses.replace(self._request, obs=obs)])[0]

    def act_batch(self, requests: Sequence[ActRequest]) -> list[np.ndarray]:
        """One action chunk (chunk, 4) per request. Each request draws its geometric noise, then
        its initial action noise, from its own ``ctx.noise``, in that order."""
        import torch

        visual, geometric, eps, tasks = [], [], [], []
        for req in requests:
            self.validate(req.ctx.adapter, (req.ctx.task,))
            obs = state_of(req.obs)  # the state vector, also with camera_obs on
            visual.append(visual_tokens(obs))
            if self.cfg.variant != "baseline":
                tokens, rmse = geometric_tokens(obs, self.noise_std(req.ctx), req.ctx.noise)
                req.state.setdefault("sq_err", []).append(rmse**2)
                geometric.append(tokens)
            eps.append(req.ctx.noise.standard_normal((self.cfg.chunk, 4)))
            tasks.append(self.cfg.tasks.index(req.ctx.task))
        return self._sample_blocks(
            requests,
            lambda rows: (
                (
                    self._block(visual[rows], torch.float32),
                    self._block(geometric[rows], torch.float32) if geometric else None,
                    self._block(tasks[rows], torch.long),
                ),
                self._block(eps[rows], torch.float32),
            ),
        )

    def _sample_blocks(
        self, requests: Sequence[ActRequest], inputs: Callable[[slice], tuple[Any, Any]]
    ) -> list[np.ndarray]:
        """The network's chunks for `requests`, evaluated on blocks of BLOCK rows (`inputs`
        builds one block's padded tensors from its rows: the network's inputs and the noise),
        clipped to each trial's bounds."""
        out: list[np.ndarray] = []
        for start in range(0, len(requests), BLOCK):
            rows = slice(start, min(start + BLOCK, len(requests)))
            sampled = self.net.sample(*inputs(rows))
            chunks = sampled[: rows.stop - rows.start].double().cpu().numpy()
            for req, chunk in zip(requests[rows], chunks, strict=True):
                out.append(np.clip(chunk, req.ctx.action_low, req.ctx.action_high))
        return out

    def _block(self, items: list[Any], dtype: Any) -> Any:
        """`items` stacked and zero-padded to exactly BLOCK rows, as a tensor on the device."""
        import torch

        stacked = np.stack(items)
        pad = np.zeros((BLOCK - len(stacked), *stacked.shape[1:]), stacked.dtype)
        return torch.as_tensor(np.concatenate([stacked, pad]), dtype=dtype).to(self.device)

    def noise_std(self, ctx: TrialContext) -> float:
        """The trial's geometric noise: ``geom_noise``, or with ``geom_noise_by_episode`` the
        value for its episode (cycling through the list): a dose that varies across scenes."""
        if self.by_episode is None:
            return self.geom_noise
        return self.by_episode[ctx.episode % len(self.by_episode)]

    def end_trial(self, ctx: TrialContext, state: dict[str, Any]) -> dict[str, float]:
        if self.cfg.variant == "baseline":
            return {}
        sq = state.get("sq_err", [])
        rmse = float(np.sqrt(np.mean(sq))) if sq else 0.0
        return {"geom_rmse": rmse, "geom_noise_std": self.noise_std(ctx)}

    def trial_metrics(self) -> dict[str, float]:
        assert self._request is not None
        return self.end_trial(self._request.ctx, self._request.state)

    def close(self) -> None:
        self._request = None


class Baseline(LearnedPolicy):
    """Visual tokens only."""

    variant = "baseline"


class EarlyFusion(LearnedPolicy):
    """Geometric tokens fused into the visual tokens before the trunk."""

    variant = "early_fusion"


class LateFusion(LearnedPolicy):
    """Geometric tokens fused into the trunk's output before the action head."""

    variant = "late_fusion"


class ImageFlow(LearnedPolicy):
    """A small CNN on one camera (the checkpoint's, e.g. ``corner`` at 64 x 64) and the hand's
    position and gripper opening, with the same flow-matching head: the image path end to end,
    trained on the scripted experts' demonstrations. It needs a suite that renders that camera
    (``metaworld-mt10-cameras``); the objects and the goal are only in the image."""

    variant = "image_flow"
    needs_images = True

    def __init__(self, checkpoint: str | None = None, **kwargs: Any) -> None:
        super().__init__(checkpoint, **kwargs)
        if self.geom_noise or self.by_episode is not None:
            raise EvalHarnessError(
                "plugin 'image_flow' has no geometric tokens: geom_noise does not apply"
            )
        self.image_key = f"{self.cfg.camera}_image"
        self.image_shape = (self.cfg.image_size, self.cfg.image_size, 3)

    def check_options(self, options: Mapping[str, Any], task: str) -> None:
        """Refuse a task whose suite options do not render the checkpoint's camera at its size
        (read as the Meta-World adapter reads them, defaults included)."""
        from evalharness.suites.metaworld import camera_options

        rendered, cameras, size = camera_options(options)
        if not rendered or self.cfg.camera not in cameras or size != self.cfg.image_size:
            raise EvalHarnessError(
                f"plugin 'image_flow' reads the {self.cfg.camera} camera at"
                f" {self.cfg.image_size} x {self.cfg.image_size}; task {task} does not render it"
                f" (use a suite with camera_obs = true, {self.cfg.camera} in cameras and"
                f" camera_size = {self.cfg.image_size}, e.g. metaworld-mt10-cameras)"
            )

    def check_scenario(self, adapter: str, trials: Any) -> None:
        """Before any trial (in-process): every trial renders the camera this model reads."""
        for trial in trials:
            self.check_options(trial.options, trial.key.task)

    def reset(self, ctx: TrialContext) -> None:
        super().reset(ctx)
        self.check_options(ctx.options, ctx.task)

    def act_batch(self, requests: Sequence[ActRequest]) -> list[np.ndarray]:
        """One action chunk (chunk, 4) per request; each request draws its initial action noise
        from its own ``ctx.noise``. Blocks of exactly BLOCK rows, as the token models."""
        import torch

        from evalharness.policies.learned.model import PROPRIO_DIM, image_input

        frames, proprio, eps, tasks = [], [], [], []
        for req in requests:
            self.validate(req.ctx.adapter, (req.ctx.task,))
            image = req.obs.get(self.image_key) if isinstance(req.obs, dict) else None
            if image is None or np.shape(image) != self.image_shape:
                self.check_options(req.ctx.options, req.ctx.task)
                raise EvalHarnessError(
                    f"plugin 'image_flow' needs {self.image_key} of shape {self.image_shape},"
                    f" got {None if image is None else np.shape(image)}"
                )
            frames.append(np.asarray(image, np.uint8))
            proprio.append(np.asarray(state_of(req.obs), np.float64)[:PROPRIO_DIM])
            eps.append(req.ctx.noise.standard_normal((self.cfg.chunk, 4)))
            tasks.append(self.cfg.tasks.index(req.ctx.task))
        return self._sample_blocks(
            requests,
            lambda rows: (
                (
                    image_input(self._block(frames[rows], torch.uint8)),
                    self._block(proprio[rows], torch.float32),
                    self._block(tasks[rows], torch.long),
                ),
                self._block(eps[rows], torch.float32),
            ),
        )

    def end_trial(self, ctx: TrialContext, state: dict[str, Any]) -> dict[str, float]:
        return {}
