"""Offline action metrics, each under its own name.

Three prediction schemes give three different errors (see ``pipelines.evaluate``):

- ``one_step``: the action the policy predicts for frame t from frame t's observation (for a
  chunking policy: the first action of the chunk predicted at every frame);
- ``chunk_every_frame``: the whole chunk predicted at every frame against the recorded actions
  it covers (ACT's own validation quantity);
- ``open_loop_queue``: what the policy's action queue executes when stepped through the episode
  (chunks from boundaries fixed at frame 0, executed open loop).

Every figure is per action dimension, in action units and normalised by the dataset's action
standard deviation; the gripper's open/close accuracy comes with its balanced accuracy; and a
constant predictor (the dataset's mean action) is scored beside, as the baseline to beat.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from demoforge.errors import InputError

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


def balanced_accuracy(predicted_closed: np.ndarray, recorded_closed: np.ndarray) -> float | None:
    """Mean of the recall on closed frames and the recall on open frames (0.5 for any constant
    predictor); None when the recorded frames hold one class only. Both (T,) bool."""
    recalls = [
        float(np.mean(predicted_closed[recorded_closed == c]))
        if c
        else float(np.mean(~predicted_closed[recorded_closed == c]))
        for c in (True, False)
        if (recorded_closed == c).any()
    ]
    return float(np.mean(recalls)) if len(recalls) == 2 else None


@dataclass
class OfflineScores:
    """Errors of predicted against recorded actions. mse, l1: per action dimension (name ->
    value) in squared / plain action units; nmse: per dimension, mse / std**2 of the dataset's
    actions (dimensionless); arm_mse_mean: mse averaged over the non-gripper dimensions (which
    share units); nmse_mean: nmse averaged over every dimension; phase_nmse: nmse averaged over
    dimensions per phase."""

    names: list[str]
    frames: int
    mse: dict[str, float]
    l1: dict[str, float]
    nmse: dict[str, float]
    arm_mse_mean: float
    nmse_mean: float
    gripper_accuracy: float
    gripper_balanced_accuracy: float | None
    phase_nmse: dict[str, float | None]
    phase_frames: dict[str, int]

    def to_dict(self) -> dict:
        return {
            "frames": self.frames,
            "mse": self.mse,
            "l1": self.l1,
            "nmse": self.nmse,
            "arm_mse_mean": self.arm_mse_mean,
            "nmse_mean": self.nmse_mean,
            "gripper_accuracy": self.gripper_accuracy,
            "gripper_balanced_accuracy": self.gripper_balanced_accuracy,
            "phase_nmse": self.phase_nmse,
            "phase_frames": self.phase_frames,
        }

    def flat(self, prefix: str) -> dict[str, float | None]:
        """One-level ``{prefix/key[/dim]: value}`` for a per-episode table row."""
        out: dict[str, float | None] = {}
        for key, value in self.to_dict().items():
            if isinstance(value, dict):
                out.update({f"{prefix}/{key}/{k}": v for k, v in value.items()})
            else:
                out[f"{prefix}/{key}"] = value
        return out


def score_actions(
    predicted: np.ndarray,
    recorded: np.ndarray,
    phases: np.ndarray,
    names: list[str],
    action_std: np.ndarray,
) -> OfflineScores:
    """Scores of predicted against recorded actions.

    predicted, recorded: (T, A) float in the dataset's action units, gripper last (> 0 closing);
    phases: (T,) int indices into ``PHASES``; names: A action names; action_std: (A,) the
    dataset's per-dimension action standard deviation (action units), for normalising.
    """
    if predicted.shape != recorded.shape or recorded.shape[1] != len(names):
        raise InputError(
            f"predicted actions {predicted.shape}, recorded {recorded.shape} and "
            f"{len(names)} action names do not agree"
        )
    err = predicted - recorded
    scale = np.maximum(np.asarray(action_std, dtype=np.float64), 1e-8) ** 2
    sq = err**2
    mse_v, nmse_v = sq.mean(axis=0), (sq / scale).mean(axis=0)
    pred_closed, rec_closed = predicted[:, -1] > 0, recorded[:, -1] > 0
    phase_nmse, phase_frames = {}, {}
    for i, phase in enumerate(PHASES):
        rows = phases == i
        phase_frames[phase] = int(rows.sum())
        phase_nmse[phase] = float((sq[rows] / scale).mean()) if rows.any() else None
    return OfflineScores(
        names=list(names),
        frames=len(recorded),
        mse=dict(zip(names, map(float, mse_v), strict=True)),
        l1=dict(zip(names, map(float, np.abs(err).mean(axis=0)), strict=True)),
        nmse=dict(zip(names, map(float, nmse_v), strict=True)),
        arm_mse_mean=float(mse_v[:-1].mean()),
        nmse_mean=float(nmse_v.mean()),
        gripper_accuracy=float(np.mean(pred_closed == rec_closed)),
        gripper_balanced_accuracy=balanced_accuracy(pred_closed, rec_closed),
        phase_nmse=phase_nmse,
        phase_frames=phase_frames,
    )


def constant_baseline(recorded: np.ndarray, action_mean: np.ndarray) -> np.ndarray:
    """(T, A) predictions of the constant predictor: the dataset's mean action at every frame,
    with the gripper set to the dataset's more frequent command (its sign of the mean)."""
    constant = np.asarray(action_mean, dtype=np.float64).copy()
    constant[-1] = 1.0 if constant[-1] > 0 else -1.0
    return np.broadcast_to(constant, recorded.shape).copy()


def chunk_targets(chunks: np.ndarray, recorded: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pairs of (predicted, recorded) actions of a chunk predicted at every frame.

    chunks: (T, H, A) the chunk predicted from frame t's observation, step h predicting frame
    t + h; recorded: (T, A). Returns ``(pred, target)``, each (T, H, A), with NaN where
    t + h >= T (past the episode's end).
    """
    frames, horizon, _ = chunks.shape
    target = np.full(chunks.shape, np.nan)
    pred = chunks.astype(np.float64).copy()
    for h in range(horizon):
        target[: frames - h, h] = recorded[h:]
        pred[frames - h :, h] = np.nan
    return pred, target


def chunk_mse_by_horizon(
    pred: np.ndarray, target: np.ndarray, action_std: np.ndarray
) -> dict[str, list]:
    """Per chunk step h: mse (action units, per dimension), nmse averaged over dimensions, and
    the number of (frame, h) pairs, from ``chunk_targets``' (N, H, A) arrays (NaN = no pair);
    steps no episode is long enough for are left out."""
    valid = ~np.isnan(target[..., 0])
    sq = (pred - target) ** 2
    scale = np.maximum(np.asarray(action_std, dtype=np.float64), 1e-8) ** 2
    counts = valid.sum(axis=0)
    horizons = [h for h in range(sq.shape[1]) if counts[h] > 0]  # longer chunks than episodes
    mse = [sq[valid[:, h], h].mean(axis=0).tolist() for h in horizons]
    nmse = [float((sq[valid[:, h], h] / scale).mean()) for h in horizons]
    return {"mse_per_dim": mse, "nmse_mean": nmse, "pairs": [int(counts[h]) for h in horizons]}
