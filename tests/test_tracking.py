"""Clips, query grids and the OpenCV tracker backends on synthetic videos with known motion."""

from __future__ import annotations

import numpy as np
import pytest

from demoforge.labelers.tracking.base import TrackerError
from demoforge.labelers.tracking.clips import ClipError, ClipSpec, ClipWindow, cut_clips, query_grid
from demoforge.labelers.tracking.registry import BACKENDS, describe_backends, make_tracker


def texture_video(shift: tuple[float, float], frames: int, size: int = 64) -> np.ndarray:
    """(T, size, size, 3) uint8 frames of a smooth analytic texture translated by ``shift``
    (dx, dy) pixels per frame, sampled exactly at pixel centres (no resampling error)."""
    rng = np.random.default_rng(3)
    freqs = rng.uniform(-0.6, 0.6, size=(12, 2))
    phases = rng.uniform(0, 2 * np.pi, size=12)
    ys, xs = np.mgrid[0:size, 0:size] + 0.5
    video = []
    for t in range(frames):
        x, y = xs - t * shift[0], ys - t * shift[1]
        image = sum(np.sin(fx * x + fy * y + p) for (fx, fy), p in zip(freqs, phases, strict=True))
        gray = np.clip(128 + 20 * image, 0, 255).astype(np.uint8)
        video.append(np.repeat(gray[..., None], 3, axis=2))
    return np.stack(video)


def test_query_grid_layout_and_margin():
    q = query_grid(100, 60, grid=4, margin=10)
    assert q.shape == (16, 2) and q.dtype == np.float32
    # row-major: x varies fastest; cell centres of the 80 x 40 inner area
    assert np.allclose(q[:4, 0], [20, 40, 60, 80]) and np.allclose(q[:4, 1], 15)
    assert np.allclose(q[::4, 1], [15, 25, 35, 45])
    default = query_grid(128, 128)
    assert len(default) == 400
    assert default.min() > 0.05 * 128 and default.max() < 128 - 0.05 * 128
    jittered = query_grid(128, 128, grid=20, jitter=0.5, seed=7)
    assert np.array_equal(jittered, query_grid(128, 128, grid=20, jitter=0.5, seed=7))
    assert 0 < np.abs(jittered - default).max() <= 0.25 * (128 - 12.8) / 20 + 1e-4
    with pytest.raises(ClipError, match="--grid"):
        query_grid(64, 64, grid=0)
    with pytest.raises(ClipError, match="--margin"):
        query_grid(64, 64, margin=40)


def test_cut_clips_by_time():
    spec = ClipSpec(clip_seconds=4.5, min_seconds=4.0)
    assert cut_clips(300, 20, spec) == [
        ClipWindow(0, 90),
        ClipWindow(90, 180),
        ClipWindow(180, 270),
    ]
    assert cut_clips(85, 20, spec) == [ClipWindow(0, 85)]  # 4.25 s: one clip of all of it
    assert cut_clips(79, 20, spec) == []  # shorter than --min-seconds
    strided = cut_clips(120, 20, ClipSpec(4.5, stride_seconds=1.0, min_seconds=4.0))
    assert [w.start for w in strided] == [0, 20] and all(w.frames == 90 for w in strided)
    with pytest.raises(ClipError, match="--min-seconds"):
        ClipSpec(clip_seconds=2.0, min_seconds=3.0)


@pytest.mark.parametrize(
    ("backend", "tolerance"), [("lk", 0.1), ("lk-anchored", 0.1), ("dis", 0.3)]
)
def test_subpixel_translation_is_tracked(backend, tolerance):
    shift = np.array([0.37, -0.21])
    video = texture_video(tuple(shift), frames=12)
    queries = query_grid(64, 64, grid=5, margin=16)
    tracks, visible = make_tracker(backend).track(video, queries)
    assert tracks.shape == (25, 12, 2) and tracks.dtype == np.float32
    expected = queries[:, None, :] + np.arange(12)[None, :, None] * shift
    assert np.abs(tracks - expected).max() < tolerance
    assert visible.all()


def _occluded_video() -> np.ndarray:
    """A static texture; frames 4-6 cover the square [20, 44)^2 with a flat grey patch."""
    video = texture_video((0.0, 0.0), frames=10)
    video[4:7, 20:44, 20:44] = 128
    return video


def test_lk_loses_an_occluded_point_for_good():
    queries = np.array([[32.0, 32.0], [8.0, 8.0]], np.float32)
    tracks, visible = make_tracker("lk").track(_occluded_video(), queries)
    assert visible[0, :4].all() and not visible[0, 4:].any()  # lost once, stays lost
    assert visible[1].all()  # the point outside the patch is unaffected


def test_anchored_lk_recovers_after_the_occlusion():
    queries = np.array([[32.0, 32.0]], np.float32)
    tracks, visible = make_tracker("lk-anchored").track(_occluded_video(), queries)
    assert visible[0, :4].all() and not visible[0, 4:7].any() and visible[0, 7:].all()
    assert np.abs(tracks[0, 7:] - queries[0]).max() < 0.1


def test_registry_and_input_checks():
    assert {"lk", "dis"} <= set(BACKENDS)
    assert all(name in describe_backends() for name in BACKENDS)
    with pytest.raises(TrackerError, match="choose one of: lk"):
        make_tracker("cotracker9")
    tracker = make_tracker("lk", window=11)
    assert tracker.name == "lk" and tracker.options()["window"] == 11 and tracker.device == "cpu"
    with pytest.raises(TrackerError, match="uint8"):
        tracker.track(np.zeros((3, 8, 8, 3), np.float32), np.zeros((1, 2), np.float32))
    with pytest.raises(TrackerError, match="queries"):
        tracker.track(np.zeros((3, 8, 8, 3), np.uint8), np.zeros((1, 3), np.float32))


def test_track_batch_matches_track():
    video = texture_video((0.5, 0.25), frames=5)
    queries = query_grid(64, 64, grid=3, margin=16)
    tracker = make_tracker("dis")
    batch = tracker.track_batch([video, video[:3]], [queries, queries[:2]])
    single = tracker.track(video, queries)
    assert np.array_equal(batch[0][0], single[0]) and batch[1][0].shape == (2, 3, 2)
