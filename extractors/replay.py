"""Replaying saved MuJoCo states with the least computation the features need.

``states`` rows are robosuite's flattened ``MjSimState``: ``[time, qpos (nq), qvel (nv)]``.
Positions and frames only depend on ``qpos``, so each frame costs one ``mj_kinematics``.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from demoforge.cache import BoundedCache
from demoforge.errors import DemoforgeError
from demoforge.extractors.doors import Door, Frame
from demoforge.extractors.handle_features import door_openness, frame_pos, stack_features


class StateError(DemoforgeError, ValueError):
    """Saved states that do not fit the model or contain non-finite values."""


@dataclass
class ReplayResult:
    """Features of one replayed episode.

    handle: (T, 11) float64 target-door features in ``HANDLE_FEATURE_NAMES`` order.
    openness_all: (T, D) float64 openness of every door, in ``doors`` order.
    eef_pos: (T, 3) float64 world-frame end-effector position, metres.
    hinge_anchor, hinge_axis: (T, 3) float64 world position (m) and unit axis of the target
        door's hinge joint.
    """

    handle: np.ndarray
    openness_all: np.ndarray
    eef_pos: np.ndarray
    hinge_anchor: np.ndarray
    hinge_axis: np.ndarray


def check_states(states: np.ndarray, model: mujoco.MjModel, where: str) -> None:
    """Raise ``StateError`` naming ``where`` and the frame if ``states`` (T, 1+nq+nv) is bad."""
    expected = 1 + model.nq + model.nv
    if states.ndim != 2 or states.shape[1] != expected:
        raise StateError(
            f"{where}: states have shape {states.shape}, expected (T, {expected}) = "
            f"[time, qpos ({model.nq}), qvel ({model.nv})] for this model"
        )
    bad = ~np.isfinite(states).all(axis=1)
    if bad.any():
        frame = int(np.argmax(bad))
        raise StateError(f"{where}: frame {frame}: states contain NaN or inf")


def qpos_of(states: np.ndarray, model: mujoco.MjModel) -> np.ndarray:
    """Joint positions (T, nq) from flattened states (T, 1+nq+nv)."""
    return states[:, 1 : 1 + model.nq]


def _frame_arrays(data: mujoco.MjData, frame: Frame) -> tuple[np.ndarray, np.ndarray]:
    """The (n, 3) position and (n, 9) rotation arrays of ``data`` that hold ``frame``."""
    if frame.kind == "site":
        return data.site_xpos, data.site_xmat
    if frame.kind == "body":
        return data.xpos, data.xmat
    return data.geom_xpos, data.geom_xmat


@dataclass
class KinematicTrace:
    """Frames of every door, the end effector and the gripper fingers over R replayed rows.

    qpos: (R, nq) joint positions (m or rad per joint).
    eef_pos: (R, 3) end-effector position, world metres.
    handle_pos: (R, D, 3) world metres and handle_rot: (R, D, 3, 3) world rotation (columns
        are the handle frame's axes) of each door's handle, ``doors`` order.
    hinge_anchor: (R, D, 3) world metres and hinge_axis: (R, D, 3) unit world axis of each
        door's hinge joint.
    finger_pos: (R, F, 3) world metres of the gripper finger bodies (F may be 0).
    """

    qpos: np.ndarray
    eef_pos: np.ndarray
    handle_pos: np.ndarray
    handle_rot: np.ndarray
    hinge_anchor: np.ndarray
    hinge_axis: np.ndarray
    finger_pos: np.ndarray

    def rows(self, selection: slice) -> KinematicTrace:
        """The same trace restricted to ``selection`` of its rows."""
        return KinematicTrace(*(array[selection] for array in vars(self).values()))

    def result(self, doors: list[Door], target: int) -> ReplayResult:
        """The target door's features per row and every door's openness."""
        door = doors[target]
        handle_pos = self.handle_pos[:, target]
        handle = stack_features(
            handle_pos,
            self.handle_rot[:, target],
            self.eef_pos,
            self.qpos,
            self.hinge_axis[:, target],
            door,
        )
        openness_all = np.stack([door_openness(self.qpos, d) for d in doors], axis=1)
        return ReplayResult(
            handle,
            openness_all,
            self.eef_pos,
            self.hinge_anchor[:, target],
            self.hinge_axis[:, target],
        )


_DATA: BoundedCache[int, tuple[mujoco.MjModel, mujoco.MjData]] = BoundedCache(32)


def replay_data(model: mujoco.MjModel) -> mujoco.MjData:
    """One ``MjData`` per model object, reused by every episode replayed with it (building one
    costs about 0.8 ms, as much as ~170 frames of ``mj_kinematics``). Reuse is exact: ``mj_kinematics``
    computes every frame from ``qpos`` and the mocap poses, which replay leaves at the model's.
    The entry keeps its model, so that no other model takes its id while it is cached."""
    return _DATA.get(id(model), lambda: (model, mujoco.MjData(model)))[1]


def trace_kinematics(
    model: mujoco.MjModel,
    states: np.ndarray,
    doors: list[Door],
    eef: Frame,
    finger_bodies: list[int] | tuple[int, ...] = (),
    data: mujoco.MjData | None = None,
) -> KinematicTrace:
    """Replay every row of ``states`` (R, 1+nq+nv) with ``mj_kinematics`` and keep the frames
    that features and target selection read (see ``KinematicTrace``).

    The loop only runs ``mj_kinematics`` and copies a few rows per frame.
    """
    data = mujoco.MjData(model) if data is None else data
    qpos = qpos_of(states, model)
    n, d = len(qpos), len(doors)
    handle_pos, handle_rot = np.empty((n, d, 3)), np.empty((n, d, 9))
    hinge_anchor, hinge_axis = np.empty((n, d, 3)), np.empty((n, d, 3))
    eef_pos, finger_pos = np.empty((n, 3)), np.empty((n, len(finger_bodies), 3))
    # (destination, its column, source, its row): plain row copies, no fancy indexing, so the
    # loop costs little more than mj_kinematics itself
    plan: list[tuple[np.ndarray, int, np.ndarray, int]] = []
    for i, door in enumerate(doors):
        xpos, xmat = _frame_arrays(data, door.handle)
        plan += [(handle_pos, i, xpos, door.handle.id), (handle_rot, i, xmat, door.handle.id)]
        plan += [(hinge_axis, i, data.xaxis, door.joint_id)]
        plan += [(hinge_anchor, i, data.xanchor, door.joint_id)]
    plan += [(finger_pos, k, data.xpos, int(body)) for k, body in enumerate(finger_bodies)]
    eef_xpos, _ = _frame_arrays(data, eef)
    for t in range(n):
        data.qpos[:] = qpos[t]
        mujoco.mj_kinematics(model, data)
        eef_pos[t] = eef_xpos[eef.id]
        for dst, column, src, row in plan:
            dst[t, column] = src[row]
    return KinematicTrace(
        np.array(qpos, dtype=np.float64),
        eef_pos,
        handle_pos,
        handle_rot.reshape(n, d, 3, 3),
        hinge_anchor,
        hinge_axis,
        finger_pos,
    )


def replay(
    model: mujoco.MjModel,
    states: np.ndarray,
    doors: list[Door],
    target: int,
    eef: Frame,
    data: mujoco.MjData | None = None,
) -> ReplayResult:
    """Replay ``states`` (T, 1+nq+nv) and compute the target door's features per frame."""
    return trace_kinematics(model, states, doors, eef, data=data).result(doors, target)


def first_frame_positions(
    model: mujoco.MjModel, states: np.ndarray, doors: list[Door], eef: Frame
) -> tuple[np.ndarray, np.ndarray]:
    """Handle positions (D, 3) and eef position (3,) at frame 0, world metres."""
    data = mujoco.MjData(model)
    data.qpos[:] = qpos_of(states[:1], model)[0]
    mujoco.mj_kinematics(model, data)
    handles = np.stack([frame_pos(data, d.handle).copy() for d in doors])
    return handles, frame_pos(data, eef).copy()
