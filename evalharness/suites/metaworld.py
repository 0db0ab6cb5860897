"""Meta-World v3 adapter (gymnasium API, MuJoCo).

Episode = a task variation: the object and goal placement (Meta-World's ``rand_vec``), drawn
from the episode's scene seed exactly the way Meta-World draws it (``seeded_rand_vec`` with the
env's ``np_random``, including its rejection loops), then frozen. Every reset runs
``mj_resetData`` (inside gymnasium's MujocoEnv.reset), so no state survives from earlier trials.
Observations are the 39-d goal-observable vector of the MT benchmarks. With the option
``camera_obs = true`` they are a dict: ``state`` (that vector) and, when the policy reads images
(a plugin says ``needs_images = False`` otherwise), ``<camera>_image`` for each of ``cameras``
(Meta-World's ``corner``, ``corner2``, ``corner3``, ``corner4``, ``topview``, ``behindGripper``,
``gripperPOV``; default ``["corner"]``): ``camera_size`` x ``camera_size`` x 3 uint8, upright
(Meta-World's cameras were authored for mujoco-py's bottom-up images, so MuJoCo's renderer
gives them upside down and the adapter flips them), rendered offscreen (``MUJOCO_GL``, default
egl) after the reset and after every step, without shadows, reflections and multisampling (on a
CPU they cost 10x the rest of the frame).

``image_convention = "lerobot"`` renders as LeRobot's Meta-World env (lerobot 0.4.4,
``lerobot/envs/metaworld.py``) for LeRobot policies: the ``corner2`` camera moved to
(0.75, 0.075, 0.7) (``model.cam_pos[2]``, as LeRobot sets it), rendered by Meta-World's own
``env.render()`` (gymnasium's MuJoCo renderer, full quality: shadows, reflections,
multisampling) at ``camera_size`` and rotated by 180 degrees (``np.flip(image, (0, 1))``), the
only camera (``cameras = ["corner2"]``). The default, ``"upright"``, is the convention above.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from evalharness.errors import EvalHarnessError
from evalharness.scenarios import Trial
from evalharness.seeding import generator
from evalharness.suites import StepResult, package_version

# Tasks whose `near_object` / `grasp_success` info entries are placeholders or distances, not
# flags (read off metaworld 3.1.1's envs/sawyer_*_v3.py): those stages are not reported.
_NO_APPROACH = {"reach-v3", "reach-wall-v3", "door-close-v3"}
_NO_GRASP = {
    "dial-turn-v3",
    "door-close-v3",
    "drawer-close-v3",
    "faucet-close-v3",
    "faucet-open-v3",
    "handle-press-side-v3",
    "handle-press-v3",
    "plate-slide-back-side-v3",
    "plate-slide-back-v3",
    "plate-slide-side-v3",
    "plate-slide-v3",
    "reach-v3",
    "reach-wall-v3",
    "window-close-v3",
    "window-open-v3",
}
OPTIONS = {"goal_observable", "camera_obs", "cameras", "camera_size", "image_convention"}
CONVENTIONS = ("upright", "lerobot")
LEROBOT_CAMERA_POS = (0.75, 0.075, 0.7)  # lerobot/envs/metaworld.py, MetaworldEnv._make_envs_task
CAMERAS = ("corner", "corner2", "corner3", "corner4", "topview", "behindGripper", "gripperPOV")


def _default_instruction(task: str) -> str:
    return task.removesuffix("-v3").replace("-", " ")


def camera_options(options: Mapping[str, Any]) -> tuple[bool, list[str], int]:
    camera_obs = options.get("camera_obs", False)
    cameras = options.get("cameras", ["corner"])
    size = options.get("camera_size", 128)
    if not isinstance(camera_obs, bool):
        raise EvalHarnessError(f"metaworld: camera_obs must be true or false, got {camera_obs!r}")
    if (
        not isinstance(cameras, list)
        or not cameras
        or not all(isinstance(c, str) and c in CAMERAS for c in cameras)
        or len(set(cameras)) != len(cameras)
    ):
        raise EvalHarnessError(
            f"metaworld: cameras must be a list of distinct names from {', '.join(CAMERAS)};"
            f" got {cameras!r}"
        )
    if isinstance(size, bool) or not isinstance(size, int) or not 16 <= size <= 2048:
        raise EvalHarnessError(
            f"metaworld: camera_size must be an integer in 16..2048, got {size!r}"
        )
    return camera_obs, cameras, size


def image_convention(options: Mapping[str, Any]) -> str:
    """'upright' (default) or 'lerobot' (LeRobot's Meta-World env: corner2 only)."""
    convention = options.get("image_convention", "upright")
    if convention not in CONVENTIONS:
        raise EvalHarnessError(
            f"metaworld: image_convention must be one of {', '.join(CONVENTIONS)},"
            f" got {convention!r}"
        )
    if convention == "lerobot" and options.get("cameras", ["corner"]) != ["corner2"]:
        raise EvalHarnessError(
            'metaworld: image_convention = "lerobot" renders LeRobot\'s one camera:'
            ' set cameras = ["corner2"]'
        )
    return str(convention)


def check_option_values(options: Mapping[str, Any]) -> None:
    """Refuse bad camera settings before any trial runs (`ResolvedSuite.check_options`)."""
    camera_options(options)
    image_convention(options)


class MetaWorldTaskEnv:
    def __init__(self, task: str, options: Mapping[str, Any], render: bool = True) -> None:
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS

        unknown = set(options) - OPTIONS
        if unknown:
            raise EvalHarnessError(
                f"metaworld: unknown option(s) {sorted(unknown)}; options are {sorted(OPTIONS)}"
            )
        self.camera_obs, self.cameras, self.camera_size = camera_options(options)
        self.convention = image_convention(options)
        self.render = self.camera_obs and render  # only for a policy that reads images
        self.task = task
        if self.convention == "lerobot":  # Meta-World's own renderer, as LeRobot's env
            size = self.camera_size
            self._env = ALL_V3_ENVIRONMENTS[task](
                render_mode="rgb_array", camera_name="corner2", width=size, height=size
            )
            self._env.model.cam_pos[2] = LEROBOT_CAMERA_POS
        else:
            self._env = ALL_V3_ENVIRONMENTS[task]()
        self._renderer: Any = None
        self._env._partially_observable = not bool(options.get("goal_observable", True))
        try:  # recompute the observation space after changing observability
            del self._env.sawyer_observation_space
        except AttributeError:
            pass
        self._env._set_task_called = True
        self.instruction = _default_instruction(task)
        space: Any = self._env.action_space
        self.action_low = np.asarray(space.low, dtype=np.float64)
        self.action_high = np.asarray(space.high, dtype=np.float64)
        stages = []
        if task not in _NO_APPROACH:
            stages.append("near_object")
        if task not in _NO_GRASP:
            stages.append("grasped")
        self.stage_names = tuple(stages)
        self._approach, self._grasp = "near_object" in stages, "grasped" in stages
        self._info: dict[str, Any] = {}

    def reset(self, trial: Trial) -> np.ndarray:
        env = self._env
        env.max_path_length = trial.horizon
        env._freeze_rand_vec = False
        env.seeded_rand_vec = True
        env.np_random = generator(trial.seeds.scene)
        obs, _ = env.reset()
        env._freeze_rand_vec = True
        self._info = {}
        if self.render:
            # Meta-World's reset runs reset_model twice (its own call, then gymnasium's) and
            # moves the goal marker (a site) after the last kinematics pass: without this, the
            # first frame shows the marker at the goal of the first, discarded draw
            import mujoco

            mujoco.mj_forward(env.model, env.data)
        return self._observe(obs)

    def _observe(self, state: np.ndarray) -> Any:
        if not self.camera_obs:
            return state
        obs: dict[str, Any] = {"state": state}
        if self.render and self.convention == "lerobot":
            obs["corner2_image"] = np.ascontiguousarray(np.flip(self._env.render(), (0, 1)))
        elif self.render:
            if self._renderer is None:
                self._renderer = self._make_renderer()
            for camera in self.cameras:
                self._renderer.update_scene(self._env.data, camera=camera)
                flags = self._renderer.scene.flags  # shadows and reflections: 10x the CPU time
                flags[self._no_shadow] = 0
                flags[self._no_reflection] = 0
                obs[f"{camera}_image"] = np.ascontiguousarray(self._renderer.render()[::-1])
        return obs

    def _make_renderer(self) -> Any:
        import mujoco

        size = self.camera_size
        self._no_shadow = mujoco.mjtRndFlag.mjRND_SHADOW
        self._no_reflection = mujoco.mjtRndFlag.mjRND_REFLECTION
        self._env.model.vis.quality.offsamples = 0  # no multisampling (a visual setting only)
        try:
            return mujoco.Renderer(self._env.model, size, size)
        except Exception as exc:  # no OpenGL context: MUJOCO_GL was unset when mujoco loaded
            raise EvalHarnessError(
                f"metaworld: cannot render cameras ({type(exc).__name__}: {exc}); set"
                " MUJOCO_GL=egl (or osmesa) before the simulator is imported"
            ) from None

    def step(self, action: np.ndarray) -> StepResult:
        obs, _reward, _terminated, _truncated, info = self._env.step(
            np.asarray(action, dtype=np.float32)
        )
        self._info = info
        obs = self._observe(obs)
        stages = {}
        if self._approach:
            stages["near_object"] = bool(info["near_object"])
        if self._grasp:
            stages["grasped"] = bool(info["grasp_success"])
        return StepResult(obs, bool(info["success"]), stages)

    # Meta-World's cameras were authored for mujoco-py, whose images came out bottom-up: rendered
    # correctly they are upside down, so replay flips them (corner..corner4 look right then).
    flip_cameras = True

    def mujoco(self) -> tuple[Any, Any]:
        """The MuJoCo model and data (read-only use: replay renders cameras and reads time)."""
        return self._env.model, self._env.data

    def poses(self, obs: Any) -> dict[str, tuple[Any, Any]]:
        """Poses (position, quaternion x y z w) of the hand (its MuJoCo body), the object and the
        goal (positions from the observation: hand 0:3, object 4:7, goal 36:39). The object's
        frame has no rotation: Meta-World's tasks fill the observation's quaternion in two
        conventions (MuJoCo's w x y z, or scipy's x y z w), so it cannot be read uniformly."""
        o = np.asarray(obs["state"] if isinstance(obs, Mapping) else obs, dtype=np.float64)
        w, x, y, z = (float(v) for v in self._env.data.body("hand").xquat)
        identity = (0.0, 0.0, 0.0, 1.0)
        out = {"hand": (o[0:3], (x, y, z, w)), "object": (o[4:7], identity)}
        if o.shape[0] >= 39 and np.any(o[36:39]):
            out["goal"] = (o[36:39], identity)
        return out

    def metrics(self) -> dict[str, float]:
        """Distance of the object to its target at the end of the trial."""
        return {"obj_to_target": float(self._info.get("obj_to_target", np.nan))}

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
        self._env.close()


class MetaWorldSuite:
    adapter = "metaworld"

    def __init__(self) -> None:
        import metaworld  # noqa: F401  (ModuleNotFoundError -> install hint in load_adapter)

        self.cameras = True

    def without_cameras(self) -> None:
        """The policy reads no images: observations keep their dict shape without them."""
        self.cameras = False

    def available_tasks(self) -> list[str]:
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS

        return list(ALL_V3_ENVIRONMENTS)

    def make_env(self, task: str, options: Mapping[str, Any]) -> MetaWorldTaskEnv:
        return MetaWorldTaskEnv(task, options, self.cameras)

    def versions(self) -> dict[str, str]:
        return {
            "metaworld": package_version("metaworld"),
            "mujoco": package_version("mujoco"),
            "gymnasium": package_version("gymnasium"),
        }
