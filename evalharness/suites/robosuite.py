"""robosuite adapter (robosuite 1.5, MuJoCo 3.3; Panda arm by default).

Episode = an object layout, drawn by robosuite's own placement samplers from the episode's scene
seed: the env's generator state is set in place (``env.rng.bit_generator.state``) before every
reset; replacing ``env.rng`` would not reach the samplers, which hold a reference to it. Resets
are soft (``hard_reset=False``: ``sim.reset()`` = ``mj_resetData`` plus robosuite's internal
reset), chosen once for all trials: hard and soft resets map a seed to different layouts, and a
hard reset costs ~0.8 s here (it rebuilds the model). What robosuite samples when it builds the
model (Lift's cube size, say) is therefore fixed by a constant construction seed, the same in
every worker; the episode's scene is the object placement.
robosuite's GymWrapper is not used (under gymnasium 1.x its ``reset(seed=)`` has no effect).

Observations are robosuite's observation dict (low-dimensional by default; camera images with
``camera_obs = true``, which needs ``MUJOCO_GL=egl`` or ``osmesa``), plus two entries the adapter
adds for scripted experts: ``grasp_pos`` (the point to grasp), for tasks with a goal
``target_pos``, and for Door ``hinge_pos`` (a point on the hinge axis).
Stage flags: ``approach`` (end effector within 5 cm of ``grasp_pos``),
``grasped`` (robosuite's finger-pad contact check), ``lifted`` (object 4 cm above its start).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from evalharness.errors import EvalHarnessError
from evalharness.scenarios import Trial
from evalharness.suites import StepResult, package_version

CONSTRUCTION_SEED = 0

# What robosuite 1.5 logs when it is imported, in every process that imports it: advice about
# its private macro file and optional extras (robosuite_models, mink) that no suite here uses.
_IMPORT_NOISE = ("private macro file", "setup_macros.py", "robosuite_models", "mink-based")


def _drop_import_noise(record: logging.LogRecord) -> bool:
    return not any(text in record.getMessage() for text in _IMPORT_NOISE)


def quiet_robosuite_logs() -> None:
    """Drop robosuite's import-time advice (5 lines per process) and keep its real warnings.
    A filter on its logger, installed before robosuite is first imported: robosuite resets the
    logger's level and adds its handler at import, but leaves filters alone."""
    logger = logging.getLogger("robosuite_logs")
    if _drop_import_noise not in logger.filters:
        logger.addFilter(_drop_import_noise)


# Installed when this adapter module is imported: the worker forkserver imports it just before
# robosuite itself (see suites.ResolvedSuite.modules), so no worker prints the advice either.
quiet_robosuite_logs()
OPTIONS = {"robot", "controller", "camera_obs", "cameras", "camera_size", "control_freq"}


@dataclass(frozen=True)
class RobosuiteTask:
    """How to read one robosuite task: the object to grasp, where to grasp it, where it goes."""

    instruction: str
    grasped_object: Callable[[Any], Any]
    grasp_pos: Callable[[Any], np.ndarray]
    target_pos: Callable[[Any], np.ndarray] | None = None
    stages: tuple[str, ...] = ("approach", "grasped", "lifted")
    extras: Callable[[Any], dict[str, np.ndarray]] | None = None  # more observation entries


def _body_pos(env: Any, obj: Any) -> np.ndarray:
    return np.array(env.sim.data.body_xpos[env.sim.model.body_name2id(obj.root_body)])


def _site_pos(env: Any, site: str) -> np.ndarray:
    return np.array(env.sim.data.site_xpos[env.sim.model.site_name2id(site)])


def _hinge_pos(env: Any) -> np.ndarray:
    return np.array(env.sim.data.xanchor[env.sim.model.joint_name2id(env.door.joints[0])])


def _can(env: Any) -> Any:
    return env.objects[env.object_to_id["can"]]


TASKS: dict[str, RobosuiteTask] = {
    "Lift": RobosuiteTask(
        "lift the red cube",
        lambda e: e.cube,
        lambda e: _body_pos(e, e.cube),
        stages=("approach", "grasped"),
    ),
    "Stack": RobosuiteTask(
        "stack the red cube on the green cube",
        lambda e: e.cubeA,
        lambda e: _body_pos(e, e.cubeA),
        lambda e: _body_pos(e, e.cubeB),
    ),
    "PickPlaceCan": RobosuiteTask(
        "pick up the can and place it in its bin",
        _can,
        lambda e: _body_pos(e, _can(e)),
        lambda e: np.array(e.target_bin_placements[e.object_to_id["can"]]),
    ),
    "NutAssemblySquare": RobosuiteTask(
        "fit the square nut onto the square peg",
        lambda e: e.nuts[0],
        lambda e: _site_pos(e, e.nuts[0].important_sites["handle"]),
        lambda e: np.array(e.sim.data.body_xpos[e.peg1_body_id]),
    ),
    "Door": RobosuiteTask(
        "open the door",
        lambda e: e.door,
        lambda e: np.array(e._handle_xpos),
        stages=("approach", "grasped"),
        extras=lambda e: {"hinge_pos": _hinge_pos(e)},
    ),
}


def _import_robosuite() -> Any:
    quiet_robosuite_logs()
    try:
        import robosuite
    except ModuleNotFoundError as exc:
        raise EvalHarnessError(
            f"the robosuite suite needs {exc.name!r}: pip install 'evalharness[robosuite]'"
        ) from None
    logging.getLogger("robosuite_logs").setLevel(logging.WARNING)
    return robosuite


def make_kwargs(task: str, options: Mapping[str, Any], horizon: int) -> dict[str, Any]:
    """The keyword arguments for ``robosuite.make`` (also used by the RoboCasa adapter)."""
    unknown = set(options) - OPTIONS
    if unknown:
        raise EvalHarnessError(
            f"robosuite: unknown option(s) {sorted(unknown)}; options are {sorted(OPTIONS)}"
        )
    camera_obs = bool(options.get("camera_obs", False))
    cameras = list(options.get("cameras", ["agentview"]))
    size = int(options.get("camera_size", 128))
    kwargs: dict[str, Any] = {
        "env_name": task,
        "robots": options.get("robot", "Panda"),
        "has_renderer": False,
        "has_offscreen_renderer": camera_obs,
        "use_camera_obs": camera_obs,
        "hard_reset": False,
        "ignore_done": True,
        "horizon": horizon,
        "reward_shaping": False,
        "control_freq": int(options.get("control_freq", 20)),
        # The model (e.g. Lift's cube size) is sampled once at construction: a fixed seed makes
        # it identical in every worker; soft resets then vary only the placements.
        "seed": CONSTRUCTION_SEED,
    }
    if camera_obs:
        kwargs.update(camera_names=cameras, camera_heights=size, camera_widths=size)
    return kwargs


class RobosuiteTaskEnv:
    def __init__(
        self,
        task: str,
        options: Mapping[str, Any],
        horizon: int = 1000,
    ) -> None:
        robosuite = _import_robosuite()
        from robosuite.controllers import load_composite_controller_config

        kwargs = make_kwargs(task, options, horizon)
        if kwargs["use_camera_obs"]:
            os.environ.setdefault("MUJOCO_GL", "egl")
        kwargs["controller_configs"] = load_composite_controller_config(
            controller=options.get("controller"), robot=kwargs["robots"]
        )
        self.task = task
        self.info = TASKS[task]
        self._env = robosuite.make(**kwargs)
        low, high = self._env.action_spec
        self.action_low = np.asarray(low, dtype=np.float64)
        self.action_high = np.asarray(high, dtype=np.float64)
        self.instruction = self.info.instruction
        self.stage_names = self.info.stages
        self._start_z = 0.0

    def reset(self, trial: Trial) -> dict[str, Any]:
        env = self._env
        env.horizon = trial.horizon
        # in place: the placement samplers hold a reference to this very generator
        env.rng.bit_generator.state = np.random.Generator(
            np.random.PCG64(trial.seeds.scene)
        ).bit_generator.state
        obs = env.reset()
        self._start_z = float(self.info.grasp_pos(env)[2])
        return self._augment(obs)

    def _augment(self, obs: dict[str, Any]) -> dict[str, Any]:
        obs = dict(obs)
        obs["grasp_pos"] = self.info.grasp_pos(self._env)
        if self.info.target_pos is not None:
            obs["target_pos"] = self.info.target_pos(self._env)
        if self.info.extras is not None:
            obs.update(self.info.extras(self._env))
        return obs

    def step(self, action: np.ndarray) -> StepResult:
        env = self._env
        obs, _reward, _done, _info = env.step(np.asarray(action, dtype=np.float64))
        obs = self._augment(obs)
        eef = obs["robot0_eef_pos"]
        stages = {
            "approach": bool(np.linalg.norm(eef - obs["grasp_pos"]) < 0.05),
            "grasped": bool(
                env._check_grasp(
                    gripper=env.robots[0].gripper, object_geoms=self.info.grasped_object(env)
                )
            ),
        }
        if "lifted" in self.stage_names:
            stages["lifted"] = bool(obs["grasp_pos"][2] > self._start_z + 0.04)
        return StepResult(obs, bool(env._check_success()), stages)

    def mujoco(self) -> tuple[Any, Any]:
        """The MuJoCo model and data (read-only use: replay renders cameras and reads time)."""
        return self._env.sim.model._model, self._env.sim.data._data

    def poses(self, obs: Mapping[str, Any]) -> dict[str, tuple[Any, Any]]:
        """Every pose the observation holds: ``<name>_pos`` with ``<name>_quat`` (robosuite's
        x y z w), e.g. robot0_eef and the task's objects."""
        out = {}
        for name, value in obs.items():
            if name.endswith("_pos") and f"{name[:-4]}_quat" in obs:
                out[name[:-4]] = (np.asarray(value), np.asarray(obs[f"{name[:-4]}_quat"]))
        return out

    def metrics(self) -> dict[str, float]:
        """Height gained by the grasped object, and its distance to the target if any."""
        pos = self.info.grasp_pos(self._env)
        out = {"object_height_gain": float(pos[2] - self._start_z)}
        if self.info.target_pos is not None:
            out["object_to_target"] = float(np.linalg.norm(pos - self.info.target_pos(self._env)))
        return out

    def close(self) -> None:
        self._env.close()


class RobosuiteSuite:
    adapter = "robosuite"

    def __init__(self) -> None:
        _import_robosuite()

    def available_tasks(self) -> list[str]:
        return list(TASKS)

    def make_env(self, task: str, options: Mapping[str, Any]) -> RobosuiteTaskEnv:
        return RobosuiteTaskEnv(task, options)

    def versions(self) -> dict[str, str]:
        return {"robosuite": package_version("robosuite"), "mujoco": package_version("mujoco")}
