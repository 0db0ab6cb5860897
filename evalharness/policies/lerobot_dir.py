"""`--policy lerobot:DIR`, the side that needs no LeRobot: what a saved LeRobot policy directory
declares (its ``config.json``), and whether a suite gives it what it declares.

A LeRobot policy directory, as ``PreTrainedPolicy.save_pretrained`` and ``lerobot-train`` write
it: ``config.json`` (the policy's ``PreTrainedConfig``, with ``type``, ``input_features`` and
``output_features``), ``model.safetensors``, and the processor pipelines
(``policy_preprocessor.json`` / ``policy_postprocessor.json`` with their state files). The policy
itself is loaded in the LeRobot runtime by LeRobot's own factory (`policies.lerobot`); this
module reads the JSON only, so that a wrong directory or a feature the suite cannot provide is
one line before any process starts.

The observation each benchmark gives a LeRobot policy is the one LeRobot's env for it gives
(lerobot 0.4.4, ``lerobot/envs/metaworld.py`` and ``lerobot/envs/utils.py``): Meta-World
``observation.image`` (the ``corner2`` camera, LeRobot's image convention: the suite option
``image_convention = "lerobot"``, e.g. ``--suite metaworld-lerobot``) and ``observation.state``
(the hand's position and the gripper opening, the first 4 entries of the state vector); LIBERO
(``lerobot/envs/libero.py``, ``lerobot/processor/env_processor.py``) ``observation.images.image``
(the ``agentview`` camera), ``observation.images.image2`` (``robot0_eye_in_hand``), both at the
suite's ``camera_size``, and ``observation.state`` (8: the end effector's position, the
axis-angle of its quaternion and the two gripper joints, which LeRobot's ``LiberoProcessorStep``
computes from the raw observation).
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from evalharness.errors import EvalHarnessError

PREFIX = "lerobot:"
FILES = (
    "config.json",
    "model.safetensors",
    "policy_preprocessor.json",
    "policy_postprocessor.json",
)

# What LeRobot's env of each benchmark provides: feature -> (type, shape; None = from options)
METAWORLD_STATE_DIM = 4  # lerobot/envs/metaworld.py: agent_pos = raw_obs[:4]
# lerobot/envs/libero.py: camera_name_mapping (raw image key -> pixels key, which
# preprocess_observation prefixes with observation.images.), and LiberoProcessorStep's state
LIBERO_CAMERAS = {"agentview_image": "image", "robot0_eye_in_hand_image": "image2"}
LIBERO_STATE_DIM = 8  # eef pos (3), axis-angle of the eef quaternion (3), gripper qpos (2)
LIBERO_ACTION_DIM = 7
LIBERO_CAMERA_SIZE = 256  # the suite's default camera_size, as LeRobot's LiberoEnv renders
SUPPORTED = ("metaworld", "libero")
# policy types served batched (`policies.lerobot`: act_batch, blocks of BLOCK trials); the others
# one trial at a time per copy (--policy-instances)
BATCHED_TYPES = ("diffusion",)
BLOCK = 4


def parse_lerobot(spec: str) -> Path:
    path = spec.removeprefix(PREFIX)
    if not path:
        raise EvalHarnessError(f"bad policy {spec!r}: use lerobot:DIR (a saved LeRobot policy)")
    return Path(path)


@dataclass(frozen=True)
class Feature:
    type: str  # LeRobot's FeatureType name: VISUAL, STATE, ENV, ACTION, LANGUAGE
    shape: tuple[int, ...]


@dataclass(frozen=True)
class LeRobotDir:
    """A saved LeRobot policy, as its config.json declares it."""

    path: Path
    type: str
    inputs: Mapping[str, Feature]
    outputs: Mapping[str, Feature]
    n_action_steps: int | None

    @classmethod
    def load(cls, path: Path) -> LeRobotDir:
        if not path.is_dir():
            raise EvalHarnessError(f"lerobot:{path}: no such directory (a saved LeRobot policy)")
        missing = [name for name in FILES if not (path / name).is_file()]
        if missing:
            raise EvalHarnessError(
                f"lerobot:{path} is not a saved LeRobot policy: no {', '.join(missing)} (the"
                " directory save_pretrained or lerobot-train writes, e.g."
                " outputs/train/.../checkpoints/last/pretrained_model)"
            )
        try:
            config = json.loads((path / "config.json").read_text())
        except (OSError, ValueError) as exc:
            raise EvalHarnessError(f"lerobot:{path}: config.json is not JSON ({exc})") from None
        if not isinstance(config, dict) or not isinstance(config.get("type"), str):
            raise EvalHarnessError(
                f"lerobot:{path}: config.json names no policy type (not a LeRobot policy config)"
            )

        def features(key: str) -> dict[str, Feature]:
            raw = config.get(key) or {}
            out = {}
            try:
                for name, ft in raw.items():
                    out[str(name)] = Feature(str(ft["type"]), tuple(int(d) for d in ft["shape"]))
            except (AttributeError, KeyError, TypeError, ValueError):
                raise EvalHarnessError(
                    f"lerobot:{path}: config.json has a malformed {key} entry"
                ) from None
            return out

        steps = config.get("n_action_steps")
        return cls(
            path,
            config["type"],
            features("input_features"),
            features("output_features"),
            int(steps) if isinstance(steps, int) else None,
        )

    @property
    def batched(self) -> bool:
        return self.type in BATCHED_TYPES

    @property
    def reads_images(self) -> bool:
        return any(ft.type == "VISUAL" for ft in self.inputs.values())

    def check_adapter(self, adapter: str) -> None:
        if adapter not in SUPPORTED:
            raise EvalHarnessError(
                f"lerobot:{self.path}: a LeRobot policy is evaluated on {', '.join(SUPPORTED)}"
                f" (observations mapped as LeRobot's env for that benchmark); suite adapter"
                f" {adapter!r} has no such mapping"
            )

    def check_options(self, adapter: str, options: Mapping[str, Any], task: str) -> None:
        """Refuse, in one line, a task whose observations are not the ones this policy declares
        (a camera it was not trained on, a state of another size, images of another size)."""
        self.check_adapter(adapter)
        if adapter == "libero":
            self._check_libero(options, task)
        else:
            self._check_metaworld(options, task)

    def _check_libero(self, options: Mapping[str, Any], task: str) -> None:
        rendered = bool(options.get("camera_obs", True))
        cameras = [
            f"{c}_image" for c in options.get("cameras", ["agentview", "robot0_eye_in_hand"])
        ]
        size = int(options.get("camera_size", LIBERO_CAMERA_SIZE))
        features = {f"observation.images.{v}": k for k, v in LIBERO_CAMERAS.items()}
        for name, ft in self.inputs.items():
            if name == "observation.state" and ft.type == "STATE":
                if ft.shape != (LIBERO_STATE_DIM,):
                    raise EvalHarnessError(
                        f"lerobot:{self.path} declares observation.state of shape"
                        f" {list(ft.shape)}; LeRobot's LIBERO env gives [{LIBERO_STATE_DIM}] (the"
                        " end effector's position and axis-angle, the two gripper joints)"
                    )
            elif name in features and ft.type == "VISUAL":
                camera = features[name].removesuffix("_image")
                if not rendered or features[name] not in cameras:
                    raise EvalHarnessError(
                        f"lerobot:{self.path} reads {name} (LIBERO's {camera} camera); task"
                        f" {task} does not render it: set camera_obs = true and list"
                        f' "{camera}" in cameras in the suite\'s options'
                    )
                want = (3, size, size)
                if ft.shape != want:
                    raise EvalHarnessError(
                        f"lerobot:{self.path} declares {name} of shape {list(ft.shape)}; task"
                        f" {task} renders {list(want)}: set camera_size = {ft.shape[-1]} in the"
                        " suite's options"
                        if len(ft.shape) == 3 and ft.shape[0] == 3 and ft.shape[1] == ft.shape[2]
                        else f"lerobot:{self.path} declares {name} of shape {list(ft.shape)};"
                        " LIBERO renders square RGB images (3, camera_size, camera_size)"
                    )
            else:
                raise EvalHarnessError(
                    f"lerobot:{self.path} declares input {name!r} ({ft.type},"
                    f" {list(ft.shape)}), which LeRobot's LIBERO env does not provide (it gives"
                    " observation.images.image, observation.images.image2 and observation.state)"
                )
        action = self.outputs.get("action")
        if action is not None and action.shape != (LIBERO_ACTION_DIM,):
            raise EvalHarnessError(
                f"lerobot:{self.path} outputs actions of shape {list(action.shape)}; LIBERO"
                f" takes {LIBERO_ACTION_DIM} (end-effector delta position and axis-angle, gripper)"
            )

    def _check_metaworld(self, options: Mapping[str, Any], task: str) -> None:
        from evalharness.suites.metaworld import camera_options, image_convention

        rendered, _, size = camera_options(options)
        convention = image_convention(options)
        for name, ft in self.inputs.items():
            if name == "observation.state":
                if ft.shape != (METAWORLD_STATE_DIM,):
                    raise EvalHarnessError(
                        f"lerobot:{self.path} declares observation.state of shape"
                        f" {list(ft.shape)}; LeRobot's Meta-World env gives"
                        f" [{METAWORLD_STATE_DIM}] (the hand's position and gripper opening)"
                    )
            elif name == "observation.image" and ft.type == "VISUAL":
                want = (3, size, size)
                if not rendered or convention != "lerobot":
                    raise EvalHarnessError(
                        f"lerobot:{self.path} reads observation.image (LeRobot's corner2 camera);"
                        f" task {task} does not render it as LeRobot's Meta-World env does: use"
                        " --suite metaworld-lerobot (or the options camera_obs = true, cameras ="
                        ' ["corner2"], image_convention = "lerobot")'
                    )
                if ft.shape != want:
                    raise EvalHarnessError(
                        f"lerobot:{self.path} declares observation.image of shape"
                        f" {list(ft.shape)}; task {task} renders {list(want)}: set camera_size ="
                        f" {ft.shape[-1]} in the suite's options"
                        if ft.shape[1] == ft.shape[2]
                        else f"lerobot:{self.path} declares a non-square observation.image"
                        f" {list(ft.shape)}; Meta-World renders square images"
                    )
            else:
                raise EvalHarnessError(
                    f"lerobot:{self.path} declares input {name!r} ({ft.type},"
                    f" {list(ft.shape)}), which LeRobot's Meta-World env does not provide (it"
                    " gives observation.image and observation.state)"
                )
        action = self.outputs.get("action")
        if action is not None and action.shape != (4,):
            raise EvalHarnessError(
                f"lerobot:{self.path} outputs actions of shape {list(action.shape)};"
                " Meta-World takes 4 (hand displacement and gripper)"
            )

    def check_trials(self, adapter: str, trials: Iterable[Any]) -> None:
        seen: set[str] = set()
        for trial in trials:
            if trial.key.task not in seen:
                seen.add(trial.key.task)
                self.check_options(adapter, trial.options, trial.key.task)
