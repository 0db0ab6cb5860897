"""RoboCasa adapter (kitchen tasks on robosuite), written against RoboCasa's own code.

RoboCasa is not on PyPI and needs ~10 GB of kitchen assets, so it cannot run on every machine;
it is imported lazily and, when absent, `--suite robocasa` fails with one line saying how to
install it (exit 2). Everything that does not need RoboCasa itself (task-name resolution, the
scene table, the object split, the keyword arguments for ``robosuite.make``) is plain code here,
tested without it, against facts recorded from RoboCasa's source
(tests/test_robocasa_contract.py, tests/data/robocasa_contract.json).

Protocol (PROTOCOL.md, the study's RoboCasa evaluation): 8 pick-and-place tasks; episode k is
the k-th evaluation scene, a (layout, style) pair from SCENES; the object instances come from
RoboCasa's held-out split; three cameras (left, right, wrist). RoboCasa builds its kitchens with
robosuite's generator ``env.rng``: its state is set in place from the episode's scene seed before
every reset, so the trials of an episode share layout, style, objects and placement, and differ
only in the policy's noise stream.

Contract with RoboCasa (two generations, told apart by the task names the installed RoboCasa
registers, else by its version number):

- v0.x (0.1, 0.2; the RSS'24 release): pick-and-place tasks are ``PnP*``; the object sampler
  accepts ``obj_instance_split`` "A" (training instances), "B" (held-out) or None.
- v1.x (1.0, RoboCasa365): tasks are ``PickPlace*``; the sampler accepts "pretrain", "target"
  (held-out) or None, and raises ValueError for anything else, "B" included. Its kitchens need
  robosuite APIs that the PyPI robosuite 1.5.2 wheel lacks (robosuite's master branch has them).

The default split is the held-out one of the installed generation (HELD_OUT_SPLIT); a scenario's
``obj_instance_split`` option wins, but must be a value that generation accepts. The keyword
arguments are the ones RoboCasa's ``create_env`` passes to ``robosuite.make``, minus the ones
left at their defaults (seed, layout_ids, style_ids).
"""

from __future__ import annotations

import inspect
import os
import re
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from evalharness.errors import EvalHarnessError
from evalharness.scenarios import Trial
from evalharness.suites import StepResult, package_version

INSTALL_HINT = (
    "robocasa is not on PyPI: git clone https://github.com/robocasa/robocasa && "
    "pip install -e robocasa && python robocasa/robocasa/scripts/download_kitchen_assets.py"
    " (RoboCasa 1.x also needs robosuite installed from its master branch)"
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

# The values of ``obj_instance_split`` each generation's object sampler accepts besides None
# (RoboCasa's sample_kitchen_object_helper; anything else reaches a bare ``raise ValueError``
# when the first object is sampled), and which of them is the held-out set of instances.
SPLITS: dict[int, tuple[str, ...]] = {0: ("A", "B"), 1: ("pretrain", "target")}
HELD_OUT_SPLIT: dict[int, str] = {0: "B", 1: "target"}
CURRENT_GENERATION = 1  # RoboCasa's main branch (1.0.x)

# robosuite constructor parameters RoboCasa 1.x's Kitchen passes, which the PyPI robosuite 1.5.2
# wheel does not have: (module, class, parameter).
V1_ROBOSUITE_APIS = (
    (
        "robosuite.environments.manipulation.manipulation_env",
        "ManipulationEnv",
        "load_model_on_init",
    ),
    ("robosuite.models.tasks", "ManipulationTask", "enable_multiccd"),
)

CAMERAS = ("robot0_agentview_left", "robot0_agentview_right", "robot0_eye_in_hand")
OPTIONS = {
    "robot",
    "cameras",
    "camera_size",
    "obj_instance_split",
    "scenes",
    "camera_obs",
    "randomize_cameras",
    "generative_textures",
}


def detect_generation(registered: Sequence[str], version: str) -> int:
    """0 for RoboCasa v0.x, 1 for v1.x. The registered task names decide (v0.x registers the
    ``PnP*`` pick-and-place tasks, v1.x the ``PickPlace*`` ones); the version number is the
    fallback (before 2024-09 RoboCasa v0.1 reported ``__version__`` "1.4.1")."""
    names = set(registered)
    v0 = any(name in names for name in V1_NAMES)
    v1 = any(name in names for name in V0_NAMES)
    if v0 != v1:
        return 1 if v1 else 0
    match = re.match(r"\s*v?(\d+)\.", version)
    if match is None:
        raise EvalHarnessError(
            f"robocasa: cannot tell which RoboCasa this is (version {version!r}, and neither the"
            " v0.x PnP* nor the v1.x PickPlace* pick-and-place tasks are registered)"
        )
    return 1 if int(match.group(1)) >= 1 else 0


def object_split(options: Mapping[str, Any], generation: int, version: str = "") -> str:
    """The ``obj_instance_split`` to pass: the scenario's option when set (checked against what
    that generation's object sampler accepts), else the generation's held-out split."""
    held_out = HELD_OUT_SPLIT[generation]
    if "obj_instance_split" not in options:
        return held_out
    value = options["obj_instance_split"]
    accepted = SPLITS[generation]
    if isinstance(value, str) and value in accepted:
        return value
    installed = f"RoboCasa {version} (v{generation}.x)" if version else f"RoboCasa v{generation}.x"
    other = 1 - generation
    hint = ""
    if value in SPLITS[other]:
        same = SPLITS[generation][SPLITS[other].index(value)]
        hint = f"; {value!r} is the v{other}.x spelling, v{generation}.x's counterpart is {same!r}"
    raise EvalHarnessError(
        f"robocasa: obj_instance_split {value!r} is not accepted by the installed {installed},"
        f" whose object sampler takes {' or '.join(map(repr, accepted))}{hint}"
        f" (leave the option out to use the held-out split, {held_out!r})"
    )


def missing_robosuite_apis() -> list[str]:
    """The robosuite constructor parameters RoboCasa 1.x needs that the installed robosuite
    lacks (a class taking ``**kwargs`` counts as having them)."""
    import importlib

    missing = []
    for module_name, class_name, param in V1_ROBOSUITE_APIS:
        try:
            cls = getattr(importlib.import_module(module_name), class_name)
            params = inspect.signature(cls.__init__).parameters
        except (ImportError, AttributeError, TypeError, ValueError):
            missing.append(f"{class_name}({param}=)")
            continue
        if param not in params and not any(
            p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()
        ):
            missing.append(f"{class_name}({param}=)")
    return missing


def installed_version(robocasa: Any) -> str:
    """RoboCasa's version: its package metadata (its setup.py), else its ``__version__``."""
    version = package_version("robocasa")
    if version == "not installed":
        version = str(getattr(robocasa, "__version__", "unknown"))
    return version


def _missing_assets(robocasa: Any) -> str | None:
    """Where RoboCasa's object assets should be, when its object sampler has none to sample
    (RoboCasa skips missing asset folders silently and fails later, mid-sampling)."""
    try:
        from robocasa.models.objects.kitchen_object_utils import OBJ_CATEGORIES
    except ImportError:  # a layout this adapter does not know: let RoboCasa report it
        return None
    for registries in OBJ_CATEGORIES.values():
        if isinstance(registries, Mapping) and any(
            getattr(cat, "mjcf_paths", None) for cat in registries.values()
        ):
            return None
    return os.path.join(os.path.dirname(robocasa.__file__), "models", "assets", "objects")


def _assets_hint(robocasa: Any, what: str) -> EvalHarnessError:
    script = os.path.join(
        os.path.dirname(robocasa.__file__), "scripts", "download_kitchen_assets.py"
    )
    return EvalHarnessError(
        f"robocasa: RoboCasa's kitchen assets are missing ({what}): run python {script} (~10 GB)"
    )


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
    env_name: str,
    scene: tuple[int, int],
    options: Mapping[str, Any],
    generation: int = CURRENT_GENERATION,
) -> dict[str, Any]:
    """Keyword arguments for ``robosuite.make`` (the same as RoboCasa's own ``create_env``),
    without the controller config (which needs robosuite), for a RoboCasa `generation`."""
    unknown = set(options) - OPTIONS
    if unknown:
        raise EvalHarnessError(
            f"robocasa: unknown option(s) {sorted(unknown)}; options are {sorted(OPTIONS)}"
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
        "obj_instance_split": object_split(options, generation),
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
    except AssertionError as exc:  # RoboCasa asserts exact mujoco/numpy/robosuite versions
        reason = " ".join(str(exc).split()) or "a version check failed"
        raise EvalHarnessError(f"robocasa refuses to import here: {reason}") from None
    return robocasa


class RoboCasaTaskEnv:
    """One task; one robosuite env per scene (a kitchen layout is fixed at construction)."""

    stage_names = ("grasped", "lifted")

    def __init__(self, task: str, options: Mapping[str, Any]) -> None:
        robocasa = _require_robocasa()
        from robosuite.environments.base import REGISTERED_ENVS

        registered = list(REGISTERED_ENVS)
        self.version = installed_version(robocasa)
        self.generation = detect_generation(registered, self.version)
        self.env_name = resolve_task(task, registered)
        self.options = dict(options)
        self.split = object_split(self.options, self.generation, self.version)
        if self.generation >= 1:
            missing = missing_robosuite_apis()
            if missing:
                raise EvalHarnessError(
                    f"robocasa: RoboCasa {self.version} needs robosuite from its master branch;"
                    f" the installed robosuite {package_version('robosuite')} lacks"
                    f" {', '.join(missing)} (git clone https://github.com/ARISE-Initiative/robosuite"
                    " && pip install -e robosuite)"
                )
        where = _missing_assets(robocasa)
        if where is not None:
            raise _assets_hint(robocasa, f"no object models under {where}")
        self._robocasa = robocasa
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

            kwargs = make_kwargs(self.env_name, scene, self.options, self.generation)
            if kwargs["use_camera_obs"]:
                os.environ.setdefault("MUJOCO_GL", "egl")
            kwargs["controller_configs"] = load_composite_controller_config(
                controller=None, robot=kwargs["robots"]
            )
            try:
                self._envs[scene] = robosuite.make(**kwargs)
            except FileNotFoundError as exc:  # a kitchen fixture or texture not downloaded
                assets = os.path.join(os.path.dirname(self._robocasa.__file__), "models", "assets")
                if str(exc.filename or "").startswith(assets):
                    raise _assets_hint(self._robocasa, f"{exc.filename} not found") from None
                raise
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
        """Package versions, plus ``robocasa_split``: the held-out ``obj_instance_split`` of the
        installed RoboCasa ("B" on v0.x, "target" on v1.x), used unless the scenario sets one."""
        import robocasa
        from robosuite.environments.base import REGISTERED_ENVS

        version = installed_version(robocasa)
        try:
            split = HELD_OUT_SPLIT[detect_generation(list(REGISTERED_ENVS), version)]
        except EvalHarnessError:
            split = "unknown"
        return {
            "robocasa": version,
            "robocasa_split": split,
            "robosuite": package_version("robosuite"),
            "mujoco": package_version("mujoco"),
        }
