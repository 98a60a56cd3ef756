"""The tracker interface every backend implements.

A backend takes one clip and its query points on frame 0 and returns a track and a
visibility flag per point and frame. Coordinates follow ``labelers.tracking.clips``: pixel
``(x, y)``, ``(0, 0)`` the top-left corner of the top-left pixel, native resolution.

``track_batch`` exists for batched models on an accelerator (a learned tracker moves its
weights to ``device`` once and runs several clips per forward pass); the CPU backends
inherit the default, a loop over ``track``.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import ClassVar

import numpy as np

from demoforge.errors import DemoforgeError


class TrackerError(DemoforgeError, ValueError):
    """Input a tracker cannot take (wrong shape or dtype), or an unknown backend."""


def check_clip(video: np.ndarray, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Validate a clip (T, H, W, 3) uint8 and queries (N, 2) float; returns them contiguous,
    queries as float32."""
    video = np.asarray(video)
    if video.ndim != 4 or video.shape[-1] != 3 or video.dtype != np.uint8 or len(video) < 1:
        raise TrackerError(
            f"video must be (T, H, W, 3) uint8 with T >= 1, got {video.shape} {video.dtype}"
        )
    queries = np.asarray(queries, dtype=np.float32)
    if queries.ndim != 2 or queries.shape[1] != 2 or not np.isfinite(queries).all():
        raise TrackerError(f"queries must be finite (N, 2) pixel (x, y), got {queries.shape}")
    return np.ascontiguousarray(video), np.ascontiguousarray(queries)


class Tracker(ABC):
    """A point tracker. Subclasses set ``name`` and implement ``track``."""

    name: ClassVar[str] = ""
    device: str = "cpu"

    @abstractmethod
    def track(self, video: np.ndarray, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Track ``queries`` through ``video``.

        video: (T, H, W, 3) uint8 RGB frames of one clip, in time order.
        queries: (N, 2) float32 pixel (x, y) on frame 0.
        Returns tracks (N, T, 2) float32 pixel (x, y) per frame (``tracks[:, 0]`` equals
        ``queries``) and visible (N, T) bool (``visible[:, 0]`` is True).
        """

    def track_batch(
        self, videos: list[np.ndarray], queries: list[np.ndarray]
    ) -> list[tuple[np.ndarray, np.ndarray]]:
        """``track`` over several clips (each with its own T, H, W and N); results in order.
        Batched backends override this to run clips together on ``device``."""
        if len(videos) != len(queries):
            raise TrackerError(f"{len(videos)} videos but {len(queries)} query arrays")
        return [self.track(v, q) for v, q in zip(videos, queries, strict=True)]

    def options(self) -> dict:
        """The settings that change this tracker's output (for fingerprints and cards)."""
        return {}
