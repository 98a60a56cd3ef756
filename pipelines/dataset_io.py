"""Reading LeRobot datasets — v3.0, and v2.1 as RoboCasa publishes it — as episodes.

Writing goes through lerobot's own ``LeRobotDataset`` writer (see ``write_dataset``), so what
we write is what LeRobot reads. Reading here is deliberately thin: ``info.json``, the episode
table, the frame table per episode and the ``extras/`` folder, with errors that name the file
and episode.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipelines.extras import EpisodeExtras, read_dataset_meta, read_episode_extras

VIDEO_BACKEND = "pyav"  # torchcodec needs system FFmpeg libraries; pyav is self-contained


class DatasetError(ValueError):
    """A dataset on disk is missing files or has files that cannot be read."""


@dataclass
class EpisodeRecord:
    """One episode as listed in the dataset's metadata.

    videos: ``{video_key: (path, from_timestamp_s, to_timestamp_s)}``.
    data_path: the parquet file holding this episode's frames.
    """

    index: int
    length: int
    tasks: list[str]
    data_path: Path
    videos: dict[str, tuple[Path, float, float]] = field(default_factory=dict)


def _read_parquet(path: Path, what: str) -> pa.Table:
    if not path.exists():
        raise DatasetError(f"{path}: {what}: file is missing")
    try:
        return pq.read_table(path)
    except (pa.ArrowException, OSError) as exc:
        raise DatasetError(f"{path}: {what}: cannot read parquet: {exc}") from exc


def _read_jsonl(path: Path) -> list[dict]:
    if not path.exists():
        raise DatasetError(f"{path}: file is missing")
    return [
        json.loads(line) for line in path.read_text(encoding="utf-8").splitlines() if line.strip()
    ]


class DatasetView:
    """A LeRobot dataset on disk (v3.0 or v2.1), read in place."""

    def __init__(self, root: Path | str):
        self.root = Path(root)
        info_path = self.root / "meta" / "info.json"
        if not info_path.exists():
            raise DatasetError(f"{info_path}: not a LeRobot dataset (meta/info.json is missing)")
        self.info: dict = json.loads(info_path.read_text(encoding="utf-8"))
        self.version: str = self.info.get("codebase_version", "")
        if not (self.version.startswith("v3") or self.version.startswith("v2")):
            raise DatasetError(f"{info_path}: unsupported codebase_version {self.version!r}")
        self._tables: dict[Path, tuple[pa.Table, dict[int, tuple[int, int]]]] = {}

    # --- metadata ---------------------------------------------------------------------
    @property
    def fps(self) -> int:
        return int(self.info["fps"])

    @property
    def features(self) -> dict[str, dict]:
        return self.info["features"]

    @property
    def video_keys(self) -> list[str]:
        return [k for k, v in self.features.items() if v["dtype"] == "video"]

    @property
    def extras_dir(self) -> Path:
        return self.root / "extras"

    @property
    def dataset_meta(self) -> dict:
        return read_dataset_meta(self.extras_dir)

    @cached_property
    def tasks(self) -> dict[int, str]:
        if self.version.startswith("v3"):
            table = _read_parquet(self.root / "meta" / "tasks.parquet", "tasks").to_pandas()
            if "task" not in table.columns:
                table = table.reset_index().rename(columns={"index": "task"})
            return {int(i): str(t) for i, t in zip(table["task_index"], table["task"], strict=True)}
        rows = _read_jsonl(self.root / "meta" / "tasks.jsonl")
        return {int(r["task_index"]): str(r["task"]) for r in rows}

    @cached_property
    def episodes(self) -> list[EpisodeRecord]:
        return self._episodes_v3() if self.version.startswith("v3") else self._episodes_v2()

    def episode(self, index: int) -> EpisodeRecord:
        for ep in self.episodes:
            if ep.index == index:
                return ep
        raise DatasetError(f"{self.root}: episode {index} does not exist")

    def _episodes_v3(self) -> list[EpisodeRecord]:
        files = sorted((self.root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
        if not files:
            raise DatasetError(f"{self.root / 'meta' / 'episodes'}: no episode metadata files")
        out = []
        for path in files:
            for row in _read_parquet(path, "episode metadata").to_pylist():
                data_path = self.root / self.info["data_path"].format(
                    chunk_index=row["data/chunk_index"], file_index=row["data/file_index"]
                )
                videos = {
                    key: (
                        self.root
                        / self.info["video_path"].format(
                            video_key=key,
                            chunk_index=row[f"videos/{key}/chunk_index"],
                            file_index=row[f"videos/{key}/file_index"],
                        ),
                        float(row[f"videos/{key}/from_timestamp"]),
                        float(row[f"videos/{key}/to_timestamp"]),
                    )
                    for key in self.video_keys
                }
                out.append(
                    EpisodeRecord(
                        int(row["episode_index"]),
                        int(row["length"]),
                        list(row["tasks"]),
                        data_path,
                        videos,
                    )
                )
        return sorted(out, key=lambda e: e.index)

    def _episodes_v2(self) -> list[EpisodeRecord]:
        chunks_size = int(self.info.get("chunks_size", 1000))
        out = []
        for row in _read_jsonl(self.root / "meta" / "episodes.jsonl"):
            index = int(row["episode_index"])
            chunk = index // chunks_size
            data_path = self.root / self.info["data_path"].format(
                episode_chunk=chunk, episode_index=index
            )
            length = int(row["length"])
            videos = {
                key: (
                    self.root
                    / self.info["video_path"].format(
                        episode_chunk=chunk, video_key=key, episode_index=index
                    ),
                    0.0,
                    length / self.fps,
                )
                for key in self.video_keys
            }
            out.append(EpisodeRecord(index, length, list(row.get("tasks", [])), data_path, videos))
        return sorted(out, key=lambda e: e.index)

    # --- frames -----------------------------------------------------------------------
    def _episode_rows(self, path: Path, episode_index: int) -> pa.Table:
        """The rows of one episode in a data file. Each file is read and sorted once, and
        indexed by episode, so reading every episode costs one pass, not one per episode."""
        if path not in self._tables:
            table = _read_parquet(path, f"episode {episode_index}")
            table = table.sort_by([("episode_index", "ascending"), ("frame_index", "ascending")])
            episodes = table["episode_index"].to_numpy()
            starts = (
                np.flatnonzero(np.r_[True, episodes[1:] != episodes[:-1]]) if len(episodes) else []
            )
            stops = np.r_[starts[1:], len(episodes)] if len(episodes) else []
            bounds = {
                int(episodes[a]): (int(a), int(b)) for a, b in zip(starts, stops, strict=True)
            }
            self._tables[path] = (table, bounds)
        table, bounds = self._tables[path]
        start, stop = bounds.get(episode_index, (0, 0))
        return table.slice(start, stop - start)

    def frames(self, episode_index: int, columns: Iterable[str] | None = None) -> pa.Table:
        """The episode's frame rows, ordered by ``frame_index``; errors name file and episode."""
        ep = self.episode(episode_index)
        rows = self._episode_rows(ep.data_path, episode_index)
        if rows.num_rows != ep.length:
            raise DatasetError(
                f"{ep.data_path}: episode {episode_index}: {rows.num_rows} frame rows, "
                f"metadata says {ep.length}"
            )
        return rows.select(list(columns)) if columns is not None else rows

    def column(self, episode_index: int, key: str) -> np.ndarray:
        """One feature of one episode as a (T, ...) array."""
        values = self.frames(episode_index, [key])[key]
        return np.asarray(values.to_pylist(), dtype=np.float64 if key != "task_index" else np.int64)

    def extras(self, episode_index: int) -> EpisodeExtras:
        """The saved simulator states, model and metadata of one episode."""
        return read_episode_extras(
            self.extras_dir, episode_index, self.episode(episode_index).length
        )


def open_dataset(root: Path | str) -> DatasetView:
    return DatasetView(root)


def load_lerobot(root: Path | str, **kwargs):
    """Open a v3.0 dataset with lerobot's own ``LeRobotDataset`` from disk, no network."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root)
    return LeRobotDataset(
        repo_id=f"local/{root.name}", root=root, video_backend=VIDEO_BACKEND, **kwargs
    )


def write_dataset(
    root: Path,
    *,
    fps: int,
    features: dict[str, dict],
    robot_type: str,
    episodes: Iterable[tuple[list[dict], str]],
    on_episode: Callable[[int], None] | None = None,
) -> None:
    """Write a v3.0 dataset through lerobot's writer. ``episodes`` yields ``(frames, task)``;
    each frame maps feature key to its value for that frame."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    dataset = LeRobotDataset.create(
        repo_id=f"local/{Path(root).name}",
        fps=fps,
        features=features,
        root=root,
        robot_type=robot_type,
        use_videos=True,
        video_backend=VIDEO_BACKEND,
    )
    try:
        for index, (frames, task) in enumerate(episodes):
            for frame in frames:
                dataset.add_frame({**frame, "task": task})
            dataset.save_episode()
            if on_episode:
                on_episode(index)
    finally:
        dataset.finalize()


def read_video_frames(path: Path, from_s: float, to_s: float) -> np.ndarray:
    """Decoded RGB frames (T, H, W, 3) uint8 of ``path`` with ``from_s <= pts < to_s``
    (seconds), as an episode's slice of a LeRobot video file."""
    import av

    frames = []
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        container.seek(max(int(from_s / stream.time_base) - 1, 0), stream=stream, backward=True)
        for frame in container.decode(stream):
            t = float(frame.pts * stream.time_base)
            if t < from_s - 1e-4:
                continue
            if t >= to_s - 1e-4:
                break
            frames.append(frame.to_ndarray(format="rgb24"))
    if not frames:
        raise DatasetError(f"{path}: no video frames between {from_s:.3f} s and {to_s:.3f} s")
    return np.stack(frames)
