"""End-effector motion between two poses: what a motion IDM learns and what ``label score
--follow`` steers by."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def relative_motion(first: np.ndarray, second: np.ndarray) -> np.ndarray:
    """first, second: (N, 7) end-effector poses (position m, quaternion x y z w, world frame).
    Returns (N, 6) float64: the position change (m) and the rotation vector (rad) of
    R_second R_first^T, both in the world frame."""
    first, second = np.asarray(first, np.float64), np.asarray(second, np.float64)
    turn = Rotation.from_quat(second[:, 3:7]) * Rotation.from_quat(first[:, 3:7]).inv()
    return np.concatenate([second[:, :3] - first[:, :3], turn.as_rotvec()], axis=1)


def moved_pose(pose: np.ndarray, motion: np.ndarray) -> np.ndarray:
    """pose: (7,) as in ``relative_motion``; motion: (6,). The pose (7,) reached by that
    motion (the inverse of ``relative_motion``)."""
    rotation = Rotation.from_rotvec(motion[3:6]) * Rotation.from_quat(pose[3:7])
    return np.concatenate([pose[:3] + motion[:3], rotation.as_quat()])


def motion_errors(predicted: np.ndarray, true: np.ndarray) -> dict[str, float]:
    """predicted, true: (N, 6) motions (``relative_motion``). Mean and 90th percentile of the
    position error (m) and of the rotation error (degrees), and the mean errors of predicting
    no motion at all (the baseline)."""
    position = np.linalg.norm(predicted[:, :3] - true[:, :3], axis=1)
    turn = Rotation.from_rotvec(predicted[:, 3:6]) * Rotation.from_rotvec(true[:, 3:6]).inv()
    angle = np.degrees(turn.magnitude())
    return {
        "position_error_mean_m": float(position.mean()),
        "position_error_p90_m": float(np.percentile(position, 90)),
        "rotation_error_mean_deg": float(angle.mean()),
        "rotation_error_p90_deg": float(np.percentile(angle, 90)),
        "no_motion_position_error_mean_m": float(np.linalg.norm(true[:, :3], axis=1).mean()),
        "no_motion_rotation_error_mean_deg": float(
            np.degrees(np.linalg.norm(true[:, 3:6], axis=1)).mean()
        ),
    }
