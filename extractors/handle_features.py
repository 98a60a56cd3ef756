"""Per-frame handle features of a door, read from MuJoCo data after ``mj_kinematics``.

Conventions (also written in every data card):
- positions are world-frame metres;
- ``handle_to_eef_pos = handle_pos - eef_pos`` (as robosuite's observable of that name);
- ``door_openness = (q - lo) / (hi - lo)`` in [0, 1], flipped to ``(hi - q) / (hi - lo)``
  when ``lo < 0`` (doors that open toward negative angles), so 0 is closed and 1 fully open;
- ``handle_xaxis`` is the x axis of the handle frame in world coordinates (unit vector);
- ``hinge_direction`` is +1 when the door opens counter-clockwise seen from above (its
  opening rotation vector points to world +z) and -1 when it opens clockwise; for a hinge
  whose axis is not vertical, the sign of the opening rotation's largest world component.
"""

from __future__ import annotations

import mujoco
import numpy as np

from demoforge.errors import InputError
from demoforge.extractors.doors import Door, Frame

HANDLE_FEATURE_NAMES: dict[str, list[str]] = {
    "observation.handle_pos": ["handle_pos_x", "handle_pos_y", "handle_pos_z"],
    "observation.handle_to_eef_pos": [
        "handle_to_eef_pos_x",
        "handle_to_eef_pos_y",
        "handle_to_eef_pos_z",
    ],
    "observation.door_openness": ["door_openness"],
    "observation.handle_xaxis": ["handle_xaxis_x", "handle_xaxis_y", "handle_xaxis_z"],
    "observation.hinge_direction": ["hinge_direction"],
}
HANDLE_FEATURE_UNITS: dict[str, str] = {
    "observation.handle_pos": "m, world frame",
    "observation.handle_to_eef_pos": "m, world frame (handle - eef)",
    "observation.door_openness": "fraction of hinge range, 0 closed .. 1 open",
    "observation.handle_xaxis": "unit vector, world frame",
    "observation.hinge_direction": "+1 opens counter-clockwise about world +z, -1 clockwise",
}
HANDLE_DIM = sum(len(v) for v in HANDLE_FEATURE_NAMES.values())  # 11


def frame_pos(data: mujoco.MjData, frame: Frame) -> np.ndarray:
    """World position (3,) in metres of a site, body or geom."""
    if frame.kind == "site":
        return data.site_xpos[frame.id]
    if frame.kind == "body":
        return data.xpos[frame.id]
    return data.geom_xpos[frame.id]


def frame_rotation(data: mujoco.MjData, frame: Frame) -> np.ndarray:
    """World rotation (3, 3) of a site, body or geom frame; columns are its axes."""
    if frame.kind == "site":
        return data.site_xmat[frame.id].reshape(3, 3)
    if frame.kind == "body":
        return data.xmat[frame.id].reshape(3, 3)
    return data.geom_xmat[frame.id].reshape(3, 3)


def frame_xaxis(data: mujoco.MjData, frame: Frame) -> np.ndarray:
    """World x axis (3,) of a site, body or geom frame (first column of its rotation)."""
    return frame_rotation(data, frame)[:, 0]


def door_openness(qpos: np.ndarray, door: Door) -> np.ndarray:
    """Openness in [0, 1] of ``door`` for joint positions ``qpos`` (..., nq), in radians."""
    q = qpos[..., door.qpos_adr]
    span = door.range_hi - door.range_lo
    if span <= 0:
        raise InputError(
            f"door joint {door.joint_name!r} has no range (lo={door.range_lo}, hi={door.range_hi})"
        )
    fraction = (q - door.range_lo) / span
    if door.opens_negative:
        fraction = 1.0 - fraction
    return np.clip(fraction, 0.0, 1.0)


def opening_axis(data: mujoco.MjData, door: Door) -> np.ndarray:
    """Unit world vector (3,) about which the door rotates as it opens (right-hand rule)."""
    axis = np.array(data.xaxis[door.joint_id], dtype=np.float64)
    return -axis if door.opens_negative else axis


def direction_sign(opening: np.ndarray) -> np.ndarray:
    """+1/-1 (T,) for opening rotation vectors (T, 3): the sign of the world z component, or
    of the largest component for hinges whose axis is not vertical."""
    vertical = np.abs(opening[:, 2]) >= 0.5
    largest = opening[np.arange(len(opening)), np.argmax(np.abs(opening), axis=1)]
    return np.where(np.where(vertical, opening[:, 2], largest) >= 0, 1.0, -1.0)


def hinge_direction(data: mujoco.MjData, door: Door) -> float:
    """+1 or -1, as defined in this module's docstring, for the frame ``data`` holds."""
    return float(direction_sign(opening_axis(data, door)[None])[0])


def stack_features(
    handle_pos: np.ndarray,
    handle_rot: np.ndarray,
    eef_pos: np.ndarray,
    qpos: np.ndarray,
    hinge_axis: np.ndarray,
    door: Door,
) -> np.ndarray:
    """The 11 handle features of T frames, (T, 11) float64 in ``HANDLE_FEATURE_NAMES`` order.

    handle_pos: (T, 3) world metres; handle_rot: (T, 3, 3) world rotation of the handle frame
    (columns are its axes); eef_pos: (T, 3) world metres; qpos: (T, nq) joint positions;
    hinge_axis: (T, 3) world axis of the door's hinge joint (``data.xaxis``).
    """
    opening = -hinge_axis if door.opens_negative else hinge_axis
    return np.concatenate(
        [
            handle_pos,
            handle_pos - eef_pos,
            door_openness(qpos, door)[:, None],
            handle_rot[:, :, 0],
            direction_sign(opening)[:, None],
        ],
        axis=1,
    )


def handle_features(data: mujoco.MjData, door: Door, eef: Frame) -> np.ndarray:
    """The 11 handle features (11,) of the frame whose kinematics ``data`` holds."""
    return stack_features(
        frame_pos(data, door.handle)[None],
        frame_rotation(data, door.handle)[None],
        frame_pos(data, eef)[None],
        np.asarray(data.qpos)[None],
        np.asarray(data.xaxis[door.joint_id])[None],
        door,
    )[0]


def split_handle_features(values: np.ndarray) -> dict[str, np.ndarray]:
    """Split (T, 11) stacked features into the named LeRobot features, float32 each."""
    out, start = {}, 0
    for key, feature_names in HANDLE_FEATURE_NAMES.items():
        out[key] = values[:, start : start + len(feature_names)].astype(np.float32)
        start += len(feature_names)
    return out
