"""A scripted expert for doors: reads the handle and the hinge from the simulator, grasps
the handle from above and swings the door open along the circle about the hinge axis.

Phases: ``approach`` (in front of the handle), ``insert``, ``grasp`` (close for a few steps),
``turn`` (only for a latch lever between door and handle: rotate it about its joint),
``pull`` (move the grasped handle along the opening circle), ``hold`` once open.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from demoforge.evaluators.sim_env import env_target_door, mujoco_of
from demoforge.extractors.doors import RULE_ROBOCASA_BAR, Door, find_eef
from demoforge.extractors.doors import frame_body as frame_body_id
from demoforge.extractors.handle_features import (
    door_openness,
    frame_pos,
    frame_rotation,
    frame_xaxis,
    opening_axis,
)

POS_SCALE = 0.05  # metres per unit action of robosuite's OSC_POSE delta controller
ROT_SCALE = 0.5  # radians per unit action
GRIPPER_OPEN, GRIPPER_CLOSED = -1.0, 1.0


@dataclass
class ExpertParams:
    standoff: float = 0.10  # m in front of the handle before moving in
    grasp_inset: float = 0.035  # m from the handle site toward the bar's middle
    reach_tolerance: float = 0.01  # m
    rotation_tolerance: float = 0.15  # rad
    grasp_steps: int = 8
    pull_step_rad: float = 0.08  # target lead angle along the opening circle
    open_target: float = 0.98  # openness at which the expert stops pulling
    latch_turn: float = 0.7  # fraction of a latch lever's range to turn before pulling
    turn_step_rad: float = 0.08  # target lead angle about the latch joint
    gain: float = 1.5
    rotation_gain: float = 1.0
    # on a round vertical bar (RoboCasa cabinets) the bar turns in the closed fingers: the hand
    # turns by this fraction of the door's angle while pulling, which spares the Panda's wrist;
    # more for a door hinged nearer the robot's base than its handle (it swings toward the arm)
    bar_turn_fraction: float = 0.5
    bar_turn_fraction_toward: float = 0.7


def _rotation_error(current: np.ndarray, desired: np.ndarray) -> np.ndarray:
    """Axis-angle vector (3,) of ``desired @ current.T`` (world frame), both (3, 3)."""
    delta = desired @ current.T
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, delta.reshape(-1))
    rotvec = np.empty(3)
    mujoco.mju_quat2Vel(rotvec, quat, 1.0)
    return rotvec


def _frame(finger_axis: np.ndarray, approach: np.ndarray) -> np.ndarray:
    """Orthonormal (3, 3) columns [finger, approach x finger, approach]."""
    z = approach / np.linalg.norm(approach)
    y = finger_axis - np.dot(finger_axis, z) * z
    y /= np.linalg.norm(y)
    return np.stack([y, np.cross(z, y), z], axis=1)


class DoorExpert:
    """Scripted door opener. Bind it to a live robosuite env with ``reset(env)``.

    The gripper approaches the handle bar horizontally, pointing into the door, and pinches
    the bar between fingers that close across it (vertically on robosuite's horizontal bar;
    horizontally on a RoboCasa cabinet's vertical bar geom, grasped at its middle); the hand
    thus stays clear of the panel. The door is the env's own target door when it draws one
    (the two-door cabinet), else the first door found.
    """

    name = "expert"
    needs_sim = True  # reads the handle and hinge from the simulator

    def __init__(self, door: Door | None = None, params: ExpertParams | None = None):
        self.params = params or ExpertParams()
        self._door_override = door
        self.phase = "approach"

    def reset(self, env) -> None:
        from demoforge.extractors.doors import discover_doors

        self.model, self.data = mujoco_of(env)
        doors = discover_doors(self.model)
        target = env_target_door(env, doors)
        self.door = self._door_override or doors[target or 0]
        self._bar = self.door.handle_rule == RULE_ROBOCASA_BAR
        self._pull_start: tuple[np.ndarray, float] | None = None  # approach axis, openness
        self.eef = find_eef(self.model)
        self._finger_joint = mujoco.mj_name2id(
            self.model, mujoco.mjtObj.mjOBJ_JOINT, "gripper0_right_finger_joint1"
        )
        self._latch = _latch_joint(self.model, self.door)
        self.phase, self._grasp_count = "approach", 0

    def _approach_axis(self) -> np.ndarray:
        """Horizontal unit vector (3,) from the handle bar into the door, world frame: the
        handle body's y axis (robosuite's handle bar stands off the panel along -y). On a
        RoboCasa bar once pulling, the axis at the grasp turned about the hinge by
        ``bar_turn_fraction`` of the door's angle since."""
        if self._bar and self._pull_start is not None:
            axis0, open0 = self._pull_start
            span = self.door.range_hi - self.door.range_lo
            angle = (float(door_openness(self.data.qpos, self.door)) - open0) * span
            turned = _rotate(
                axis0, np.zeros(3), opening_axis(self.data, self.door), self._turn_fraction * angle
            )
            return turned / np.linalg.norm(turned)
        body = frame_body_id(self.model, self.door.handle)
        into_door = self.data.xmat[body].reshape(3, 3)[:, 1].copy()
        into_door[2] = 0.0
        return into_door / np.linalg.norm(into_door)

    def _grasp_point(self) -> np.ndarray:
        handle = frame_pos(self.data, self.door.handle)
        if self._bar:  # the bar geom's centre is the middle of the bar
            return handle.copy()
        return handle - self.params.grasp_inset * frame_xaxis(self.data, self.door.handle)

    def _bar_turn_fraction(self) -> float:
        """``bar_turn_fraction_toward`` when the hinge is nearer the robot's base than the
        handle is (horizontal distances), else ``bar_turn_fraction``."""
        base = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, "robot0_base")
        if base < 0:
            return self.params.bar_turn_fraction
        origin = self.data.xpos[base, :2]
        hinge = np.linalg.norm(self.data.xanchor[self.door.joint_id, :2] - origin)
        handle = np.linalg.norm(frame_pos(self.data, self.door.handle)[:2] - origin)
        toward = hinge < handle
        return self.params.bar_turn_fraction_toward if toward else self.params.bar_turn_fraction

    def _across_bar(self, approach: np.ndarray) -> np.ndarray:
        """Unit vector (3,), world frame, along which the fingers close: robosuite's handle
        body z axis (it turns with a latch handle); for a RoboCasa bar geom (a capsule along
        its z axis), perpendicular to both the bar and ``approach``."""
        if self._bar:
            bar_axis = self.data.geom_xmat[self.door.handle.id].reshape(3, 3)[:, 2]
            across = np.cross(np.sign(bar_axis[2] or 1.0) * bar_axis, approach)
            return across / np.linalg.norm(across)
        body = frame_body_id(self.model, self.door.handle)
        return self.data.xmat[body].reshape(3, 3)[:, 2]

    def _rotation_error(self) -> np.ndarray:
        """Axis-angle (3,), world frame, from the gripper's frame to the nearer of the two
        grasp frames (fingers across the bar either way round, pointing into the door)."""
        current = _frame(
            self.data.xaxis[self._finger_joint], frame_rotation(self.data, self.eef)[:, 2]
        )
        approach = self._approach_axis()
        across_bar = self._across_bar(approach)
        # on a vertical bar one way round only: the other needs the Panda's wrist past its limit
        signs = (1.0,) if self._bar else (1.0, -1.0)
        errors = [_rotation_error(current, _frame(s * across_bar, approach)) for s in signs]
        return min(errors, key=np.linalg.norm)

    def _command(self, target: np.ndarray, gripper: float) -> tuple[np.ndarray, float, float]:
        """Action toward ``target`` (3,) and the grasp orientation; also returns the position
        and rotation errors (m, rad)."""
        eef = frame_pos(self.data, self.eef)
        rot_err = self._rotation_error()
        action = np.zeros(7)
        action[:3] = np.clip(self.params.gain * (target - eef) / POS_SCALE, -1.0, 1.0)
        action[3:6] = np.clip(self.params.rotation_gain * rot_err / ROT_SCALE, -1.0, 1.0)
        action[6] = gripper
        return action, float(np.linalg.norm(target - eef)), float(np.linalg.norm(rot_err))

    def act(self, observation: dict | None = None) -> np.ndarray:
        """The next 7-d OSC_POSE delta action; ``observation`` is unused (the expert reads the sim)."""
        p = self.params
        grasp = self._grasp_point()
        if self.phase == "approach":
            standoff = grasp - p.standoff * self._approach_axis()
            action, pos_err, rot_err = self._command(standoff, GRIPPER_OPEN)
            if pos_err < 1.5 * p.reach_tolerance and rot_err < p.rotation_tolerance:
                self.phase = "insert"
            return action
        if self.phase == "insert":
            action, pos_err, _ = self._command(grasp, GRIPPER_OPEN)
            if pos_err < p.reach_tolerance:
                self.phase = "grasp"
            return action
        if self.phase == "grasp":
            self._grasp_count += 1
            if self._grasp_count >= p.grasp_steps:
                self.phase = "turn" if self._latch is not None else "pull"
                openness = float(door_openness(self.data.qpos, self.door))
                self._pull_start = (self._approach_axis(), openness)
                self._turn_fraction = self._bar_turn_fraction()
            return self._command(grasp, GRIPPER_CLOSED)[0]
        eef = frame_pos(self.data, self.eef)
        if self.phase == "turn":
            j = self._latch
            hi = self.model.jnt_range[j, 1]
            if self.data.qpos[self.model.jnt_qposadr[j]] >= p.latch_turn * hi:
                self.phase = "pull"
            else:
                lead = _rotate(eef, self.data.xanchor[j], self.data.xaxis[j], p.turn_step_rad)
                return self._command(lead, GRIPPER_CLOSED)[0]
        if float(door_openness(self.data.qpos, self.door)) >= p.open_target:
            self.phase = "hold"
        if self.phase == "hold":
            return self._command(eef.copy(), GRIPPER_CLOSED)[0]
        return self._command(self._lead_point(eef), GRIPPER_CLOSED)[0]

    def _lead_point(self, eef: np.ndarray) -> np.ndarray:
        """The eef position rotated by ``pull_step_rad`` about the hinge axis (opening sense)."""
        anchor = self.data.xanchor[self.door.joint_id]
        return _rotate(eef, anchor, opening_axis(self.data, self.door), self.params.pull_step_rad)


def _rotate(point: np.ndarray, anchor: np.ndarray, axis: np.ndarray, angle: float) -> np.ndarray:
    """``point`` (3,) rotated by ``angle`` rad about the line through ``anchor`` along the unit
    ``axis`` (Rodrigues' formula), world frame."""
    radius = point - anchor
    rotated = (
        radius * np.cos(angle)
        + np.cross(axis, radius) * np.sin(angle)
        + axis * np.dot(axis, radius) * (1 - np.cos(angle))
    )
    return anchor + rotated


def _latch_joint(model: mujoco.MjModel, door: Door) -> int | None:
    """A hinge joint between the door body and its handle (a latch lever), if any."""
    body = frame_body_id(model, door.handle)
    while body > 0 and body != door.body_id:
        for j in range(model.body_jntadr[body], model.body_jntadr[body] + model.body_jntnum[body]):
            if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE:
                return j
        body = int(model.body_parentid[body])
    return None
