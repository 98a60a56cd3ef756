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
import pyarrow.compute as pc
import pyarrow.parquet as pq

from demoforge.cache import BoundedCache
from demoforge.errors import DemoforgeError, VideoDecodeError
from demoforge.extractors.state_layout import ElementNames, element_names
from demoforge.pipelines.machinery.extras import (
    EpisodeExtras,
    read_dataset_meta,
    read_episode_extras,
)

VIDEO_BACKEND = "pyav"  # torchcodec needs system FFmpeg libraries; pyav is self-contained
INFO_PATH = Path("meta") / "info.json"
STATS_PATH = Path("meta") / "stats.json"
TASKS_PATH = Path("meta") / "tasks.parquet"
EPISODES_DIR = Path("meta") / "episodes"
DATA_DIR = Path("data")
EPISODE_STATS_PREFIX = "stats/"
VIDEOS_DIR = Path("videos")
AUGMENT_EPISODES_PATH = Path("meta") / "augment_episodes.parquet"  # per-episode facts of augment
MODALITY_PATH = Path("meta") / "modality.json"  # GR00T's layout of state/action (RoboCasa)
SOURCE_STATS_PATH = Path("meta") / "source_stats.json"  # the input's stats.json, kept verbatim
# per-episode stats of E episodes, column-wise: {feature: {stat: (E, L)}}, row e episode e's
# stat flattened, floats as float64 and integers as int64 (as the episode table stores them)
EpisodeStats = dict[str, dict[str, np.ndarray]]
# meta/ entries that demoforge reads and rewrites itself; any other entry of an input's meta/
# (RoboCasa's modality.json and embodiment.json) is copied to an output unchanged
KNOWN_META_ENTRIES = frozenset(
    {
        "info.json",
        "stats.json",
        "tasks.parquet",
        "tasks.jsonl",
        "episodes",
        "episodes.jsonl",
        "episodes_stats.jsonl",
        "demoforge.json",
        "augment_episodes.parquet",
        "source_stats.json",
    }
)


class DatasetError(DemoforgeError, ValueError):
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


def read_parquet_file(path: Path, columns: list[str] | None = None) -> pa.Table:
    """One parquet file's table (``columns`` of it): ``pq.read_table`` without its dataset
    discovery, which costs more than reading a small metadata file."""
    return pq.ParquetFile(path).read(columns=columns)


def _read_parquet(path: Path, what: str, columns: list[str] | None = None) -> pa.Table:
    if not path.exists():
        raise DatasetError(f"{path}: {what}: file is missing")
    try:
        return read_parquet_file(path, columns)
    except (pa.ArrowException, OSError) as exc:
        raise DatasetError(f"{path}: {what}: cannot read parquet: {exc}") from exc


def read_jsonl(path: Path) -> list[dict]:
    if not path.exists():
        raise DatasetError(f"{path}: file is missing")
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
        return [json.loads(line) for line in lines if line.strip()]
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{path}: invalid JSON: {exc}") from exc


class DatasetView:
    """A LeRobot dataset on disk (v3.0 or v2.1), read in place."""

    def __init__(self, root: Path | str):
        self.root = Path(root)
        info_path = self.root / INFO_PATH
        self.info: dict = read_info(self.root)
        self.version: str = self.info.get("codebase_version", "")
        if not (self.version.startswith("v3") or self.version.startswith("v2")):
            raise DatasetError(f"{info_path}: unsupported codebase_version {self.version!r}")
        if not isinstance(self.info.get("features"), dict):
            raise DatasetError(f"{info_path}: no 'features' mapping: not a LeRobot info.json")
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
    def modality(self) -> dict:
        """``meta/modality.json`` (GR00T's state/action layout), or {} when absent."""
        path = self.root / MODALITY_PATH
        if not path.exists():
            return {}
        try:
            modality = json.loads(path.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise DatasetError(f"{path}: invalid JSON: {exc}") from exc
        return modality if isinstance(modality, dict) else {}

    def feature_names(self, key: str) -> ElementNames | None:
        """Element names of the 1-d vector feature ``key`` (info.json's, else the known
        layout's, else generic; see ``extractors.state_layout.element_names``); None for
        scalars, videos and strings."""
        spec = self.features.get(key) or {}
        shape = list(spec.get("shape") or [])
        if spec.get("dtype") in ("video", "image", "string") or len(shape) != 1 or shape[0] < 2:
            return None
        return element_names(
            key, int(shape[0]), spec.get("names"), self.info.get("robot_type"), self.modality
        )

    def names(self, key: str) -> list[str]:
        """The element names of feature ``key``: ``feature_names`` for vectors, else
        ``<key>_0 ..`` for its width (a scalar: ``[<key>_0]``)."""
        resolved = self.feature_names(key)
        if resolved is not None:
            return resolved.names
        shape = list(self.features[key].get("shape") or [1])
        return [f"{key}_{i}" for i in range(int(shape[0]))]

    @cached_property
    def tasks(self) -> dict[int, str]:
        if self.version.startswith("v3"):
            return read_tasks(self.root)
        rows = read_jsonl(self.root / "meta" / "tasks.jsonl")
        return {int(r["task_index"]): str(r["task"]) for r in rows}

    @cached_property
    def episodes(self) -> list[EpisodeRecord]:
        return self._episodes_v3() if self.version.startswith("v3") else self._episodes_v2()

    @cached_property
    def _episodes_by_index(self) -> dict[int, EpisodeRecord]:
        return {ep.index: ep for ep in self.episodes}

    def episode(self, index: int) -> EpisodeRecord:
        try:
            return self._episodes_by_index[index]
        except KeyError:
            raise DatasetError(f"{self.root}: episode {index} does not exist") from None

    def _episodes_v3(self) -> list[EpisodeRecord]:
        files = episode_meta_files(self.root)
        if not files:
            raise DatasetError(f"{self.root / 'meta' / 'episodes'}: no episode metadata files")
        # only the columns listed here: the per-episode stats are most of the table
        columns = ["episode_index", "length", "tasks", "data/chunk_index", "data/file_index"]
        for key in self.video_keys:
            columns += [f"videos/{key}/{n}" for n in ("chunk_index", "file_index")]
            columns += [f"videos/{key}/{n}" for n in ("from_timestamp", "to_timestamp")]
        out = []
        for path in files:
            for row in _read_parquet(path, "episode metadata", columns).to_pylist():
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
        for row in read_jsonl(self.root / "meta" / "episodes.jsonl"):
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

    def episodes_frames(self, episodes: Iterable[int]) -> dict[int, pa.Table]:
        """The frame rows of several episodes, each ordered by ``frame_index``, reading only
        their row groups (nothing is cached: memory follows the episodes asked for)."""
        wanted = sorted(set(episodes))
        by_file: dict[Path, list[int]] = {}
        for index in wanted:
            by_file.setdefault(self.episode(index).data_path, []).append(index)
        out: dict[int, pa.Table] = {}
        for path, indices in by_file.items():
            if not path.exists():
                raise DatasetError(f"{path}: episodes {indices}: data file is missing")
            try:
                table = read_row_groups_of(path, indices)
            except (pa.ArrowException, OSError) as exc:
                raise DatasetError(
                    f"{path}: episodes {indices}: cannot read parquet: {exc}"
                ) from exc
            table = _by_episode_and_frame(table)
            episode_column = table["episode_index"].to_numpy()
            for index in indices:
                start, stop = np.searchsorted(episode_column, [index, index + 1])
                rows = table.slice(start, stop - start)
                expected = self.episode(index).length
                if rows.num_rows != expected:
                    raise DatasetError(
                        f"{path}: episode {index}: {rows.num_rows} frame rows, metadata says {expected}"
                    )
                out[index] = rows
        return out

    def episodes_stats(
        self, episodes: Iterable[int], features: Iterable[str] | None = None
    ) -> EpisodeStats:
        """lerobot's per-episode stats of ``episodes`` (of ``features``; None: all) from the
        ``stats/FEATURE/STAT`` columns of a v3.0 episode table, as ``EpisodeStats`` with rows
        in episode order; a feature is left out unless every one of these episodes has every
        stat of it, and all of them are left out for v2.1. Only those columns are read."""
        if not self.version.startswith("v3"):
            return {}
        wanted = np.array(sorted(set(episodes)), np.int64)
        keep = None if features is None else {f"{EPISODE_STATS_PREFIX}{f}/" for f in features}
        tables = []
        for path in episode_meta_files(self.root):
            file = parquet_file(path)
            columns = [
                c
                for c in file.schema_arrow.names
                if c == "episode_index"
                or (c.startswith(EPISODE_STATS_PREFIX) and (keep is None or _stat_of(c, keep)))
            ]
            rows = file.read(columns=columns)
            tables.append(rows.filter(pc.is_in(rows["episode_index"], pa.array(wanted))))
        table = pa.concat_tables(tables, promote_options="permissive")
        table = table.sort_by("episode_index")
        if not np.array_equal(table["episode_index"].to_numpy(), wanted):
            return {}
        return stats_from_episode_columns(table)

    def column(self, episode_index: int, key: str) -> np.ndarray:
        """One feature of one episode as a (T, ...) array."""
        values = self.frames(episode_index, [key])[key]
        return np.asarray(values.to_pylist(), dtype=np.float64 if key != "task_index" else np.int64)

    def extras(self, episode_index: int) -> EpisodeExtras:
        """The saved simulator states, model and metadata of one episode."""
        return read_episode_extras(
            self.extras_dir, episode_index, self.episode(episode_index).length
        )


def data_files(root: Path) -> list[Path]:
    """The v3.0 data parquet files of a dataset, in chunk/file order."""
    return sorted((Path(root) / DATA_DIR).glob("chunk-*/file-*.parquet"))


def episode_meta_files(root: Path) -> list[Path]:
    """The v3.0 episode metadata parquet files of a dataset, in chunk/file order."""
    return sorted((Path(root) / EPISODES_DIR).glob("chunk-*/file-*.parquet"))


def read_tasks(root: Path) -> dict[int, str]:
    """``{task_index: task}`` of a v3.0 dataset's ``meta/tasks.parquet`` (lerobot writes the
    task string as the pandas index)."""
    arrow = _read_parquet(Path(root) / TASKS_PATH, "tasks")
    if {"task", "task_index"} <= set(arrow.column_names):  # as lerobot writes it: no pandas
        tasks = zip(arrow["task_index"].to_pylist(), arrow["task"].to_pylist(), strict=True)
        return {int(i): str(t) for i, t in tasks}
    table = arrow.to_pandas()
    if "task" not in table.columns:
        table = table.reset_index().rename(columns={"index": "task"})
    return {int(i): str(t) for i, t in zip(table["task_index"], table["task"], strict=True)}


def read_info(root: Path) -> dict:
    """``meta/info.json`` as a dict; errors name the file."""
    path = Path(root) / INFO_PATH
    if not path.exists():
        raise DatasetError(f"{path}: not a LeRobot dataset (meta/info.json is missing)")
    try:
        info = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{path}: invalid JSON: {exc}") from exc
    if not isinstance(info, dict):
        raise DatasetError(f"{path}: not a JSON object: not a LeRobot info.json")
    return info


def write_info(root: Path, info: dict) -> None:
    (Path(root) / INFO_PATH).parent.mkdir(parents=True, exist_ok=True)
    (Path(root) / INFO_PATH).write_text(json.dumps(info, indent=4), encoding="utf-8")


def read_stats(root: Path) -> dict:
    path = Path(root) / STATS_PATH
    return json.loads(path.read_text(encoding="utf-8")) if path.exists() else {}


def fingerprint_dataset(view: DatasetView) -> str:
    """The identity of a dataset: a hash of its metadata (info.json, tasks, episode table),
    not of its frames. What a resume must find unchanged; frames and extras are checked per
    shard by ``files_digest``."""
    import hashlib

    digest = hashlib.sha256(json.dumps(view.info, sort_keys=True).encode())
    meta = view.root / "meta"
    for path in sorted(meta.rglob("*")):
        if (
            path.is_file()
            and path.suffix in (".parquet", ".jsonl")
            and path != view.root / AUGMENT_EPISODES_PATH
        ):
            digest.update(str(path.relative_to(view.root)).encode())
            digest.update(path.read_bytes())
    return f"{view.root.name}@sha256:{digest.hexdigest()[:16]}"


def dataset_fingerprint(root: Path) -> str:
    """A content hash of a dataset's metadata and data files (not its videos), for provenance:
    what exactly a step read."""
    import hashlib

    digest = hashlib.sha256()
    root = Path(root)
    files = sorted(
        list((root / "meta").rglob("*.json*")) + list((root / DATA_DIR).rglob("*.parquet"))
    )
    for path in files:
        if path.name == "demoforge.json":
            continue
        digest.update(str(path.relative_to(root)).encode())
        digest.update(path.read_bytes())
    return f"{root.name}@sha256:{digest.hexdigest()[:16]}"


def files_digest(paths: Iterable[Path]) -> str:
    """A hash of the names, sizes and modification times of ``paths`` (files or folders)."""
    import hashlib

    digest = hashlib.sha256()
    for path in sorted({Path(p) for p in paths}):
        files = sorted(path.rglob("*")) if path.is_dir() else [path]
        for f in files:
            if f.is_file():
                st = f.stat()
                digest.update(f"{f}:{st.st_size}:{st.st_mtime_ns}".encode())
            elif not f.exists():
                digest.update(f"{f}:missing".encode())
    return digest.hexdigest()[:16]


_FOOTERS: BoundedCache[tuple, pq.FileMetaData] = BoundedCache(8)


def parquet_file(path: Path, key: tuple | None = None) -> pq.ParquetFile:
    """``pq.ParquetFile(path)`` with its footer parsed once per process while the file keeps
    its size and mtime (``key``: its ``_file_key``, when the caller has it): a lerobot data
    file's footer describes one row group per episode (1.7 MB for 1,616 episodes), and every
    shard of a run opens the same files."""
    key = key or _file_key(path)
    return pq.ParquetFile(path, metadata=_FOOTERS.get(key, lambda: pq.read_metadata(path)))


def _file_key(path: Path) -> tuple:
    """A file's identity while it keeps its size and mtime."""
    status = Path(path).stat()
    return str(Path(path).resolve()), status.st_size, status.st_mtime_ns


def _by_episode_and_frame(table: pa.Table) -> pa.Table:
    """``table`` ordered by (episode_index, frame_index), rows that tie in their file's order
    (a stable sort; none when already so ordered, as lerobot writes them)."""
    episode, frame = (table[c].to_numpy() for c in ("episode_index", "frame_index"))
    step_episode, step_frame = np.diff(episode), np.diff(frame)
    if ((step_episode > 0) | ((step_episode == 0) & (step_frame >= 0))).all():
        return table
    return table.sort_by([("episode_index", "ascending"), ("frame_index", "ascending")])


def read_row_groups_of(path: Path, episodes: list[int]) -> pa.Table:
    """The row groups of the parquet file at ``path`` that may hold rows of ``episodes``,
    judged by each group's ``episode_index`` min/max statistics (a group without them is
    read). A superset of those episodes' rows: callers select by ``episode_index``. A
    dataset filter would do the same, at several times the cost per call."""
    key = _file_key(path)
    file = parquet_file(path, key)
    low, high = _episode_ranges(file.metadata, key, path, episodes)
    wanted = np.sort(np.asarray(episodes, dtype=np.int64))
    first = np.searchsorted(wanted, low, side="left")
    inside = first < len(wanted)
    inside[inside] = wanted[first[inside]] <= high[inside]
    return file.read_row_groups(np.flatnonzero(inside).tolist())


_RANGES: BoundedCache[tuple, np.ndarray | None] = BoundedCache(8)  # as _FOOTERS, by file


def _episode_ranges(
    meta: pq.FileMetaData, key: tuple, path: Path, episodes: list[int]
) -> tuple[np.ndarray, np.ndarray]:
    """(G,) int64 min and max ``episode_index`` of each row group of the footer ``meta`` of
    the file at ``path`` (a group without statistics spans every episode), read once per file
    (``key``: its ``_file_key``): a 100 MB lerobot data file has thousands of row groups, and
    every shard asks."""

    def ranges() -> np.ndarray | None:
        leaf = next(
            (i for i in range(meta.num_columns) if meta.schema.column(i).path == "episode_index"),
            None,
        )
        if leaf is None:
            return None
        everything = [np.iinfo(np.int64).min, np.iinfo(np.int64).max]
        bounds = np.tile(np.array(everything, np.int64), (meta.num_row_groups, 1))
        for g in range(meta.num_row_groups):
            stats = meta.row_group(g).column(leaf).statistics
            if stats is not None and stats.has_min_max:
                bounds[g] = stats.min, stats.max
        return bounds

    bounds = _RANGES.get(key, ranges)
    if bounds is None:
        raise DatasetError(f"{path}: episodes {episodes}: no episode_index column")
    return bounds[:, 0], bounds[:, 1]


def _stat_of(column: str, prefixes: set[str]) -> bool:
    """Whether ``stats/FEATURE/STAT`` is a stat of one of the features ``prefixes`` name
    (``stats/FEATURE/``)."""
    return column[: column.rindex("/") + 1] in prefixes


def stats_from_episode_rows(episodes: pa.Table) -> list[dict[str, dict[str, np.ndarray]]]:
    """Per-episode ``{feature: {stat: array}}`` from the ``stats/FEATURE/STAT`` columns of an
    episode metadata table, one per row, as lerobot's ``aggregate_stats`` takes them."""
    columns = [c for c in episodes.column_names if c.startswith(EPISODE_STATS_PREFIX)]
    values = {c: _row_arrays(episodes[c]) for c in columns}
    out = []
    for i in range(episodes.num_rows):
        stats: dict[str, dict[str, np.ndarray]] = {}
        for column in columns:
            if values[column][i] is None:
                continue
            feature, _, stat = column.removeprefix(EPISODE_STATS_PREFIX).rpartition("/")
            stats.setdefault(feature, {})[stat] = np.asarray(values[column][i])
        out.append(stats)
    return out


def stats_from_episode_columns(episodes: pa.Table) -> EpisodeStats:
    """``EpisodeStats`` of the rows of an episode metadata table, from its
    ``stats/FEATURE/STAT`` columns: the features whose every stat is a number list of one
    length in every row (others are left out: ``stats_from_episode_rows`` reads those)."""
    out: EpisodeStats = {}
    dropped = set()
    for column in episodes.column_names:
        if not column.startswith(EPISODE_STATS_PREFIX):
            continue
        feature, _, stat = column.removeprefix(EPISODE_STATS_PREFIX).rpartition("/")
        values = list_values(episodes[column])
        if values is None:
            dropped.add(feature)
        else:
            out.setdefault(feature, {})[stat] = values
    return {k: v for k, v in out.items() if k not in dropped}


def _row_arrays(column: pa.ChunkedArray) -> list:
    """A list column's rows as arrays (what ``np.asarray`` makes of each row's Python list),
    None for a null row."""
    values = list_values(column)
    return list(values) if values is not None else column.to_pylist()


def column_values(column: pa.ChunkedArray | pa.Array) -> np.ndarray:
    """A data column as (T, d) (lists, as ``np.asarray(column.to_pylist())`` gives them) or
    (T, 1) (scalars)."""
    array = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    if not (pa.types.is_fixed_size_list(array.type) or pa.types.is_list(array.type)):
        return array.to_numpy(zero_copy_only=False).reshape(-1, 1)
    values = list_values(array)
    return values if values is not None else np.asarray(array.to_pylist())


def list_values(column: pa.ChunkedArray | pa.Array) -> np.ndarray | None:
    """A list column as (N, L), with the dtype ``np.asarray(column.to_pylist())`` would give
    (float64, int64 or bool), in one conversion; None when a row is null, the rows' lengths
    differ or the values are not numbers."""
    array = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    listed = pa.types.is_list(array.type) or pa.types.is_fixed_size_list(array.type)
    if not listed or array.null_count or not len(array):
        return None
    lengths = pc.list_value_length(array)
    if pc.min(lengths).as_py() != pc.max(lengths).as_py():
        return None
    values = pc.list_flatten(array).to_numpy(zero_copy_only=False)
    if values.dtype.kind not in _PYTHON_DTYPES:
        return None
    return _as_python(values).reshape(len(array), -1)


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
    encoder_threads: int | None = None,
) -> None:
    """Write a v3.0 dataset through lerobot's writer. ``episodes`` yields ``(frames, task)``;
    each frame maps feature key to its value for that frame. ``encoder_threads``: the video
    encoder's threads (None: the codec decides)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    dataset = LeRobotDataset.create(
        repo_id=f"local/{Path(root).name}",
        fps=fps,
        features=features,
        root=root,
        robot_type=robot_type,
        use_videos=True,
        video_backend=VIDEO_BACKEND,
        encoder_threads=encoder_threads,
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


def v3_info(view: DatasetView) -> dict:
    """The dataset's info.json in v3.0 form (v2.1 converted as lerobot's converter does)."""
    info = json.loads(json.dumps(view.info))
    if view.version.startswith("v3"):
        return info
    from lerobot.datasets.utils import (
        DEFAULT_DATA_FILE_SIZE_IN_MB,
        DEFAULT_DATA_PATH,
        DEFAULT_VIDEO_FILE_SIZE_IN_MB,
        DEFAULT_VIDEO_PATH,
    )

    info["codebase_version"] = "v3.0"
    info.pop("total_chunks", None)
    info.pop("total_videos", None)
    info["data_files_size_in_mb"] = DEFAULT_DATA_FILE_SIZE_IN_MB
    info["video_files_size_in_mb"] = DEFAULT_VIDEO_FILE_SIZE_IN_MB
    info["data_path"] = DEFAULT_DATA_PATH
    info["video_path"] = DEFAULT_VIDEO_PATH if info.get("video_path") else None
    info["fps"] = int(info["fps"])
    for spec in info["features"].values():
        if spec["dtype"] != "video":
            spec["fps"] = info["fps"]
    return info


def write_table_by_episode(table: pa.Table, path: Path) -> None:
    """Write ``table`` (a contiguous ``episode_index`` column) with one parquet row group per
    episode, snappy and dictionary-encoded: what lerobot's
    ``io_utils.write_table_one_row_group_per_episode`` writes, without importing lerobot, and
    with a CRC-32 in each page header, which ``card --check`` verifies."""
    episode_index = table.column("episode_index").to_numpy(zero_copy_only=False)
    starts = np.concatenate(([0], np.nonzero(np.diff(episode_index))[0] + 1))
    stops = np.append(starts[1:], len(episode_index))
    with pq.ParquetWriter(
        str(path),
        table.schema,
        compression="snappy",
        use_dictionary=True,
        write_page_checksum=True,
    ) as w:
        for start, stop in zip(starts, stops, strict=True):
            w.write_table(table.slice(start, stop - start))


def stored_columns(stats: dict[str, dict[str, np.ndarray]]) -> EpisodeStats:
    """``{KEY: {STAT: (E, ...)}}`` (``compute_episodes_stats``) as the episode table stores
    it: ``EpisodeStats``, each row flattened and through Python numbers (float32 values as
    float64), as ``stats_from_episode_rows`` reads it back."""
    return {
        key: {stat: _as_python(value).reshape(len(value), -1) for stat, value in v.items()}
        for key, v in stats.items()
    }


def stats_columns(per_episode: list[dict]) -> EpisodeStats:
    """``EpisodeStats`` of per-episode ``{KEY: {STAT: array}}`` (every episode with the first
    one's keys and stats): the rows stacked, then ``stored_columns``."""
    first = per_episode[0]
    return stored_columns(
        {k: {s: np.stack([e[k][s] for e in per_episode]) for s in v} for k, v in first.items()}
    )


_PYTHON_DTYPES = {"f": np.float64, "i": np.int64, "u": np.int64, "b": np.bool_}


def _as_python(value: np.ndarray) -> np.ndarray:
    """``np.asarray(np.asarray(value).reshape(-1).tolist())`` without the Python numbers:
    floats become float64, integers int64 (exact conversions)."""
    value = np.asarray(value).reshape(-1)
    return value.astype(_PYTHON_DTYPES.get(value.dtype.kind, value.dtype))


def _episodes_table(
    first: tuple[int, int], episodes: list[dict], episode_stats: EpisodeStats
) -> pa.Table:
    """A shard's meta/episodes rows (see ``write_frames_dataset``), as
    ``pa.Table.from_pylist`` makes them of one dict per episode (its stats flattened to
    ``stats/KEY/STAT`` lists, as lerobot's ``flatten_dict`` names them), built column-wise."""
    lengths = np.array([e["length"] for e in episodes], dtype=np.int64)
    starts = first[1] + np.concatenate(([0], np.cumsum(lengths)[:-1])).astype(np.int64)
    zeros = np.zeros(len(episodes), np.int64)
    columns: dict[str, pa.Array | np.ndarray] = {
        "episode_index": first[0] + np.arange(len(episodes), dtype=np.int64),
        "tasks": pa.array([e["tasks"] for e in episodes]),
        "length": lengths,
        "data/chunk_index": zeros,
        "data/file_index": zeros,
        "dataset_from_index": starts,
        "dataset_to_index": starts + lengths,
    }
    for key, stats in episode_stats.items():
        for stat, values in stats.items():
            offsets = np.arange(len(values) + 1, dtype=np.int32) * values.shape[1]
            flat = pa.array(values.reshape(-1))
            columns[f"stats/{key}/{stat}"] = pa.ListArray.from_arrays(pa.array(offsets), flat)
    columns.update({"meta/episodes/chunk_index": zeros, "meta/episodes/file_index": zeros})
    return pa.table({k: v if isinstance(v, pa.Array) else pa.array(v) for k, v in columns.items()})


def write_frames_dataset(
    root: Path,
    info: dict,
    tasks: dict[int, str],
    frames: pa.Table,
    episodes: list[dict],
    episode_stats: list[dict],
    first: tuple[int, int] = (0, 0),
) -> None:
    """A small v3.0 dataset without videos (a shard), laid out as lerobot's writers lay it
    out, without importing lerobot (a shard worker's start-up; see
    ``pipelines.machinery.lerobot_stats``).

    info: v3.0 info.json whose features match ``frames``' columns (no video features).
    frames: every frame row, ``episode_index`` E..E+len(episodes)-1 and ``index`` F..F+N-1,
        where ``first`` = (E, F): a shard numbered where it goes in a merged output.
    episodes: per episode ``{"tasks": [str], "length": int}``, in order.
    episode_stats: ``EpisodeStats`` of the episodes (``stored_columns`` of
        ``compute_episodes_stats``, or ``stats_columns`` of per-episode stats).

    meta/stats.json aggregates the episode stats as the episode table stores them: what a
    merge would compute from the shard's episode rows.
    """
    import pandas as pd

    from demoforge.pipelines.machinery.lerobot_stats import aggregate_stats_columns

    root = Path(root)
    data_path = root / "data" / "chunk-000" / "file-000.parquet"
    data_path.parent.mkdir(parents=True, exist_ok=True)
    write_table_by_episode(frames, data_path)
    info = {**info, "total_episodes": len(episodes), "total_frames": frames.num_rows}
    info.update(total_tasks=len(tasks), splits={"train": f"0:{len(episodes)}"})
    write_info(root, info)
    tasks_frame = pd.DataFrame(
        {"task_index": list(tasks)}, index=pd.Index(list(tasks.values()), name="task")
    )
    tasks_frame.to_parquet(root / TASKS_PATH)
    meta_path = root / EPISODES_DIR / "chunk-000" / "file-000.parquet"
    meta_path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(_episodes_table(first, episodes, episode_stats), meta_path)
    write_stats(root, aggregate_stats_columns(episode_stats))


def write_stats(root: Path, stats: dict) -> None:
    """``meta/stats.json`` of ``{KEY: {STAT: array}}``, as lerobot's ``write_stats`` writes it,
    keys sorted (lerobot's ``aggregate_stats`` orders them as a set does, differently in every
    process), so that the same stats give the same file."""
    serial = {k: {s: np.asarray(v).tolist() for s, v in vs.items()} for k, vs in stats.items()}
    path = Path(root) / STATS_PATH
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(serial, indent=4, ensure_ascii=False, sort_keys=True))


def read_video_frames(
    path: Path, from_s: float, to_s: float, episode: int | None = None
) -> np.ndarray:
    """Decoded RGB frames (T, H, W, 3) uint8 of ``path`` with ``from_s <= pts < to_s``
    (seconds), as an episode's slice of a LeRobot video file. A file that does not decode is a
    ``VideoDecodeError`` naming the file, the ``episode`` and the frame (in the episode)."""
    import av

    frames: list[np.ndarray] = []
    try:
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
    except (av.FFmpegError, IndexError) as exc:
        raise VideoDecodeError(
            f"cannot decode the video ({_av_reason(exc)})",
            file=path,
            episode=episode,
            frame=len(frames),
        ) from exc
    if not frames:
        raise DatasetError(f"{path}: no video frames between {from_s:.3f} s and {to_s:.3f} s")
    return np.stack(frames)


def _av_reason(exc: BaseException) -> str:
    """PyAV's message without the FFmpeg call it came from: ``Invalid data found when
    processing input``."""
    if isinstance(exc, IndexError):
        return "no video stream"
    return getattr(exc, "strerror", None) or str(exc)
