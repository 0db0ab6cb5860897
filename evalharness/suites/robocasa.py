"""RoboCasa adapter (kitchen tasks on robosuite), written against RoboCasa's documented API.

RoboCasa is not on PyPI and needs ~10 GB of kitchen assets, so it cannot run on every machine;
it is imported lazily and, when absent, `--suite robocasa` fails with one line saying how to
install it (exit 2). Everything that does not need RoboCasa itself (task-name resolution, the
scene table, the keyword arguments for ``robosuite.make``) is plain code here, tested without it.

Protocol (PROTOCOL.md, the study's RoboCasa evaluation): 8 pick-and-place tasks; episode k is
the k-th evaluation scene, a (layout, style) pair from SCENES; the object instances come from the
evaluation split (``obj_instance_split``, default "B", RoboCasa's held-out instances); three
cameras (left, right, wrist). RoboCasa builds its kitchens with robosuite's generator
``env.rng``: its state is set in place from the episode's scene seed before every reset, so the
trials of an episode share layout, style, objects and placement, and differ only in the policy's
noise stream.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from evalharness.errors import EvalHarnessError
from evalharness.scenarios import Trial
from evalharness.suites import StepResult, package_version

INSTALL_HINT = (
    "robocasa is not on PyPI: git clone https://github.com/robocasa/robocasa && "
    "pip install -e robocasa && python robocasa/robocasa/scripts/download_kitchen_assets.py"
)

# The study's evaluation scenes: (layout id, style id), one per episode.
SCENES: tuple[tuple[int, int], ...] = ((1, 1), (2, 2), (4, 4), (6, 9), (7, 10))

# RoboCasa v0.x task names -> v1.x names (the adapter accepts either and uses whichever the
# installed RoboCasa registered).
V1_NAMES: dict[str, str] = {
    "PnPCabToCounter": "PickPlaceCabinetToCounter",
    "PnPCounterToCab": "PickPlaceCounterToCabinet",
    "PnPCounterToMicrowave": "PickPlaceCounterToMicrowave",
    "PnPCounterToSink": "PickPlaceCounterToSink",
    "PnPCounterToStove": "PickPlaceCounterToStove",
    "PnPMicrowaveToCounter": "PickPlaceMicrowaveToCounter",
    "PnPSinkToCounter": "PickPlaceSinkToCounter",
    "PnPStoveToCounter": "PickPlaceStoveToCounter",
}
V0_NAMES = {v1: v0 for v0, v1 in V1_NAMES.items()}

CAMERAS = ("robot0_agentview_left", "robot0_agentview_right", "robot0_eye_in_hand")
_OPTIONS = {
    "robot",
    "cameras",
    "camera_size",
    "obj_instance_split",
    "scenes",
    "camera_obs",
    "randomize_cameras",
    "generative_textures",
}


def resolve_task(task: str, registered: Sequence[str]) -> str:
    """The registered RoboCasa env name for `task`, given in v0.x or v1.x spelling."""
    for name in (task, V1_NAMES.get(task), V0_NAMES.get(task)):
        if name is not None and name in registered:
            return name
    raise EvalHarnessError(
        f"robocasa: task {task!r} is not registered by the installed RoboCasa"
        f" (known pick-and-place names: {', '.join(V1_NAMES)})"
    )


def scene_for(episode: int, scenes: Sequence[Sequence[int]] = SCENES) -> tuple[int, int]:
    """The (layout, style) of an episode: episode k is the k-th scene of the protocol."""
    if not 0 <= episode < len(scenes):
        raise EvalHarnessError(
            f"robocasa: episode {episode} has no scene; the protocol defines {len(scenes)}"
            " (set episodes <= that, or list more (layout, style) pairs in options.scenes)"
        )
    layout, style = scenes[episode]
    return int(layout), int(style)


def make_kwargs(
    env_name: str, scene: tuple[int, int], options: Mapping[str, Any]
) -> dict[str, Any]:
    """Keyword arguments for ``robosuite.make`` (the same as RoboCasa's own ``create_env``),
    without the controller config (which needs robosuite)."""
    unknown = set(options) - _OPTIONS
    if unknown:
        raise EvalHarnessError(
            f"robocasa: unknown option(s) {sorted(unknown)}; options are {sorted(_OPTIONS)}"
        )
    camera_obs = bool(options.get("camera_obs", True))
    size = int(options.get("camera_size", 128))
    return {
        "env_name": env_name,
        "robots": options.get("robot", "PandaOmron"),
        "camera_names": list(options.get("cameras", CAMERAS)),
        "camera_widths": size,
        "camera_heights": size,
        "has_renderer": False,
        "has_offscreen_renderer": camera_obs,
        "use_camera_obs": camera_obs,
        "camera_depths": False,
        "ignore_done": True,
        "use_object_obs": True,
        "obj_instance_split": options.get("obj_instance_split", "B"),
        "generative_textures": options.get("generative_textures"),
        "randomize_cameras": bool(options.get("randomize_cameras", False)),
        "layout_and_style_ids": [list(scene)],
        "translucent_robot": False,
    }


def _require_robocasa() -> Any:
    try:
        import robocasa  # registers the kitchen environments with robosuite
    except ModuleNotFoundError as exc:
        raise EvalHarnessError(
            f"the robocasa suite needs {exc.name!r}, which is not installed: {INSTALL_HINT}"
        ) from None
    return robocasa


class RoboCasaTaskEnv:
    """One task; one robosuite env per scene (a kitchen layout is fixed at construction)."""

    stage_names = ("grasped", "lifted")

    def __init__(self, task: str, options: Mapping[str, Any]) -> None:
        _require_robocasa()
        from robosuite.environments.base import REGISTERED_ENVS

        self.env_name = resolve_task(task, list(REGISTERED_ENVS))
        self.options = dict(options)
        self.scenes = [tuple(s) for s in self.options.get("scenes", SCENES)]
        self._envs: dict[tuple[int, int], Any] = {}
        self._env: Any = None
        self._start_z = 0.0
        self.instruction = ""
        first = self._scene_env(scene_for(0, self.scenes))
        low, high = first.action_spec
        self.action_low = np.asarray(low, dtype=np.float64)
        self.action_high = np.asarray(high, dtype=np.float64)

    def _scene_env(self, scene: tuple[int, int]) -> Any:
        if scene not in self._envs:
            import robosuite
            from robosuite.controllers import load_composite_controller_config

            kwargs = make_kwargs(self.env_name, scene, self.options)
            if kwargs["use_camera_obs"]:
                os.environ.setdefault("MUJOCO_GL", "egl")
            kwargs["controller_configs"] = load_composite_controller_config(
                controller=None, robot=kwargs["robots"]
            )
            self._envs[scene] = robosuite.make(**kwargs)
        return self._envs[scene]

    def reset(self, trial: Trial) -> Any:
        env = self._scene_env(scene_for(trial.key.episode, self.scenes))
        self._env = env
        env.rng.bit_generator.state = np.random.Generator(
            np.random.PCG64(trial.seeds.scene)
        ).bit_generator.state
        obs = env.reset()
        lang = env.get_ep_meta().get("lang", "") if hasattr(env, "get_ep_meta") else ""
        self.instruction = lang
        self._start_z = float(self._obj_pos()[2])
        return obs

    def _obj_pos(self) -> np.ndarray:
        env = self._env
        obj = env.objects["obj"]
        return np.array(env.sim.data.body_xpos[env.obj_body_id[obj.name]])

    def step(self, action: np.ndarray) -> StepResult:
        env = self._env
        obs, _reward, _done, _info = env.step(np.asarray(action, dtype=np.float64))
        grasped = bool(
            env._check_grasp(gripper=env.robots[0].gripper, object_geoms=env.objects["obj"])
        )
        lifted = bool(self._obj_pos()[2] > self._start_z + 0.04)
        return StepResult(obs, bool(env._check_success()), {"grasped": grasped, "lifted": lifted})

    def metrics(self) -> dict[str, float]:
        return {"object_height_gain": float(self._obj_pos()[2] - self._start_z)}

    def close(self) -> None:
        for env in self._envs.values():
            env.close()


class RoboCasaSuite:
    adapter = "robocasa"

    def __init__(self) -> None:
        _require_robocasa()

    def available_tasks(self) -> list[str]:
        from robosuite.environments.base import REGISTERED_ENVS

        names = set(REGISTERED_ENVS)
        return sorted(
            names
            | {v0 for v0, v1 in V1_NAMES.items() if v1 in names}
            | {v1 for v0, v1 in V1_NAMES.items() if v0 in names}
        )

    def make_env(self, task: str, options: Mapping[str, Any]) -> RoboCasaTaskEnv:
        return RoboCasaTaskEnv(task, options)

    def versions(self) -> dict[str, str]:
        return {
            "robocasa": package_version("robocasa"),
            "robosuite": package_version("robosuite"),
            "mujoco": package_version("mujoco"),
        }
