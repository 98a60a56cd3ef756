"""``lk``: OpenCV pyramidal Lucas-Kanade, frame to frame, with a forward-backward check.

Each frame's points are tracked from the previous frame to this one and back again; a point
whose round trip misses its start by ``fb_threshold`` pixels or more (or that LK loses, or
that leaves the image) is marked not visible, and a point lost once stays lost. Lost points
are still moved along (by LK where it converges) so that their positions stay estimates.

Options (the registry's ``lk-anchored`` turns them on):

- ``anchor``: every frame, each point is also re-tracked directly from the query frame
  (initial guess: the chained estimate; ``static_guess`` adds the query position itself);
  a direct match that passes its own forward-backward check (``anchor_fb_threshold``)
  replaces the chained estimate and makes the point visible again, so drift does not
  accumulate and points come back after an occlusion.
- ``hold_threshold``: a point whose LK window is textureless (minimum eigenvalue below
  ``min_eigen``; LK cannot locate it) is held where it was, and is visible while its
  window still matches the query window within ``hold_threshold`` grey levels (mean
  absolute difference). This is a static-scene prior, right for a fixed camera.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from demoforge.labelers.tracking.base import Tracker, check_clip

CV_OFFSET = 0.5  # OpenCV puts (0, 0) at the centre of the top-left pixel; we put it at its corner


def inside(points: np.ndarray, width: int, height: int) -> np.ndarray:
    """(N,) bool: points (N, 2) pixel (x, y) (our convention) inside the image."""
    return (
        (points[:, 0] >= 0) & (points[:, 0] < width) & (points[:, 1] >= 0) & (points[:, 1] < height)
    )


def patch_difference(
    src: np.ndarray, src_points: np.ndarray, dst: np.ndarray, dst_points: np.ndarray, window: int
) -> np.ndarray:
    """Mean absolute grey-level difference (N,) float32 between the ``window x window``
    patches of ``src`` at ``src_points`` and of ``dst`` at ``dst_points`` ((H, W) uint8
    images, (N, 2) OpenCV pixel coordinates), sampled bilinearly."""
    offsets = np.stack(np.meshgrid(np.arange(window), np.arange(window)), -1).reshape(-1, 2)
    offsets = (offsets - (window - 1) / 2).astype(np.float32)

    def patches(image: np.ndarray, points: np.ndarray) -> np.ndarray:
        grid = (points[:, None, :] + offsets[None]).astype(np.float32)
        return cv2.remap(
            image, grid[..., 0], grid[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
        ).astype(np.float32)

    return np.abs(patches(src, src_points) - patches(dst, dst_points)).mean(axis=1)


@dataclass
class LucasKanade(Tracker):
    """Pyramidal LK with a forward-backward check (see the module docstring)."""

    name = "lk"
    window: int = 15
    levels: int = 3
    fb_threshold: float = 1.0
    iterations: int = 30
    epsilon: float = 0.01
    anchor: bool = False
    anchor_fb_threshold: float | None = None
    static_guess: bool = False
    min_eigen: float = 1e-4
    hold_threshold: float | None = None
    lost_stays_lost: bool = True

    def options(self) -> dict:
        return {
            "window": self.window,
            "levels": self.levels,
            "fb_threshold": self.fb_threshold,
            "iterations": self.iterations,
            "epsilon": self.epsilon,
            "anchor": self.anchor,
            "anchor_fb_threshold": self.anchor_fb_threshold,
            "static_guess": self.static_guess,
            "min_eigen": self.min_eigen,
            "hold_threshold": self.hold_threshold,
            "lost_stays_lost": self.lost_stays_lost,
        }

    def _flow(
        self, src, dst, points: np.ndarray, guess: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """LK of ``points`` (N, 2) float32 OpenCV pixel coordinates from ``src`` to ``dst``
        ((H, W) uint8 grayscale); returns the new points (N, 2), a status (N,) bool and the
        mean absolute grey-level difference of the matched windows (N,) float32."""
        moved, status, error = cv2.calcOpticalFlowPyrLK(
            src,
            dst,
            points.reshape(-1, 1, 2),
            None if guess is None else guess.reshape(-1, 1, 2).copy(),
            flags=0 if guess is None else cv2.OPTFLOW_USE_INITIAL_FLOW,
            winSize=(self.window, self.window),
            minEigThreshold=self.min_eigen,
            maxLevel=self.levels,
            criteria=(
                cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS,
                self.iterations,
                self.epsilon,
            ),
        )
        return moved.reshape(-1, 2), status.ravel().astype(bool), error.ravel()

    def _checked_flow(
        self,
        src,
        dst,
        points: np.ndarray,
        guess: np.ndarray | None = None,
        threshold: float | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """LK from ``src`` to ``dst`` and back; returns the moved points (N, 2) (kept where LK
        fails), whether the round trip ends within ``fb_threshold`` (N,) bool, the forward
        match error (N,) (grey levels, inf where not consistent) and the forward LK status
        (N,) bool (False: LK could not locate the window, e.g. textureless)."""
        moved, ok_fwd, error = self._flow(src, dst, points, guess)
        moved = np.where(
            ok_fwd[:, None] & np.isfinite(moved), moved, points if guess is None else guess
        )
        back, ok_bwd, _ = self._flow(dst, src, moved, points)
        round_trip = np.linalg.norm(back - points, axis=1)
        threshold = self.fb_threshold if threshold is None else threshold
        ok = ok_fwd & ok_bwd & (round_trip < threshold)
        return moved.astype(np.float32), ok, np.where(ok, error, np.inf), ok_fwd

    def _anchored(
        self, first, cur, anchors: np.ndarray, guesses: list[np.ndarray]
    ) -> tuple[np.ndarray, np.ndarray]:
        """Re-track ``anchors`` (N, 2) from the query frame ``first`` to ``cur`` from each
        initial guess (N, 2); per point, the consistent result with the lowest match error.
        Returns points (N, 2) (NaN where none is consistent) and found (N,) bool."""
        best = np.full_like(anchors, np.nan)
        best_error = np.full(len(anchors), np.inf, np.float32)
        for guess in guesses:
            moved, ok, error, _ = self._checked_flow(
                first, cur, anchors, guess, self.anchor_fb_threshold
            )
            better = ok & (error < best_error)
            best[better], best_error[better] = moved[better], error[better]
        return best, np.isfinite(best_error)

    def track(self, video: np.ndarray, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        video, queries = check_clip(video, queries)
        t_count, height, width = video.shape[:3]
        tracks = np.empty((len(queries), t_count, 2), np.float32)
        visible = np.zeros((len(queries), t_count), bool)
        tracks[:, 0], visible[:, 0] = queries, True
        points = queries - CV_OFFSET
        first = prev = cv2.cvtColor(video[0], cv2.COLOR_RGB2GRAY)
        anchors = queries - CV_OFFSET
        for t in range(1, t_count):
            cur = cv2.cvtColor(video[t], cv2.COLOR_RGB2GRAY)
            moved, ok, _, located = self._checked_flow(prev, cur, points)
            textureless = ~located
            chained_visible = visible[:, t - 1] if self.lost_stays_lost else True
            ok = ok & chained_visible
            if self.anchor:
                guesses = [moved, anchors] if self.static_guess else [moved]
                direct, found = self._anchored(first, cur, anchors, guesses)
                moved = np.where(found[:, None], direct, moved)
                ok = ok | found
                textureless &= ~found
            if self.hold_threshold is not None:
                moved = np.where(textureless[:, None], points, moved)
                same = (
                    patch_difference(first, anchors, cur, moved, self.window) < self.hold_threshold
                )
                ok = np.where(textureless, same, ok)
            points = moved.astype(np.float32)
            tracks[:, t] = points + CV_OFFSET
            visible[:, t] = ok & inside(tracks[:, t], width, height)
            prev = cur
        return tracks, visible
