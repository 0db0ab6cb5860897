"""`--policy lerobot:DIR`: a saved LeRobot policy, loaded and driven as `lerobot-eval` drives it.

Runs in the LeRobot runtime (`evalharness runtime install lerobot`), inside the policy service;
the simulator stays in its own environment. Everything that decides the result is LeRobot's own
code, called as ``lerobot/scripts/lerobot_eval.py`` (lerobot 0.4.4) calls it:

* loading: ``PreTrainedConfig.from_pretrained(DIR)`` with ``pretrained_path = DIR`` and the
  device set to the CPU, ``make_policy(cfg, env_cfg=<LeRobot's env config of the benchmark>)``,
  ``make_pre_post_processors(cfg, pretrained_path=DIR, preprocessor_overrides=...)`` with the
  same overrides as lerobot-eval, ``make_env_pre_post_processors(env_cfg, cfg)``;
* every step: LeRobot's env observation (Meta-World: ``pixels`` = the corner2 image as the
  suite renders it in LeRobot's convention, ``agent_pos`` = ``state[:4]``), then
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

One trial at a time per policy copy (no ``act_batch``: LeRobot's action queue belongs to the
policy object); ``--policy-instances N`` serves N trials at once, their steps one after another
(the global generator is the process's: two trials drawing at once from it would draw each
other's noise, and a copy being built initialises its weights from it; the first versions did,
and the worker-count test caught both).
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

import numpy as np

from evalharness.errors import EvalHarnessError
from evalharness.policies import CONTROLLED, TrialContext, state_of
from evalharness.policies.lerobot_dir import METAWORLD_STATE_DIM, LeRobotDir, parse_lerobot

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
    """LeRobot's env config of the benchmark (what lerobot-eval's `--env.type` builds)."""
    from lerobot.envs.configs import MetaworldEnv

    if adapter == "metaworld":
        return MetaworldEnv(task=task)
    raise EvalHarnessError(f"no LeRobot env mapping for suite adapter {adapter!r}")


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
        with _GLOBAL_GENERATOR:
            self.policy.reset()
        self._rng = torch.Generator().manual_seed(ctx.noise_seed).get_state()
        self._instruction = ctx.instruction

    def _env_observation(self, obs: Any) -> dict[str, Any]:
        """The observation LeRobot's Meta-World env returns (``_format_raw_obs``), batched as
        its vector env batches it (one env)."""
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

    def act(self, obs: Any) -> np.ndarray:
        import torch
        from lerobot.envs.utils import preprocess_observation
        from lerobot.utils.constants import ACTION

        if self.policy is None or self._rng is None:
            raise EvalHarnessError(f"{self.spec}: act before reset")
        with _GLOBAL_GENERATOR:  # the whole step: processors included, nothing else draws
            observation = preprocess_observation(self._env_observation(obs))
            observation["task"] = [self._instruction]
            observation = self.env_pre(observation)
            observation = self.pre(observation)
            with torch.random.fork_rng(devices=[]):
                torch.set_rng_state(self._rng)
                with torch.inference_mode():
                    action = self.policy.select_action(observation)
                self._rng = torch.get_rng_state()
            action = self.post(action)
            action = self.env_post({ACTION: action})[ACTION]
        out = action.to("cpu").numpy()
        if out.ndim != 2 or out.shape[0] != 1:
            raise EvalHarnessError(f"{self.spec}: select_action returned shape {out.shape}")
        return np.asarray(out[0], dtype=np.float64)

    def close(self) -> None:
        self.policy = None
