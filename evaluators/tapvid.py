"""TAP-Vid point-tracking metrics (Doersch et al., 2022), query-first mode.

Written from the paper's definitions (and checked against the reference
``compute_tapvid_metrics`` formulas): coordinates are scaled to a 256x256 image first, so
the metrics do not depend on the clip's resolution.

Coordinate convention: pixel ``(x, y)``, x to the right and y down, ``(0, 0)`` the top-left
corner of the top-left pixel (pixel centres at ``i + 0.5``), at the clip's native resolution.

In query-first mode every point is queried on frame 0 of its clip and evaluated on frames
``1 .. T-1`` (the query frame itself is excluded). Points whose query is not valid (no
ground truth: the query pixel hit no surface) are excluded from every count.

For each threshold ``d`` in ``THRESHOLDS`` (pixels at 256x256):

- ``<delta^d``: the fraction of ground-truth-visible evaluated points whose prediction is
  within ``d`` (Euclidean, strictly less) of the truth, whatever the predicted visibility;
- ``Jaccard_d = TP / (TP + FN + FP)``, TP: visible in truth and prediction and within ``d``;
  FN: visible in truth and not a TP; FP: predicted visible where the truth is occluded or
  the prediction is farther than ``d``. Hence ``TP + FN`` is the number of visible points.

``delta_avg`` and ``AJ`` are their means over the thresholds; occlusion accuracy ``OA`` is
the fraction of evaluated points whose predicted visibility equals the truth.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from demoforge.errors import DemoforgeError

THRESHOLDS: tuple[int, ...] = (1, 2, 4, 8, 16)
METRIC_SIZE = 256


class MetricsError(DemoforgeError, ValueError):
    """Arrays that do not fit together."""


@dataclass
class TrackMetrics:
    """TAP-Vid metrics of one clip (or their mean over clips). NaN where undefined
    (no ground-truth-visible evaluated point)."""

    average_jaccard: float
    delta_avg: float
    occlusion_accuracy: float
    jaccard: dict[int, float]
    delta: dict[int, float]
    evaluated_points: int
    visible_points: int

    def to_row(self) -> dict:
        row = {k: v for k, v in asdict(self).items() if k not in ("jaccard", "delta")}
        row.update({f"jaccard_{d}": v for d, v in self.jaccard.items()})
        row.update({f"delta_{d}": v for d, v in self.delta.items()})
        return row


def _ratio(num: int, den: int) -> float:
    return float(num) / float(den) if den > 0 else float("nan")


def tapvid_metrics(
    pred_tracks: np.ndarray,
    pred_visible: np.ndarray,
    gt_tracks: np.ndarray,
    gt_visible: np.ndarray,
    width: int,
    height: int,
    query_valid: np.ndarray | None = None,
) -> TrackMetrics:
    """TAP-Vid metrics of one clip, query-first mode (queries on frame 0).

    pred_tracks, gt_tracks: (N, T, 2) float, pixel (x, y) at the clip's resolution
        ``width x height`` in the convention of the module docstring; gt NaN where undefined.
    pred_visible, gt_visible: (N, T) bool, True where the point is visible.
    query_valid: (N,) bool, points with ground truth (default: all).
    Returns the metrics; points are scaled to 256x256 before distances are taken.
    """
    pred_tracks = np.asarray(pred_tracks, dtype=np.float64)
    gt_tracks = np.asarray(gt_tracks, dtype=np.float64)
    pred_visible = np.asarray(pred_visible, dtype=bool)
    gt_visible = np.asarray(gt_visible, dtype=bool)
    n, t = gt_visible.shape if gt_visible.ndim == 2 else (-1, -1)
    if (
        gt_visible.ndim != 2
        or pred_visible.shape != (n, t)
        or pred_tracks.shape != (n, t, 2)
        or gt_tracks.shape != (n, t, 2)
    ):
        raise MetricsError(
            f"shapes do not fit: pred_tracks {pred_tracks.shape}, pred_visible "
            f"{pred_visible.shape}, gt_tracks {gt_tracks.shape}, gt_visible {gt_visible.shape}"
        )
    if width <= 0 or height <= 0:
        raise MetricsError(f"image size must be positive, got {width}x{height}")
    valid = np.ones(n, bool) if query_valid is None else np.asarray(query_valid, dtype=bool)
    evaluated = np.zeros((n, t), bool)
    evaluated[:, 1:] = True
    evaluated &= valid[:, None]
    visible = gt_visible & evaluated
    scale = np.array([METRIC_SIZE / width, METRIC_SIZE / height])
    diff = (pred_tracks - np.nan_to_num(gt_tracks)) * scale
    sq_dist = np.where(np.isfinite(diff).all(-1), np.sum(diff**2, axis=-1), np.inf)
    predicted = pred_visible & evaluated
    jaccard, delta = {}, {}
    for d in THRESHOLDS:
        within = sq_dist < d * d
        true_pos = int(np.sum(within & visible & predicted))
        false_pos = int(np.sum(predicted & (~gt_visible | ~within)))
        jaccard[d] = _ratio(true_pos, int(visible.sum()) + false_pos)
        delta[d] = _ratio(int(np.sum(within & visible)), int(visible.sum()))
    occlusion_correct = int(np.sum((pred_visible == gt_visible) & evaluated))
    return TrackMetrics(
        average_jaccard=float(np.mean(list(jaccard.values()))),
        delta_avg=float(np.mean(list(delta.values()))),
        occlusion_accuracy=_ratio(occlusion_correct, int(evaluated.sum())),
        jaccard=jaccard,
        delta=delta,
        evaluated_points=int(evaluated.sum()),
        visible_points=int(visible.sum()),
    )


def mean_metrics(per_clip: list[TrackMetrics]) -> TrackMetrics:
    """The mean of per-clip metrics over clips (TAP-Vid averages per video), NaNs skipped;
    the point counts are summed."""
    if not per_clip:
        raise MetricsError("no clips to average")

    def mean(values: list[float]) -> float:
        finite = [v for v in values if np.isfinite(v)]
        return float(np.mean(finite)) if finite else float("nan")

    return TrackMetrics(
        average_jaccard=mean([m.average_jaccard for m in per_clip]),
        delta_avg=mean([m.delta_avg for m in per_clip]),
        occlusion_accuracy=mean([m.occlusion_accuracy for m in per_clip]),
        jaccard={d: mean([m.jaccard[d] for m in per_clip]) for d in THRESHOLDS},
        delta={d: mean([m.delta[d] for m in per_clip]) for d in THRESHOLDS},
        evaluated_points=sum(m.evaluated_points for m in per_clip),
        visible_points=sum(m.visible_points for m in per_clip),
    )
