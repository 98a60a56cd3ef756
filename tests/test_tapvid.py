"""TAP-Vid metrics against hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest

from demoforge.evaluators.tapvid import MetricsError, mean_metrics, tapvid_metrics


def _straight_tracks(n: int, t: int, size: float = 256.0) -> np.ndarray:
    rng = np.random.default_rng(0)
    start = rng.uniform(0.2 * size, 0.8 * size, size=(n, 1, 2))
    return (start + np.arange(t)[None, :, None] * 0.5).astype(np.float32)


def test_perfect_prediction_scores_one():
    gt = _straight_tracks(5, 6)
    visible = np.ones((5, 6), bool)
    visible[1, 3:] = False
    m = tapvid_metrics(gt, visible, gt, visible, 256, 256)
    assert m.average_jaccard == m.delta_avg == m.occlusion_accuracy == 1.0
    assert m.evaluated_points == 5 * 5  # frame 0 (the query frame) is not evaluated
    assert m.visible_points == 5 * 5 - 3


def test_all_occluded_prediction():
    gt = _straight_tracks(4, 5)
    gt_visible = np.ones((4, 5), bool)
    gt_visible[0, 2:] = False  # 3 of the 16 evaluated points are occluded
    m = tapvid_metrics(gt, np.zeros((4, 5), bool), gt, gt_visible, 256, 256)
    assert m.average_jaccard == 0.0  # no true positive
    assert m.delta_avg == 1.0  # positions are exact; delta ignores predicted visibility
    assert m.occlusion_accuracy == pytest.approx(3 / 16)


def test_constant_three_pixel_offset():
    gt = _straight_tracks(6, 4)
    visible = np.ones((6, 4), bool)
    m = tapvid_metrics(gt + np.float32([3.0, 0.0]), visible, gt, visible, 256, 256)
    assert m.delta == {1: 0.0, 2: 0.0, 4: 1.0, 8: 1.0, 16: 1.0}
    assert m.jaccard == {1: 0.0, 2: 0.0, 4: 1.0, 8: 1.0, 16: 1.0}
    assert m.delta_avg == pytest.approx(0.6) and m.average_jaccard == pytest.approx(0.6)
    assert m.occlusion_accuracy == 1.0
    # at 128x128 a 3 px error is 6 px after scaling to 256: within 8 and 16 only
    small = tapvid_metrics(gt / 2 + np.float32([3, 0]), visible, gt / 2, visible, 128, 128)
    assert small.delta == {1: 0.0, 2: 0.0, 4: 0.0, 8: 1.0, 16: 1.0}


def test_invariant_to_image_size_after_rescaling():
    rng = np.random.default_rng(1)
    gt = _straight_tracks(8, 7)
    pred = gt + rng.normal(0, 4, size=gt.shape).astype(np.float32)
    gt_vis, pred_vis = rng.random((8, 7)) > 0.2, rng.random((8, 7)) > 0.3
    base = tapvid_metrics(pred, pred_vis, gt, gt_vis, 256, 256)
    scale = np.float32([640 / 256, 96 / 256])  # anisotropic: 640 x 96 image
    other = tapvid_metrics(pred * scale, pred_vis, gt * scale, gt_vis, 640, 96)
    assert other.to_row() == pytest.approx(base.to_row())


def test_hand_computed_mixed_case():
    # 2 points, 3 frames (frames 1 and 2 evaluated); see the TAP-Vid definitions
    gt = np.zeros((2, 3, 2), np.float32) + 100
    pred = gt.copy()
    pred[1, 2] += [10.0, 0.0]  # 10 px off: within 16 only
    gt_vis = np.array([[True, True, False], [True, True, True]])
    pred_vis = np.array([[True, True, True], [True, False, True]])
    m = tapvid_metrics(pred, pred_vis, gt, gt_vis, 256, 256)
    # d < 16: TP 1 (p0 f1), visible 3, FP 2 (p0 f2 occluded, p1 f2 too far) -> 1/5
    assert m.jaccard == pytest.approx({1: 0.2, 2: 0.2, 4: 0.2, 8: 0.2, 16: 0.5})
    assert m.delta == pytest.approx({1: 2 / 3, 2: 2 / 3, 4: 2 / 3, 8: 2 / 3, 16: 1.0})
    assert m.average_jaccard == pytest.approx(0.26)
    assert m.occlusion_accuracy == pytest.approx(0.5)


def test_invalid_queries_are_excluded_and_shapes_checked():
    gt = _straight_tracks(3, 4)
    visible = np.ones((3, 4), bool)
    wild = gt.copy()
    wild[2] = np.nan
    m = tapvid_metrics(gt, visible, wild, visible, 256, 256, np.array([True, True, False]))
    assert m.average_jaccard == 1.0 and m.evaluated_points == 2 * 3
    with pytest.raises(MetricsError, match="shapes"):
        tapvid_metrics(gt[:, :3], visible, gt, visible, 256, 256)
    with pytest.raises(MetricsError):
        mean_metrics([])


def test_mean_over_clips():
    gt = _straight_tracks(2, 3)
    visible = np.ones((2, 3), bool)
    perfect = tapvid_metrics(gt, visible, gt, visible, 256, 256)
    lost = tapvid_metrics(gt, np.zeros_like(visible), gt, visible, 256, 256)
    mean = mean_metrics([perfect, lost])
    assert mean.average_jaccard == pytest.approx(0.5)
    assert mean.occlusion_accuracy == pytest.approx(0.5)
    assert mean.evaluated_points == perfect.evaluated_points * 2
