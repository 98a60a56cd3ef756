"""A feature source from a ``demoforge track`` output: per frame, the tracked position and
visibility of every query point of the clip that covers the frame, for ``track --as-features``.

Pixel coordinates (x, y) with (0, 0) the top-left corner of the top-left pixel, at the video's
resolution. Where clips overlap a frame takes the latest-starting clip covering it; a frame in
no clip has positions -1 and visibility 0.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.dataset as pads
import pyarrow.parquet as pq

from demoforge.data_cards.card import FeatureDoc
from demoforge.pipelines.machinery.dataset_io import DatasetError, DatasetView
from demoforge.pipelines.sources.base import CardSection, EpisodeColumns, FeatureColumn

OUTSIDE = -1.0  # position of a point in a frame that no clip covers


@dataclass
class TrackFeatureSource:
    tracks: Path  # a ``demoforge track`` output folder
    camera: str
    backend: str
    name: str = "tracks"
    needs_extras: bool = False

    @property
    def state_keys(self) -> tuple[str, ...]:
        return ()

    def parameters(self) -> dict:
        return {"tracks": str(self.tracks), "camera": self.camera, "backend": self.backend}

    def episode(self, view: DatasetView, episode: int, frames: pa.Table) -> EpisodeColumns:
        """(T, 2N) positions and (T, N) visibility of the clips of ``episode``."""
        clips = self._camera_clips.get(episode, [])
        rows = self._rows([c["clip_id"] for c in clips])
        n = int(pc.max(rows["point_id"]).as_py()) + 1 if rows.num_rows else 0
        if not clips or n == 0:
            raise DatasetError(f"{self.tracks}: no {self.backend} tracks of episode {episode}")
        positions = np.full((len(frames), n, 2), OUTSIDE, np.float32)
        visible = np.zeros((len(frames), n), np.float32)
        for clip in clips:  # later clips overwrite the overlap
            part = rows.filter(pc.equal(rows["clip_id"], clip["clip_id"]))
            t = part["frame"].to_numpy() + clip["start_frame"]
            p = part["point_id"].to_numpy()
            positions[t, p, 0], positions[t, p, 1] = part["x"].to_numpy(), part["y"].to_numpy()
            visible[t, p] = part["visible"].to_numpy(zero_copy_only=False)
        names = [f"point_{i:03d}_{axis}" for i in range(n) for axis in ("x", "y")]
        doc = FeatureDoc(
            "px, (0, 0) top-left corner of the top-left pixel", f"{self.backend} tracks"
        )
        shown = FeatureDoc(
            "1 visible, 0 occluded or outside any clip", f"{self.backend} visibility"
        )
        key = f"observation.tracks.{self.camera}"
        return EpisodeColumns(
            {
                key: FeatureColumn(positions.reshape(len(frames), -1), names, doc),
                f"observation.tracks_visible.{self.camera}": FeatureColumn(
                    visible, [f"point_{i:03d}" for i in range(n)], shown
                ),
            },
            {"clips": len(clips), "points": n},
        )

    @cached_property
    def _camera_clips(self) -> dict[int, list[dict]]:
        """``{episode: its clips of the camera by start frame}`` from clips.parquet (read once
        per source: a source serves every episode of a shard)."""
        clips: dict[int, list[dict]] = {}
        for clip in pq.read_table(Path(self.tracks) / "clips.parquet").to_pylist():
            if clip["camera"] == self.camera:
                clips.setdefault(clip["episode"], []).append(clip)
        return {e: sorted(c, key=lambda c: c["start_frame"]) for e, c in clips.items()}

    def _rows(self, clip_ids: list[str]) -> pa.Table:
        dataset = pads.dataset(str(Path(self.tracks) / "tracks"), format="parquet")
        wanted = pc.field("clip_id").isin(clip_ids) & (pc.field("backend") == self.backend)
        return dataset.to_table(
            columns=["clip_id", "point_id", "frame", "x", "y", "visible"], filter=wanted
        )

    def check(self, records: list[dict]) -> None:
        points = {r["points"] for r in records}
        if len(points) > 1:
            raise DatasetError(
                f"{self.tracks}: episodes have different point counts {sorted(points)}"
            )

    def card(self, records: list[dict]) -> CardSection:
        return CardSection(
            description=f"per-frame point tracks ({self.backend}) of camera {self.camera} from {self.tracks}",
            conventions=[
                "Track positions are pixel (x, y), (0, 0) the top-left corner of the top-left pixel; "
                "a frame covered by several clips takes the latest-starting one; frames in no clip "
                "hold -1 and visibility 0."
            ],
            summary={"tracked clips": str(sum(r["clips"] for r in records))},
            figures={"episodes": len(records), "clips": sum(r["clips"] for r in records)},
        )
