"""`--policy lerobot:DIR`: a saved LeRobot policy, loaded and driven as `lerobot-eval` drives it.

Runs in the LeRobot runtime (`evalharness runtime install lerobot`), inside the policy service;
the simulator stays in its own environment. Everything that decides the result is LeRobot's own
code, called as ``lerobot/scripts/lerobot_eval.py`` (lerobot 0.4.4) calls it:

* loading: ``PreTrainedConfig.from_pretrained(DIR)`` with ``pretrained_path = DIR`` and the
  device set to the CPU, ``make_policy(cfg, env_cfg=<LeRobot's env config of the benchmark>)``,
  ``make_pre_post_processors(cfg, pretrained_path=DIR, preprocessor_overrides=...)`` with the
  same overrides as lerobot-eval, ``make_env_pre_post_processors(env_cfg, cfg)``;
* every step: LeRobot's env observation (Meta-World: ``pixels`` = the corner2 image as the
  suite renders it in LeRobot's convention, ``agent_pos`` = ``state[:4]``; LIBERO: what
  ``LiberoEnv._format_raw_obs`` makes of the raw robosuite observation with lerobot-eval's
  ``obs_type = "pixels_agent_pos"``, see `libero_observation`), then
  ``preprocess_observation``, the task's instruction as ``task``, the env preprocessor, the
  policy preprocessor, ``policy.select_action`` under ``torch.inference_mode()`` (the policy's own
  action queue: one action per step, a new chunk every ``n_action_steps``), the postprocessor and
  the env postprocessor;
* every trial: ``policy.reset()``.

Noise: LeRobot's diffusion and flow policies draw their sampling noise from torch's global
generator. Around every ``select_action`` the global CPU generator is set to this trial's own
state (seeded from ``ctx.noise_seed`` at reset, carried from call to call) and restored after,
so a trial's actions do not depend on the worker, the order or the other trials, and two
checkpoints see the same draws at the same trial (common random numbers). torch runs on one
thread (results do not depend on the machine's core count).

Batched (``act_batch``, the policy service's path) for diffusion policies: each trial keeps its
own action and observation queues (the policy's ``_queues``, created by ``policy.reset()``) and
its own ``torch.Generator`` in its request state. A batch's trials at the same point of their
queues are stacked into calls of LeRobot's own ``select_action`` (their queues row by row, split
back after) on blocks of exactly BLOCK rows, zero rows padding the last, so the trials that need
a new chunk at that step share one forward pass and a trial's result does not depend on its
companions (CPU kernels sum in another order at another batch size: LeRobot at batch 1 differs
from the block by ~1e-6). Each row's noise comes from its own generator: the prior through
``select_action``'s ``noise`` argument, DDPM's per-step noise through the scheduler's
``generator``, one per row, which diffusers' ``randn_tensor`` draws row by row. ``act`` runs the
same blocks (a batch of one), so in-process and served actions are bit-identical. Other policy
types (ACT, pi0, SmolVLA, ...) run unbatched through ``act``, with the global generator set to
the trial's state: one trial at a time per copy; ``--policy-instances N`` serves N trials at
once, their steps one after another (the global generator is the process's: two trials
drawing at once from it would draw each other's noise, and a copy being built initialises its
weights from it; the first versions did, and the worker-count test caught both).
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from evalharness.errors import EvalHarnessError
from evalharness.policies import CONTROLLED, ActRequest, TrialContext, state_of
from evalharness.policies.lerobot_dir import (
    BLOCK,
    LIBERO_CAMERAS,
    METAWORLD_STATE_DIM,
    LeRobotDir,
    parse_lerobot,
)

# torch's global generator is one per process, and the policy service runs its instances in
# threads: whatever may draw from it (building a policy initialises weights with it before
# loading them; select_action samples noise) holds this lock, else one trial draws from another
# trial's state, or a second copy being built draws from the first one's trial
_GLOBAL_GENERATOR = threading.Lock()


def lerobot_versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for name in ("lerobot", "torch", "torchvision", "diffusers", "transformers"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            continue
    return out


def env_config(adapter: str, task: str) -> Any:
    """LeRobot's env config of the benchmark (what lerobot-eval's `--env.type` builds; LIBERO's
    task is the task's suite, e.g. ``libero_object``: its env processor is LiberoProcessorStep)."""
    from lerobot.envs.configs import LiberoEnv, MetaworldEnv

    if adapter == "metaworld":
        return MetaworldEnv(task=task)
    if adapter == "libero":
        from evalharness.suites.libero import task_table

        return LiberoEnv(task=task_table()[task]["suite"])
    raise EvalHarnessError(f"no LeRobot env mapping for suite adapter {adapter!r}")


def libero_observation(obs: Any) -> dict[str, Any]:
    """The observation LeRobot's LIBERO env returns for the adapter's raw one, written as
    ``LiberoEnv._format_raw_obs`` (lerobot 0.4.4) writes it with ``obs_type =
    "pixels_agent_pos"`` (lerobot-eval's, the config's default): the camera images as robosuite
    renders them (not rotated: LeRobot's LiberoProcessorStep rotates them by 180 degrees) under
    ``pixels`` (``agentview_image`` -> ``image``, ``robot0_eye_in_hand_image`` -> ``image2``; the
    ones the suite rendered), and the nested ``robot_state``, entries missing from the raw
    observation as None (as its ``raw_obs.get``). One env's, unbatched."""

    def get(key: str) -> Any:
        value = obs.get(key)
        return None if value is None else np.asarray(value)

    images = {name: get(key) for key, name in LIBERO_CAMERAS.items() if key in obs}
    return {
        "pixels": images,
        "robot_state": {
            "eef": {
                "pos": get("robot0_eef_pos"),
                "quat": get("robot0_eef_quat"),
                "mat": get("robot0_eef_mat"),  # LeRobot: robots[0].controller.ee_ori_mat
            },
            "gripper": {"qpos": get("robot0_gripper_qpos"), "qvel": get("robot0_gripper_qvel")},
            "joints": {"pos": get("robot0_joint_pos"), "vel": get("robot0_joint_vel")},
        },
    }


def _batched(tree: Any, dtype: Any) -> Any:
    """One env's observation as gymnasium's vector env of one env stacks it (a leading axis of
    1, in the observation space's dtype)."""
    if isinstance(tree, dict):
        return {k: _batched(v, dtype) for k, v in tree.items()}
    return None if tree is None else np.asarray(tree, dtype=dtype)[None]


class LeRobotPolicy:
    """A saved LeRobot policy (``lerobot:DIR``)."""

    noise = CONTROLLED
    needs_images = True
    takes_checkpoint = False

    def __init__(self, spec: str) -> None:
        try:
            import lerobot
            import torch
        except ImportError as exc:
            raise EvalHarnessError(
                f"{spec} needs LeRobot, which lives in its own runtime ({exc}): run"
                " `evalharness runtime install lerobot`"
            ) from None
        self.spec = spec
        self.dir = LeRobotDir.load(parse_lerobot(spec))
        torch.set_num_threads(1)
        import lerobot.policies.factory  # noqa: F401  (registers every policy's config class)
        from lerobot.configs.policies import PreTrainedConfig

        cfg = PreTrainedConfig.from_pretrained(str(self.dir.path))
        cfg.pretrained_path = Path(self.dir.path)
        cfg.device = "cpu"
        self.cfg = cfg
        self._adapter: str | None = None
        self.policy: Any = None
        self._rng: Any = None
        self._ctx: TrialContext | None = None
        self._state: dict[str, Any] = {}
        self._instruction = ""

    # -- building, once the benchmark is known (make_policy takes its env config) --------
    def _build(self, adapter: str, task: str) -> None:
        with _GLOBAL_GENERATOR:
            self._build_locked(adapter, task)

    def _build_locked(self, adapter: str, task: str) -> None:
        if self._adapter == adapter:
            return
        from lerobot.envs.factory import make_env_pre_post_processors
        from lerobot.policies.factory import make_policy, make_pre_post_processors

        self.dir.check_adapter(adapter)
        env_cfg = env_config(adapter, task)
        self.policy = make_policy(cfg=self.cfg, env_cfg=env_cfg)
        self.policy.eval()
        overrides = {
            "device_processor": {"device": str(self.policy.config.device)},
            "rename_observations_processor": {"rename_map": {}},
        }
        self.pre, self.post = make_pre_post_processors(
            policy_cfg=self.cfg,
            pretrained_path=str(self.cfg.pretrained_path),
            preprocessor_overrides=overrides,
        )
        self.env_pre, self.env_post = make_env_pre_post_processors(
            env_cfg=env_cfg, policy_cfg=self.cfg
        )
        self._adapter = adapter

    def validate(self, adapter: str, tasks: tuple[str, ...]) -> None:
        self.dir.check_adapter(adapter)
        if tasks:
            self._build(adapter, tasks[0])

    def check_scenario(self, adapter: str, trials: Any) -> None:
        self.dir.check_trials(adapter, trials)

    def reset(self, ctx: TrialContext) -> None:
        import torch

        self.dir.check_options(ctx.adapter, ctx.options, ctx.task)
        self._build(ctx.adapter, ctx.task)
        self._ctx, self._state = ctx, {}  # the batched types: act is a batch of one
        with _GLOBAL_GENERATOR:
            self.policy.reset()
        self._rng = torch.Generator().manual_seed(ctx.noise_seed).get_state()
        self._instruction = ctx.instruction

    def _env_observation(self, obs: Any) -> dict[str, Any]:
        """The observation LeRobot's env of the benchmark returns (its ``_format_raw_obs``),
        batched as its vector env batches it (one env)."""
        if self._adapter == "libero":
            raw = libero_observation(obs)
            for name in self.dir.inputs:
                key = name.removeprefix("observation.images.")
                if name != key and key not in raw["pixels"]:
                    raise EvalHarnessError(
                        f"{self.spec} reads {name}, but the suite rendered no such image"
                    )
            return {
                "pixels": _batched(raw["pixels"], np.uint8),
                "robot_state": _batched(raw["robot_state"], np.float64),
            }
        state = np.asarray(state_of(obs), dtype=np.float64)
        out: dict[str, Any] = {"agent_pos": state[None, :METAWORLD_STATE_DIM]}
        if "observation.image" in self.dir.inputs:
            image = obs.get("corner2_image") if isinstance(obs, dict) else None
            if image is None:
                raise EvalHarnessError(
                    f"{self.spec} reads observation.image, but the suite rendered no corner2"
                    " image (use --suite metaworld-lerobot)"
                )
            out["pixels"] = np.asarray(image, dtype=np.uint8)[None]
        return out

    def _observation(self, obs: Any, instruction: str) -> dict[str, Any]:
        """One trial's observation through LeRobot's own steps, up to the policy: its env's
        observation, ``preprocess_observation``, the task, the env and policy preprocessors."""
        from lerobot.envs.utils import preprocess_observation

        observation = preprocess_observation(self._env_observation(obs))
        observation["task"] = [instruction]
        observation = self.env_pre(observation)
        return dict(self.pre(observation))

    def _action(self, action: Any) -> np.ndarray:
        """One trial's action through the postprocessors, as a float64 vector."""
        from lerobot.utils.constants import ACTION

        action = self.post(action)
        out = self.env_post({ACTION: action})[ACTION].to("cpu").numpy()
        if out.ndim != 2 or out.shape[0] != 1:
            raise EvalHarnessError(f"{self.spec}: select_action returned shape {out.shape}")
        return np.asarray(out[0], dtype=np.float64)

    def act(self, obs: Any) -> np.ndarray:
        import torch

        if self.policy is None or self._rng is None or self._ctx is None:
            raise EvalHarnessError(f"{self.spec}: act before reset")
        if self.act_batch is not None:  # the same blocks as served: bit-identical
            return self._act_batch([ActRequest(self._ctx, obs, self._state)])[0]
        with _GLOBAL_GENERATOR:  # the whole step: processors included, nothing else draws
            observation = self._observation(obs, self._instruction)
            with torch.random.fork_rng(devices=[]):
                torch.set_rng_state(self._rng)
                with torch.inference_mode():
                    action = self.policy.select_action(observation)
                self._rng = torch.get_rng_state()
            return self._action(action)

    # -- batched (diffusion) ------------------------------------------------------------------
    @property
    def act_batch(self) -> Any:
        """`_act_batch` for the policy types it is written for, else None (served unbatched)."""
        return self._act_batch if self.dir.batched else None

    def _start(self, req: ActRequest) -> None:
        """A trial's first request: check it, build the policy, give the trial fresh queues
        (``policy.reset()``'s own) and its own generator, seeded from its noise seed."""
        import torch

        ctx = req.ctx
        self.dir.check_options(ctx.adapter, ctx.options, ctx.task)
        self._build_locked(ctx.adapter, ctx.task)  # the caller holds _GLOBAL_GENERATOR
        self.policy.reset()
        req.state["queues"] = self.policy._queues
        req.state["generator"] = torch.Generator().manual_seed(ctx.noise_seed)

    def _act_batch(self, requests: Sequence[ActRequest]) -> list[np.ndarray]:
        """One action per request. Trials whose queues hold as many entries are stacked into
        calls of ``select_action`` on blocks of exactly BLOCK rows (zero rows pad the last), so
        a trial's result does not depend on its companions; each row's noise from its own
        generator."""
        with _GLOBAL_GENERATOR:
            for req in requests:
                if "queues" not in req.state:
                    self._start(req)
            observations = [self._observation(r.obs, r.ctx.instruction) for r in requests]
            groups: dict[tuple[tuple[str, int], ...], list[int]] = {}
            for i, req in enumerate(requests):
                shape = tuple((k, len(q)) for k, q in req.state["queues"].items())
                groups.setdefault(shape, []).append(i)
            actions: list[Any] = [None] * len(requests)
            for rows in groups.values():
                for start in range(0, len(rows), BLOCK):
                    block = rows[start : start + BLOCK]
                    states = [requests[i].state for i in block]
                    chosen = self._select(states, [observations[i] for i in block])
                    for i, action in zip(block, chosen, strict=True):
                        actions[i] = action
            return [self._action(a) for a in actions]

    def _select(
        self, states: list[dict[str, Any]], observations: list[dict[str, Any]]
    ) -> list[Any]:
        """LeRobot's ``select_action`` over one block: the trials' observations and queues (all
        at the same point) stacked row by row and padded with zero rows to BLOCK, the queues
        split back after. Each row's prior noise is drawn from its trial's generator, and
        DDPM's per-step noise too (the scheduler's ``generator``, one per row)."""
        import torch
        from lerobot.utils.constants import ACTION

        n, pad = len(states), BLOCK - len(states)

        def stacked(tensors: list[Any]) -> Any:
            zeros = torch.zeros((pad, *tensors[0].shape[1:]), dtype=tensors[0].dtype)
            return torch.cat([*tensors, zeros])

        batch: dict[str, Any] = {}
        for key, value in observations[0].items():
            if isinstance(value, torch.Tensor):
                batch[key] = stacked([o[key] for o in observations])
            elif isinstance(value, list):  # the task strings, one per row
                rows = [item for o in observations for item in o[key]]
                batch[key] = rows + rows[:1] * pad
            else:  # what is not per row (e.g. None entries of the processors' transition)
                batch[key] = value
        queues = {
            key: deque(
                (
                    stacked(list(step))
                    for step in zip(*(s["queues"][key] for s in states), strict=True)
                ),
                maxlen=first.maxlen,
            )
            for key, first in states[0]["queues"].items()
        }
        # padding rows draw from generators of their own, thrown away
        generators = [s["generator"] for s in states] + [torch.Generator() for _ in range(pad)]
        noise = None
        if len(queues[ACTION]) == 0:  # a new chunk: each row's prior from its own generator
            config = self.policy.config
            size = (1, config.horizon, config.action_feature.shape[0])
            noise = torch.cat(
                [torch.randn(size, generator=g) for g in generators[:n]]
                + [torch.zeros((pad, *size[1:]))]
            )
        scheduler = self.policy.diffusion.noise_scheduler
        step = scheduler.step

        def per_row(*args: Any, generator: Any = None, **kwargs: Any) -> Any:
            return step(*args, generator=generators, **kwargs)

        self.policy._queues = queues
        scheduler.step = per_row  # DDPM's per-step noise: one generator per row
        try:
            with torch.inference_mode():
                action = self.policy.select_action(batch, noise=noise)
        finally:
            del scheduler.step
        merged = self.policy._queues
        for row, s in enumerate(states):
            s["queues"] = {
                key: deque((t[row : row + 1] for t in q), maxlen=q.maxlen)
                for key, q in merged.items()
            }
        return [action[row : row + 1] for row in range(n)]

    def close(self) -> None:
        self.policy = None
