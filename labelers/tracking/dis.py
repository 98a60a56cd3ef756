"""``dis``: OpenCV DIS dense optical flow chained frame to frame, sampled bilinearly at the
points, with the same forward-backward check as ``lk`` (a point lost once stays lost)."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from demoforge.labelers.tracking.base import Tracker, check_clip
from demoforge.labelers.tracking.lk import CV_OFFSET, inside

PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}


def sample_flow(flow: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Bilinear sample of ``flow`` (H, W, 2) float32 (dx, dy) pixels, at ``points`` (N, 2)
    float32 OpenCV pixel coordinates (edge values repeated outside); returns (N, 2)."""
    xy = points.reshape(1, -1, 2).astype(np.float32)
    sampled = cv2.remap(
        flow, xy[..., 0], xy[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
    )
    return sampled.reshape(-1, 2)


@dataclass
class DenseInverseSearch(Tracker):
    """DIS flow tracker (see the module docstring)."""

    name = "dis"
    preset: str = "medium"
    finest_scale: int = 0  # 0: flow at full resolution (the presets stop at 1/2 or 1/4)
    fb_threshold: float = 1.0

    def options(self) -> dict:
        return {
            "preset": self.preset,
            "finest_scale": self.finest_scale,
            "fb_threshold": self.fb_threshold,
        }

    def track(self, video: np.ndarray, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        video, queries = check_clip(video, queries)
        t_count, height, width = video.shape[:3]
        flow_engine = cv2.DISOpticalFlow_create(PRESETS[self.preset])
        flow_engine.setFinestScale(self.finest_scale)
        tracks = np.empty((len(queries), t_count, 2), np.float32)
        visible = np.zeros((len(queries), t_count), bool)
        tracks[:, 0], visible[:, 0] = queries, True
        points = queries - CV_OFFSET
        prev = cv2.cvtColor(video[0], cv2.COLOR_RGB2GRAY)
        for t in range(1, t_count):
            cur = cv2.cvtColor(video[t], cv2.COLOR_RGB2GRAY)
            forward = flow_engine.calc(prev, cur, None)
            backward = flow_engine.calc(cur, prev, None)
            moved = points + sample_flow(forward, points)
            back = moved + sample_flow(backward, moved)
            ok = np.linalg.norm(back - points, axis=1) < self.fb_threshold
            points = moved.astype(np.float32)
            tracks[:, t] = points + CV_OFFSET
            visible[:, t] = visible[:, t - 1] & ok & inside(tracks[:, t], width, height)
            prev = cur
        return tracks, visible
