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
