"""Cutting videos into clips by time, and query grids on a clip's first frame.

Coordinate convention (everywhere in demoforge's tracking): pixel ``(x, y)``, x to the right
and y down, ``(0, 0)`` the top-left corner of the top-left pixel, so the centre of pixel
``(column i, row j)`` is ``(i + 0.5, j + 0.5)``; at the clip's native resolution.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from demoforge.errors import DemoforgeError
from demoforge.options import option


class ClipError(DemoforgeError, ValueError):
    """Clip or grid settings that cannot work."""


@dataclass(frozen=True)
class ClipSpec:
    """How clips are cut: ``clip_seconds`` long, a new one every ``stride_seconds`` (default:
    back to back); a video shorter than ``clip_seconds`` but at least ``min_seconds`` long
    gives one clip of its whole length; a shorter one gives none."""

    clip_seconds: float = option(4.5, "Clip length in seconds.")
    stride_seconds: float | None = option(
        None, "Seconds between clip starts (default: clip length)."
    )
    min_seconds: float = option(4.0, "Videos shorter than this give no clip (they are counted).")

    def __post_init__(self) -> None:
        for name in ("clip_seconds", "stride_seconds", "min_seconds"):
            value = getattr(self, name)
            if value is not None and not math.isfinite(value):
                raise ClipError(f"--{name.replace('_', '-')} must be a finite number, got {value}")
        if self.clip_seconds <= 0:
            raise ClipError(f"--clip-seconds must be positive, got {self.clip_seconds}")
        if self.stride_seconds is not None and self.stride_seconds <= 0:
            raise ClipError(f"--stride-seconds must be positive, got {self.stride_seconds}")
        if not 0 < self.min_seconds <= self.clip_seconds:
            raise ClipError(
                f"--min-seconds must be in (0, clip seconds = {self.clip_seconds}], "
                f"got {self.min_seconds}"
            )


@dataclass(frozen=True)
class ClipWindow:
    """Frames ``start <= f < stop`` of one video (a clip has ``stop - start`` frames)."""

    start: int
    stop: int

    @property
    def frames(self) -> int:
        return self.stop - self.start


def cut_clips(num_frames: int, fps: float, spec: ClipSpec) -> list[ClipWindow]:
    """The clip windows of a video of ``num_frames`` frames at ``fps`` Hz, in time order.

    A clip has ``round(clip_seconds * fps)`` frames (at least 2: a first and a last image);
    starts are ``round(k * stride_seconds * fps)``. Empty when the video is shorter than
    ``min_seconds``.
    """
    length = max(round(spec.clip_seconds * fps), 2)
    minimum = max(round(spec.min_seconds * fps), 2)
    stride = max(round((spec.stride_seconds or spec.clip_seconds) * fps), 1)
    if num_frames < minimum:
        return []
    if num_frames < length:
        return [ClipWindow(0, num_frames)]
    return [ClipWindow(s, s + length) for s in range(0, num_frames - length + 1, stride)]


def query_grid(
    width: int,
    height: int,
    grid: int = 20,
    margin: float | None = None,
    jitter: float = 0.0,
    seed: int = 0,
) -> np.ndarray:
    """A ``grid x grid`` lattice of query points inside a margin of a ``width x height`` image.

    Returns (grid*grid, 2) float32 pixel ``(x, y)`` (module convention), row-major: point
    ``row * grid + col``. Points sit at the centres of the ``grid x grid`` cells of the image
    shrunk by ``margin`` pixels on each side (default 5% of the smaller side); ``jitter`` in
    [0, 1) moves each point uniformly by up to ``jitter / 2`` of a cell along each axis,
    drawn from ``seed``.
    """
    if grid < 1:
        raise ClipError(f"--grid must be at least 1, got {grid}")
    if grid * grid > width * height:
        raise ClipError(
            f"--grid {grid}: {grid * grid} query points, more than the {width * height} pixels "
            f"of a {width}x{height} video"
        )
    if not 0 <= jitter < 1:  # nan too
        raise ClipError(f"jitter must be in [0, 1), got {jitter}")
    margin = 0.05 * min(width, height) if margin is None else float(margin)
    if not (0 <= margin and 2 * margin < min(width, height)):  # nan too
        raise ClipError(f"--margin {margin} px leaves no room in a {width}x{height} image")
    cell_x, cell_y = (width - 2 * margin) / grid, (height - 2 * margin) / grid
    cols, rows = np.meshgrid(np.arange(grid), np.arange(grid))
    x = margin + (cols.ravel() + 0.5) * cell_x
    y = margin + (rows.ravel() + 0.5) * cell_y
    if jitter > 0:
        offsets = np.random.default_rng(seed).uniform(-0.5, 0.5, size=(grid * grid, 2)) * jitter
        x, y = x + offsets[:, 0] * cell_x, y + offsets[:, 1] * cell_y
    return np.stack([x, y], axis=1).astype(np.float32)
