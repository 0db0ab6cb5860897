"""LIBERO adapter (hf-libero 0.1.4 on robosuite 1.4.0, run in the `libero` runtime).

Its trials run in worker processes of the runtime's interpreter (`evalharness.runtime`; LIBERO
needs robosuite 1.4, the robosuite suite 1.5); this module is imported on both sides and imports
LIBERO only when it builds an env, in a worker.

Tasks: the benchmark's, in LIBERO's task-map order (`libero_tasks.json`, generated from
`libero/libero/benchmark/libero_suite_task_map.py` and the BDDL files; a test checks it against
the installed LIBERO). The instruction is LIBERO's `task.language` (from the task's file name),
the prompt openpi and OpenVLA give their policies.

Episode e = the task's fixed initial state e (`init_files/<suite>/<task>.pruned_init`, 50 per
task), set explicitly from the trial key after a reset, as openpi and OpenVLA do
(`env.reset()` then `env.set_init_state(init_states[e])`), never from a reset counter (LeRobot
advances it on every reset, so its results depend on the number of parallel envs). Before the
reset the global NumPy generator is seeded from the scene seed (`env.seed`, which is all LIBERO's
seed does): LIBERO places fixtures with it, and the flattened state does not cover them (with
``env_seed = N`` instead, the generator is where openpi's and OpenVLA's loop leaves it:
``env.seed(N)`` once per task, then one reset per earlier episode; see `_openpi_state`). Then
`wait_steps` no-op actions ``[0]*6 + [-1]`` let the objects settle (10, as openpi and OpenVLA);
they are not counted in the horizon. The initial states are read without torch and without
unpickling arbitrary objects: they are NumPy arrays pickled in torch's zip format, and only
NumPy's array constructors are allowed.

Observations: LIBERO's dict unchanged (``agentview_image``, ``robot0_eye_in_hand_image``: H x W x 3
uint8 as robosuite renders them, upside down: openpi and OpenVLA rotate them by 180 degrees;
``robot0_eef_pos``, ``robot0_eef_quat`` (x y z w), ``robot0_gripper_qpos``, every object's pose),
plus ``robot0_eef_mat`` (the OSC controller's end-effector rotation matrix, which LeRobot's env
reads), ``state``: openpi's 8-d vector (eef position, axis-angle, gripper qpos), and for goals that
place one movable object (``In``/``On``) ``grasp_pos`` (the object) and ``target_pos`` (where it
goes), which scripted experts use. Cameras are rendered only with ``camera_obs = true`` and when
the policy reads images (the oracle does not).
Success: LIBERO's own goal predicates (``_check_success``, the ``done`` of its step).
Stages, for those pick-and-place goals: ``approach`` (end effector within 5 cm of the object),
``grasped`` (robosuite's both-finger-pads contact check), ``lifted`` (object 4 cm above its start).
"""

from __future__ import annotations

import io
import json
import logging
import os
import pickle
import zipfile
from collections.abc import Mapping
from functools import cache
from importlib import resources
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from evalharness.errors import EvalHarnessError
from evalharness.scenarios import Scenario, Trial
from evalharness.suites import StepResult

OPTIONS = {"camera_obs", "cameras", "camera_size", "wait_steps", "control_freq", "env_seed"}
NOOP = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0])
INIT_STATES = 50  # per task, in every suite (a test checks the installed files)


@cache
def task_table() -> dict[str, dict[str, Any]]:
    """Every LIBERO task: its suite folder, language, goal predicates and objects."""
    text = resources.files("evalharness.suites").joinpath("libero_tasks.json").read_text()
    tasks: dict[str, dict[str, Any]] = json.loads(text)["tasks"]
    return tasks


def pick_and_place(task: str) -> tuple[str, str] | None:
    """(object, target) when the task's goal is to put one movable object in or on something."""
    info = task_table()[task]
    goal = info["goal"]
    if len(goal) == 1 and goal[0][0] in ("in", "on") and goal[0][1] in info["objects"]:
        return goal[0][1], goal[0][2]
    return None


class _ArraysOnly(pickle.Unpickler):
    ALLOWED: ClassVar[set[tuple[str, str]]] = {
        ("numpy.core.multiarray", "_reconstruct"),
        ("numpy._core.multiarray", "_reconstruct"),
        ("numpy", "ndarray"),
        ("numpy", "dtype"),
        ("_codecs", "encode"),
    }

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) not in self.ALLOWED:
            raise pickle.UnpicklingError(f"refused {module}.{name} in a LIBERO init-state file")
        return super().find_class(module, name)


def load_init_states(path: Path) -> np.ndarray:
    """A `.pruned_init` file: (n_states, state_dim) float64 (torch's zip format, NumPy inside)."""
    with zipfile.ZipFile(path) as archive:
        name = next(n for n in archive.namelist() if n.endswith("data.pkl"))
        states = _ArraysOnly(io.BytesIO(archive.read(name))).load()
    return np.asarray(states, dtype=np.float64)


def _quiet_robosuite() -> None:
    """robosuite 1.4 advises about its private macro file on every import: drop that."""

    def keep(record: logging.LogRecord) -> bool:
        return not any(t in record.getMessage() for t in ("private macro file", "setup_macros"))

    logger = logging.getLogger("robosuite_logs")
    if not any(getattr(f, "__name__", "") == "keep" for f in logger.filters):
        logger.addFilter(keep)


def _libero_root() -> Path:
    if "LIBERO_CONFIG_PATH" not in os.environ:  # LIBERO would prompt and write ~/.libero
        raise EvalHarnessError(
            "LIBERO runs in the libero runtime's workers (LIBERO_CONFIG_PATH is not set)"
        )
    _quiet_robosuite()
    try:
        import libero.libero
    except ModuleNotFoundError as exc:
        raise EvalHarnessError(
            f"the LIBERO suite needs {exc.name!r}: evalharness runtime install libero"
        ) from None
    return Path(libero.libero.__file__).parent


def _axis_angle(quat: np.ndarray) -> np.ndarray:
    """x y z w quaternion -> axis-angle (robosuite's quat2axisangle, as openpi uses it)."""
    q = np.asarray(quat, dtype=np.float64)
    w = float(np.clip(q[3], -1.0, 1.0))
    den = np.sqrt(1.0 - w * w)
    if np.isclose(den, 0.0):
        return np.zeros(3)
    return q[:3] * 2.0 * np.arccos(w) / den


def _quat_to_matrix(quat: np.ndarray) -> np.ndarray:
    """x y z w quaternion -> rotation matrix."""
    x, y, z, w = np.asarray(quat, dtype=np.float64) / np.linalg.norm(quat)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


class LiberoTaskEnv:
    def __init__(self, task: str, options: Mapping[str, Any], cameras: bool = True) -> None:
        unknown = set(options) - OPTIONS
        if unknown:
            raise EvalHarnessError(
                f"libero: unknown option(s) {sorted(unknown)}; options are {sorted(OPTIONS)}"
            )
        root = _libero_root()
        from libero.libero.envs.env_wrapper import ControlEnv

        info = task_table()[task]
        self.task = task
        self.instruction = info["language"]
        self.wait_steps = int(options.get("wait_steps", 10))
        self.init_states = load_init_states(
            root / "init_files" / info["suite"] / f"{task}.pruned_init"
        )
        render = bool(options.get("camera_obs", True)) and cameras
        size = int(options.get("camera_size", 256))
        self._env = ControlEnv(
            bddl_file_name=str(root / "bddl_files" / info["suite"] / f"{task}.bddl"),
            use_camera_obs=render,
            has_renderer=False,
            has_offscreen_renderer=render,
            camera_names=list(options.get("cameras", ["agentview", "robot0_eye_in_hand"])),
            camera_heights=size,
            camera_widths=size,
            control_freq=int(options.get("control_freq", 20)),
            # robosuite raises past its horizon (1000); the harness ends trials itself
            ignore_done=True,
        )
        env_seed = options.get("env_seed", "scene")
        if env_seed != "scene" and (isinstance(env_seed, bool) or not isinstance(env_seed, int)):
            raise EvalHarnessError(
                f'libero: env_seed must be "scene" or an integer (openpi\'s: 7), got {env_seed!r}'
            )
        self.env_seed = env_seed
        self._rng_before_reset: list[Any] = []  # env_seed = N: NumPy's state before reset k
        self.target = pick_and_place(task)
        self.stage_names: tuple[str, ...] = ("approach", "grasped", "lifted") if self.target else ()
        self.action_low = -np.ones(7)
        self.action_high = np.ones(7)
        self._start_z = 0.0
        self._grasp_offset = np.zeros(3)

    def reset(self, trial: Trial) -> dict[str, Any]:
        episode = trial.key.episode
        if not 0 <= episode < len(self.init_states):
            raise EvalHarnessError(
                f"libero: task {self.task} has {len(self.init_states)} initial states;"
                f" episode {episode} does not exist (episodes must be <= {len(self.init_states)})"
            )
        env = self._env
        if self.env_seed == "scene":
            env.seed(trial.seeds.scene % 2**32)  # LIBERO's fixture placement uses np.random
        else:
            np.random.set_state(self._openpi_state(episode))  # noqa: NPY002 (LIBERO's RNG)
        env.reset()
        obs = env.set_init_state(self.init_states[episode])
        for _ in range(self.wait_steps):
            obs, _reward, _done, _info = env.step(NOOP)
        if self.target is not None:
            self._start_z = float(self._pos(self.target[0])[2])
            self._grasp_offset = self._rim_offset(self.target[0], obs)
        return self._augment(obs)

    def _openpi_state(self, episode: int) -> Any:
        """NumPy's global state before episode e's reset in openpi's and OpenVLA's LIBERO loop:
        ``env.seed(N)`` once per task, then episodes 0, 1, ... in order on that env, each one
        ``env.reset()`` (which draws the fixtures from the global generator; stepping and
        set_init_state draw nothing). Found by running the resets once per env and caching the
        states, so that episode e is the same whatever ran before it here."""
        states = self._rng_before_reset
        if not states:
            np.random.seed(int(self.env_seed) % 2**32)  # noqa: NPY002 (LIBERO's own RNG)
            states.append(np.random.get_state())  # noqa: NPY002
        while len(states) <= episode:
            np.random.set_state(states[-1])  # noqa: NPY002
            self._env.reset()
            states.append(np.random.get_state())  # noqa: NPY002
        return states[episode]

    def _rim_offset(self, name: str, obs: Mapping[str, Any]) -> np.ndarray:
        """Where to grasp an object wider than the open gripper (a bowl, a plate): on its rim,
        along the fingers' closing axis, 1.5 cm inside its collision extent and below its top;
        narrower objects are grasped at their body origin (zero offset)."""
        inner = self._env.env
        model, data = inner.sim.model._model, inner.sim.data._data
        body = inner.obj_body_id[name]
        geoms = np.flatnonzero(
            (model.body_rootid[model.geom_bodyid] == body) & (model.geom_contype != 0)
        )
        if len(geoms) == 0:
            return np.zeros(3)
        signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)])
        corners = model.geom_aabb[geoms, None, :3] + signs[None] * model.geom_aabb[geoms, None, 3:]
        rotations = data.geom_xmat[geoms].reshape(-1, 3, 3)
        world = np.einsum("gij,gkj->gki", rotations, corners) + data.geom_xpos[geoms, None]
        low, high = world.reshape(-1, 3).min(0), world.reshape(-1, 3).max(0)
        origin = self._pos(name)
        fingers = _quat_to_matrix(obs["robot0_eef_quat"])[:, 1]  # the fingers slide along y
        fingers[2] = 0.0
        fingers /= np.linalg.norm(fingers)
        half = float(np.abs((high - low) / 2 @ np.abs(fingers)))
        if half < 0.035:  # fits between the open fingers (4 cm each side)
            return np.zeros(3)
        center = (low + high) / 2
        point = center + fingers * (half - 0.015)
        point[2] = high[2] - 0.015
        return np.asarray(point - origin)

    def _pos(self, name: str) -> np.ndarray:
        return np.array(self._env.env.object_states_dict[name].get_geom_state()["pos"])

    def _augment(self, obs: dict[str, Any]) -> dict[str, Any]:
        obs = dict(obs)
        # the OSC controller's end-effector rotation (from its last update), which LeRobot's
        # LIBERO env gives its policies as robot_state.eef.mat (lerobot/envs/libero.py)
        obs["robot0_eef_mat"] = np.array(self._env.env.robots[0].controller.ee_ori_mat)
        obs["state"] = np.concatenate(
            [
                obs["robot0_eef_pos"],
                _axis_angle(obs["robot0_eef_quat"]),
                obs["robot0_gripper_qpos"],
            ]
        )
        if self.target is not None:
            obs["object_pos"] = self._pos(self.target[0])
            obs["grasp_pos"] = obs["object_pos"] + self._grasp_offset
            obs["target_pos"] = self._pos(self.target[1])
        return obs

    def step(self, action: np.ndarray) -> StepResult:
        obs, _reward, done, _info = self._env.step(np.asarray(action, dtype=np.float64))
        obs = self._augment(obs)
        stages: dict[str, bool] = {}
        if self.target is not None:
            inner = self._env.env
            stages = {
                "approach": bool(np.linalg.norm(obs["robot0_eef_pos"] - obs["grasp_pos"]) < 0.05),
                "grasped": bool(
                    inner._check_grasp(
                        gripper=inner.robots[0].gripper,
                        object_geoms=inner.get_object(self.target[0]),
                    )
                ),
                "lifted": bool(obs["object_pos"][2] > self._start_z + 0.04),
            }
        return StepResult(obs, bool(done), stages)

    def mujoco(self) -> tuple[Any, Any]:
        """The MuJoCo model and data (read-only use: replay renders cameras and reads time)."""
        inner = self._env.env
        return inner.sim.model._model, inner.sim.data._data

    def poses(self, obs: Mapping[str, Any]) -> dict[str, tuple[Any, Any]]:
        """The end effector (robosuite's x y z w quaternion) and every object of the task, from
        the simulator (MuJoCo's w x y z body quaternions, reordered)."""
        out = {
            "robot0_eef": (np.asarray(obs["robot0_eef_pos"]), np.asarray(obs["robot0_eef_quat"]))
        }
        _, data = self.mujoco()
        for name, body in self._env.env.obj_body_id.items():
            w, x, y, z = (float(v) for v in data.xquat[body])
            out[name] = (np.array(data.xpos[body]), np.array([x, y, z, w]))
        return out

    def metrics(self) -> dict[str, float]:
        if self.target is None:
            return {}
        pos = self._pos(self.target[0])
        return {
            "object_height_gain": float(pos[2] - self._start_z),
            "object_to_target": float(np.linalg.norm(pos - self._pos(self.target[1]))),
        }

    def close(self) -> None:
        self._env.close()


class LiberoSuite:
    """In the main environment: the task list and the runtime's versions; in a runtime worker:
    the envs."""

    adapter = "libero"

    def __init__(self) -> None:
        self.cameras = True

    def without_cameras(self) -> None:
        self.cameras = False

    def available_tasks(self) -> list[str]:
        return list(task_table())

    def check_scenario(self, scenario: Scenario) -> None:
        """Refuse more episodes than a task has initial states (before any trial runs)."""
        for task in scenario.tasks:
            if task.episodes > INIT_STATES:
                raise EvalHarnessError(
                    f"{scenario.source_name}: task {task.name} has {INIT_STATES} initial states"
                    f" (LIBERO's fixed episodes); episodes must be <= {INIT_STATES},"
                    f" got {task.episodes}"
                )

    def make_env(self, task: str, options: Mapping[str, Any]) -> LiberoTaskEnv:
        return LiberoTaskEnv(task, options, self.cameras)

    def versions(self) -> dict[str, str]:
        from evalharness.runtime import get_runtime

        return get_runtime("libero").versions()
