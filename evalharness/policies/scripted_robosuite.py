"""Scripted state-machine experts for robosuite tasks (used by `plugin:oracle`).

They read the adapter's observation dict (``robot0_eef_pos``, ``grasp_pos``, ``target_pos``) and
drive the OSC_POSE controller: the first three action components move the end-effector goal by
up to ``output_max`` (5 cm) per step, rotations stay 0, the last component closes (+1) or opens
(-1) the gripper. Phases: above the object, descend, close, lift, move above the target, lower,
release. Deterministic given the observations.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

STEP = 0.05  # OSC_POSE output_max for position (m per action unit)


class PickPlaceExpert:
    """Reach above, descend, grasp, lift; then (if there is a target) carry, lower, release."""

    def __init__(
        self,
        lift_height: float = 0.15,
        place_height: float = 0.08,
        carry_height: float = 0.15,
        grasp_offset: float = 0.0,
        center_key: str | None = None,
        descend_speed: float = 1.0,
    ) -> None:
        """center_key: an observation holding the position of the part that must end up over
        the target when the grasp point is off-centre (the square nut's handle vs. its ring).
        descend_speed: the largest vertical action while descending onto the object (1: full
        speed; slower keeps the fingers centred on a tall object)."""
        self.center_key = center_key
        self.descend_speed = descend_speed
        self.lift_height = lift_height
        self.place_height = place_height
        self.carry_height = carry_height
        self.grasp_offset = grasp_offset
        self.reset()

    def reset(self) -> None:
        self.phase = 0
        self.timer = 0
        self.start_z: float | None = None

    def get_action(self, obs: dict[str, Any]) -> np.ndarray:
        eef = np.asarray(obs["robot0_eef_pos"])
        obj = np.asarray(obs["grasp_pos"]) + np.array([0.0, 0.0, self.grasp_offset])
        target = obs.get("target_pos")
        if self.start_z is None:
            self.start_z = float(obj[2])
        if target is not None and self.center_key is not None:
            target = np.asarray(target, dtype=float).copy()
            target[:2] += (obj - np.asarray(obs[self.center_key]))[:2]
        self.timer += 1
        gripper = -1.0
        if self.phase == 0:  # above the object
            goal = obj + np.array([0.0, 0.0, 0.08])
            if np.linalg.norm((goal - eef)[:2]) < 0.01 and abs(goal[2] - eef[2]) < 0.02:
                self._next()
        elif self.phase == 1:  # descend
            goal = obj
            if np.linalg.norm(goal - eef) < 0.01 or self.timer > 40:
                self._next()
        elif self.phase == 2:  # close
            goal, gripper = eef, 1.0
            if self.timer > 12:
                self._next()
        elif self.phase == 3:  # lift
            goal, gripper = np.array([eef[0], eef[1], self.start_z + self.lift_height]), 1.0
            if abs(goal[2] - eef[2]) < 0.02 and target is not None:
                self._next()
        elif self.phase == 4:  # carry above the target
            goal = np.asarray(target) + np.array([0.0, 0.0, self.carry_height])
            goal[2] = max(goal[2], self.start_z + self.lift_height)
            gripper = 1.0
            if np.linalg.norm((goal - eef)[:2]) < 0.01:
                self._next()
        elif self.phase == 5:  # lower
            goal, gripper = np.asarray(target) + np.array([0.0, 0.0, self.place_height]), 1.0
            if abs(goal[2] - eef[2]) < 0.015 or self.timer > 60:
                self._next()
        else:  # release and stay
            goal = eef
        action = np.zeros(7)
        action[:3] = np.clip((goal - eef) / STEP, -1.0, 1.0)
        if self.phase == 1:
            action[2] = max(action[2], -self.descend_speed)
        action[6] = gripper
        return action

    def _next(self) -> None:
        self.phase += 1
        self.timer = 0


class DoorExpert:
    """Above the handle, down onto it, close, push the lever down (unlatch), then pull the
    handle along its arc around the hinge (vertical axis through ``hinge_pos``)."""

    def __init__(self, step_angle: float = 0.15) -> None:
        self.step_angle = step_angle
        self.reset()

    def reset(self) -> None:
        self.phase = 0
        self.timer = 0

    def get_action(self, obs: dict[str, Any]) -> np.ndarray:
        eef = np.asarray(obs["robot0_eef_pos"])
        handle = np.asarray(obs["grasp_pos"])
        self.timer += 1
        gripper = 1.0
        if self.phase == 0:  # above the handle (OSC leaves ~2 cm of steady-state error here)
            goal, gripper = handle + np.array([0.0, 0.0, 0.08]), -1.0
            if np.linalg.norm(goal - eef) < 0.03 or self.timer > 50:
                self._next()
        elif self.phase == 1:  # onto the handle
            goal, gripper = handle + np.array([0.0, 0.0, -0.01]), -1.0
            if np.linalg.norm(goal - eef) < 0.015 or self.timer > 30:
                self._next()
        elif self.phase == 2:  # close
            goal = eef
            if self.timer > 10:
                self._next()
        elif self.phase == 3:  # push the lever down
            goal = handle + np.array([0.0, 0.0, -0.06])
            if self.timer > 20:
                self._next()
        else:  # pull: the handle rotated a little further around the hinge
            hinge = np.asarray(obs["hinge_pos"])
            r = handle - hinge
            c, s = np.cos(self.step_angle), np.sin(self.step_angle)
            goal = hinge + np.array([c * r[0] - s * r[1], s * r[0] + c * r[1], r[2]])
        action = np.zeros(7)
        action[:3] = np.clip((goal - eef) / STEP, -1.0, 1.0)
        action[6] = gripper
        return action

    def _next(self) -> None:
        self.phase += 1
        self.timer = 0


def robosuite_expert(task: str) -> PickPlaceExpert | DoorExpert:
    """The scripted expert of a robosuite task; raises KeyError for tasks without one."""
    experts: dict[str, Callable[[], PickPlaceExpert | DoorExpert]] = {
        "Lift": lambda: PickPlaceExpert(lift_height=0.15),
        "Stack": lambda: PickPlaceExpert(place_height=0.06, carry_height=0.12),
        "PickPlaceCan": lambda: PickPlaceExpert(place_height=0.12, carry_height=0.2),
        "NutAssemblySquare": lambda: PickPlaceExpert(
            place_height=0.06, carry_height=0.15, center_key="SquareNut_pos"
        ),
        "Door": DoorExpert,
    }
    return experts[task]()


def libero_expert(task: str) -> PickPlaceExpert:
    """The pick-and-place machine for a LIBERO task whose goal puts one object in or on another
    (the adapter's ``grasp_pos``: the object's origin, or its rim when it is wider than the open
    gripper; ``object_pos``; ``target_pos``: the region or object it goes to), straight down,
    without re-orienting; EvalHarnessError for other goals."""
    from evalharness.errors import EvalHarnessError
    from evalharness.suites.libero import pick_and_place

    if pick_and_place(task) is None:
        raise EvalHarnessError(f"oracle: no scripted expert for LIBERO task {task!r}")
    # high enough to carry a bottle held by its cap over the basket's rim; slow descent keeps
    # the fingers centred; the target is shifted by the rim offset (bowls held by the rim)
    return PickPlaceExpert(
        lift_height=0.25,
        place_height=0.15,
        carry_height=0.3,
        descend_speed=0.25,
        center_key="object_pos",
    )
