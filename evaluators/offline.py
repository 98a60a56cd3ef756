"""Offline action metrics: per-dimension errors in the dataset's action units, gripper
open/close accuracy and errors by task phase."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

PHASES = ("approach", "grasp", "door moving")
DOOR_MOVING_OPENNESS = 0.02  # fraction of the hinge range


def phases_of(openness: np.ndarray, gripper_command: np.ndarray) -> np.ndarray:
    """Phase index (T,) into ``PHASES`` per frame.

    openness: (T,) door openness in [0, 1]; gripper_command: (T,) recorded gripper action,
    > 0 closing. ``door moving`` once the door is past ``DOOR_MOVING_OPENNESS``; before that,
    ``grasp`` while the gripper is commanded closed and ``approach`` otherwise.
    """
    phases = np.where(gripper_command > 0, 1, 0)
    return np.where(openness >= DOOR_MOVING_OPENNESS, 2, phases)


@dataclass
class OfflineScores:
    """mse, l1: per action dimension (name -> value), in squared / plain action units."""

    names: list[str]
    mse: dict[str, float]
    l1: dict[str, float]
    gripper_accuracy: float
    phase_mse: dict[str, float | None]
    phase_frames: dict[str, int]

    def flat(self) -> dict[str, float | None]:
        out: dict[str, float | None] = {f"mse/{k}": v for k, v in self.mse.items()}
        out.update({f"l1/{k}": v for k, v in self.l1.items()})
        out["mse"] = float(np.mean(list(self.mse.values())))
        out["gripper_accuracy"] = self.gripper_accuracy
        out.update({f"phase_mse/{k}": v for k, v in self.phase_mse.items()})
        return out

    def to_dict(self) -> dict:
        return {
            "action_names": self.names,
            "mse": self.mse,
            "l1": self.l1,
            "mse_mean": float(np.mean(list(self.mse.values()))),
            "gripper_accuracy": self.gripper_accuracy,
            "phase_mse": self.phase_mse,
            "phase_frames": self.phase_frames,
        }


def score_actions(
    predicted: np.ndarray, recorded: np.ndarray, phases: np.ndarray, names: list[str]
) -> OfflineScores:
    """Scores of predicted against recorded actions, both (T, A) in the dataset's units with
    the gripper last; phases: (T,) indices into ``PHASES``."""
    if predicted.shape != recorded.shape:
        raise ValueError(
            f"predicted actions {predicted.shape} and recorded {recorded.shape} differ in shape"
        )
    err = predicted - recorded
    mse = {n: float(v) for n, v in zip(names, (err**2).mean(axis=0), strict=True)}
    l1 = {n: float(v) for n, v in zip(names, np.abs(err).mean(axis=0), strict=True)}
    gripper = float(np.mean((predicted[:, -1] > 0) == (recorded[:, -1] > 0)))
    phase_mse, phase_frames = {}, {}
    for i, phase in enumerate(PHASES):
        rows = phases == i
        phase_frames[phase] = int(rows.sum())
        phase_mse[phase] = float((err[rows] ** 2).mean()) if rows.any() else None
    return OfflineScores(list(names), mse, l1, gripper, phase_mse, phase_frames)
