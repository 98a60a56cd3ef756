"""Replaying saved MuJoCo states with the least computation the features need.

``states`` rows are robosuite's flattened ``MjSimState``: ``[time, qpos (nq), qvel (nv)]``.
Positions and frames only depend on ``qpos``, so each frame costs one ``mj_kinematics``.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from extractors.doors import Door, Frame
from extractors.handle_features import door_openness, frame_pos, stack_features


class StateError(ValueError):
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


def replay(
    model: mujoco.MjModel,
    states: np.ndarray,
    doors: list[Door],
    target: int,
    eef: Frame,
    data: mujoco.MjData | None = None,
) -> ReplayResult:
    """Replay ``states`` (T, 1+nq+nv) and compute the target door's features per frame.

    The loop only runs ``mj_kinematics`` and copies four rows per frame; the features are
    computed for all frames at once afterwards.
    """
    data = mujoco.MjData(model) if data is None else data
    qpos = qpos_of(states, model)
    n = len(qpos)
    door = doors[target]
    handle_xpos, handle_xmat = _frame_arrays(data, door.handle)
    eef_xpos, _ = _frame_arrays(data, eef)
    handle_pos, handle_rot = np.empty((n, 3)), np.empty((n, 9))
    eef_pos, hinge_axis, hinge_anchor = np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3))
    h, e, j = door.handle.id, eef.id, door.joint_id
    for t in range(n):
        data.qpos[:] = qpos[t]
        mujoco.mj_kinematics(model, data)
        handle_pos[t] = handle_xpos[h]
        handle_rot[t] = handle_xmat[h]
        eef_pos[t] = eef_xpos[e]
        hinge_axis[t] = data.xaxis[j]
        hinge_anchor[t] = data.xanchor[j]
    handle = stack_features(
        handle_pos, handle_rot.reshape(n, 3, 3), eef_pos, qpos, hinge_axis, door
    )
    openness_all = np.stack([door_openness(qpos, d) for d in doors], axis=1)
    return ReplayResult(handle, openness_all, eef_pos, hinge_anchor, hinge_axis)


def first_frame_positions(
    model: mujoco.MjModel, states: np.ndarray, doors: list[Door], eef: Frame
) -> tuple[np.ndarray, np.ndarray]:
    """Handle positions (D, 3) and eef position (3,) at frame 0, world metres."""
    data = mujoco.MjData(model)
    data.qpos[:] = qpos_of(states[:1], model)[0]
    mujoco.mj_kinematics(model, data)
    handles = np.stack([frame_pos(data, d.handle).copy() for d in doors])
    return handles, frame_pos(data, eef).copy()
