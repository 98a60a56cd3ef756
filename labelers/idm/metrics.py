"""Scores of predicted against true actions: per-dimension R² and MSE, gripper accuracy."""

from __future__ import annotations

import numpy as np


def gripper_index(names: list[str]) -> int:
    """The gripper dimension: the one named ``gripper``, else the last."""
    return names.index("gripper") if "gripper" in names else len(names) - 1


def action_metrics(predicted: np.ndarray, true: np.ndarray, names: list[str]) -> dict:
    """predicted, true: (N, A) float in the dataset's action units, columns in ``names`` order.

    Returns ``r2`` and ``mse`` per name (R² = 1 - SSE/SST about the true mean of these N rows;
    ``None`` for a dimension whose true values are constant), their means, and
    ``gripper_accuracy``: the fraction of rows where the gripper command's sign (> 0 closing)
    agrees.
    """
    predicted = np.asarray(predicted, dtype=np.float64)
    true = np.asarray(true, dtype=np.float64)
    if predicted.shape != true.shape or predicted.ndim != 2 or predicted.shape[1] != len(names):
        raise ValueError(
            f"predicted {predicted.shape} and true {true.shape} actions must both be (N, {len(names)})"
        )
    if len(true) == 0:
        raise ValueError("no actions to score")
    sse = ((predicted - true) ** 2).sum(axis=0)
    sst = ((true - true.mean(axis=0)) ** 2).sum(axis=0)
    r2 = [float(1 - e / s) if s > 1e-12 else None for e, s in zip(sse, sst, strict=True)]
    mse = (sse / len(true)).tolist()
    g = gripper_index(names)
    finite_r2 = [v for v in r2 if v is not None]
    return {
        "r2": dict(zip(names, r2, strict=True)),
        "mse": dict(zip(names, mse, strict=True)),
        "r2_mean": float(np.mean(finite_r2)) if finite_r2 else None,
        "r2_min": float(np.min(finite_r2)) if finite_r2 else None,
        "mse_mean": float(np.mean(mse)),
        "gripper_accuracy": float(np.mean((predicted[:, g] > 0) == (true[:, g] > 0))),
        "frames": len(true),
    }


def first_close(gripper: np.ndarray) -> int | None:
    """gripper: (T,) gripper commands (> 0 closing). The first frame commanded closed, or
    None when the gripper is never closed."""
    closed = np.flatnonzero(np.asarray(gripper) > 0)
    return int(closed[0]) if len(closed) else None


def label_diagnostics(predicted: np.ndarray, true: np.ndarray, names: list[str]) -> dict:
    """Where labels go wrong in one episode. predicted, true: (T, A) float in action units,
    columns in ``names`` order, rows in frame order.

    Phases split at the true first gripper close: ``approach`` (frames before it) and
    ``grasp`` (from it on; the whole episode is ``approach`` when the truth never closes).
    Returns per phase the frames, the mean squared error over the arm dimensions (every
    dimension but the gripper) and the per-name ``bias`` (mean of predicted - true); and
    ``gripper_switch``: the true and labelled first close frames and their offset in frames
    (labelled - true; positive: the labels close late; None when either never closes)."""
    predicted = np.asarray(predicted, dtype=np.float64)
    true = np.asarray(true, dtype=np.float64)
    g = gripper_index(names)
    arm = [i for i in range(len(names)) if i != g]
    true_close, label_close = first_close(true[:, g]), first_close(predicted[:, g])
    split = true_close if true_close is not None else len(true)
    phases = {}
    for phase, rows in (("approach", slice(0, split)), ("grasp", slice(split, len(true)))):
        error = predicted[rows] - true[rows]
        if len(error) == 0:
            continue
        phases[phase] = {
            "frames": len(error),
            "arm_mse": float((error[:, arm] ** 2).mean()),
            "bias": dict(zip(names, error.mean(axis=0).tolist(), strict=True)),
        }
    offset = None if true_close is None or label_close is None else label_close - true_close
    return {
        "phases": phases,
        "gripper_switch": {"true": true_close, "labeled": label_close, "offset_frames": offset},
    }
