"""Merging shard datasets into one LeRobot v3.0 dataset with lerobot's own aggregation, and
putting back what shards do not carry: the source's videos (unchanged) and ``extras/``."""

from __future__ import annotations

import functools
import json
import os
import shutil
from pathlib import Path
from stat import S_ISREG

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from demoforge.pipelines.machinery.dataset_io import (
    EPISODES_DIR,
    KNOWN_META_ENTRIES,
    SOURCE_STATS_PATH,
    STATS_PATH,
    TASKS_PATH,
    VIDEOS_DIR,
    DatasetError,
    DatasetView,
    data_files,
    episode_meta_files,
    read_info,
    read_jsonl,
    read_parquet_file,
    read_stats,
    read_tasks,
    stats_from_episode_rows,
    v3_info,
    write_info,
    write_stats,
    write_table_by_episode,
)
from demoforge.pipelines.machinery.extras import episode_dir, renumber_episode_meta


def merge_frame_shards(shard_roots: list[Path], out: Path, shard_stats: bool = False) -> None:
    """Merge the v3.0 shard datasets at ``shard_roots`` (in order) into ``out``: a
    ``FrameShardMerger`` fed every shard, then finished."""
    merger = FrameShardMerger(Path(out), shard_stats)
    for root in shard_roots:
        merger.add(Path(root))
    merger.finish()


class FrameShardMerger:
    """Merges v3.0 shard datasets into ``out`` one at a time, in plan order, as each is ready
    (the driver streams shards in while later ones still run), the way lerobot's
    ``aggregate_datasets(..., concatenate_data=False, concatenate_videos=False)`` merges:
    episodes, frame indices and tasks renumbered in shard order (tasks in order of first
    appearance), each shard's data files rewritten beyond the index columns only and video
    files moved into place, per-episode metadata offset, stats combined with lerobot's
    ``aggregate_stats``: per shard from its per-episode stats when it is added, then over the
    shards in ``finish`` (exact: counts, weighted means, parallel variance and count-weighted
    quantiles all compose), so memory follows the shard size.

    Done here with pyarrow rather than by ``aggregate_datasets`` itself, which loads every
    shard's metadata through HF ``datasets`` (about 1.5 s per shard, measured): with 64
    shards that is most of a 100k-frame run.

    ``shard_stats``: the shards' meta/stats.json aggregate their episode rows as stored
    (``write_frames_dataset`` writes them so), so a shard merged in place, whose rows keep
    their numbers, brings its stats.json instead of being aggregated again."""

    def __init__(self, out: Path, shard_stats: bool = False) -> None:
        self.out = Path(out)
        self.use_shard_stats = shard_stats
        self.info: dict | None = None
        self.tasks: list[str] = []
        self.episodes_tables: list[pa.Table] = []
        self.shard_stats: list[dict] = []
        self.state = {"episodes": 0, "frames": 0, "data_file": 0, "video_file": {}}

    def add(self, root: Path) -> None:
        """Merge the shard dataset at ``root`` after those added before it."""
        from demoforge.pipelines.machinery.lerobot_stats import aggregate_stats

        info, state = read_info(root), self.state
        self.info = self.info or info
        own_tasks = [t for _, t in sorted(read_tasks(root).items())]
        self.tasks += [t for t in dict.fromkeys(own_tasks) if t not in self.tasks]
        task_map = _task_map(own_tasks, self.tasks)
        meta = pa.concat_tables([read_parquet_file(p) for p in episode_meta_files(root)])
        shift = _shift(meta, state)
        in_place = shift == (0, 0) and np.array_equal(task_map, np.arange(len(task_map)))
        data_map = {}
        for path in data_files(root):
            chunk, file = divmod(state["data_file"], info.get("chunks_size", 1000))
            target = self.out / info["data_path"].format(chunk_index=chunk, file_index=file)
            target.parent.mkdir(parents=True, exist_ok=True)
            if in_place:
                _link_numbered(path, target, meta)
            else:
                write_table_by_episode(
                    _offset_columns(pq.read_table(path), shift, task_map), target
                )
            data_map[_chunk_file(path)] = (chunk, file)
            state["data_file"] += 1
        video_map = _move_videos(root, info, self.out, state)
        if in_place and not video_map:
            episodes = _relocated_episodes(meta, data_map)
        else:
            episodes = _offset_episodes(meta, shift, task_map, self.tasks, data_map, video_map)
        self.episodes_tables.append(episodes)
        stats = read_stats(root) if in_place and self.use_shard_stats else {}
        if stats:
            stats = {k: {s: np.asarray(v) for s, v in vs.items()} for k, vs in stats.items()}
        else:  # shifted, renumbered tasks, or a shard without its stats.json
            stats = aggregate_stats(stats_from_episode_rows(episodes))
        self.shard_stats.append(stats)
        state["episodes"] += info["total_episodes"]
        state["frames"] += info["total_frames"]

    def finish(self) -> None:
        """Write the merged metadata and stats of every shard added."""
        from demoforge.pipelines.machinery.lerobot_stats import aggregate_stats

        if self.info is None:
            raise ValueError(f"{self.out}: no shard to merge")
        _write_merged_meta(self.out, self.info, self.tasks, self.episodes_tables, self.state)
        write_stats(self.out, aggregate_stats(self.shard_stats))


def _chunk_file(path: Path) -> tuple[int, int]:
    return int(path.parent.name.split("-")[1]), int(path.stem.split("-")[1])


def _task_map(shard_tasks: list[str], tasks: list[str]) -> np.ndarray:
    """shard task_index -> merged task_index."""
    return np.array([tasks.index(t) for t in shard_tasks], dtype=np.int64)


def _shift(meta: pa.Table, state: dict) -> tuple[int, int]:
    """What to add to a shard's (episode_index, index) numbering to continue the merged one.
    Shards number from 0, or from where the plan puts them in the output (see
    ``_link_numbered``)."""
    if meta.num_rows == 0:
        return 0, 0
    first_episode = int(pc.min(meta["episode_index"]).as_py())
    first_frame = int(pc.min(meta["dataset_from_index"]).as_py())
    return state["episodes"] - first_episode, state["frames"] - first_frame


def _link_numbered(path: Path, target: Path, meta: pa.Table) -> None:
    """Put a shard's data file that is numbered as the output numbers it at ``target``
    unchanged: a hard link (the shard keeps its file for a resume), else a copy (a symlink,
    a file with other links, another filesystem). Its ``index`` and ``episode_index`` columns
    are checked against the shard's episode rows first; a file that disagrees is an error
    naming it."""
    chunk, file = _chunk_file(path)
    in_file = pc.and_(
        pc.equal(meta["data/chunk_index"], chunk), pc.equal(meta["data/file_index"], file)
    )
    episodes = meta.filter(in_file)
    starts, stops = (episodes[c].to_numpy() for c in ("dataset_from_index", "dataset_to_index"))
    ranges = [np.arange(a, b) for a, b in zip(starts, stops, strict=True)]
    expected_index = np.concatenate(ranges or [np.empty(0, np.int64)])
    expected_episode = np.repeat(episodes["episode_index"].to_numpy(), stops - starts)
    columns = pq.ParquetFile(path).read(columns=["episode_index", "index"])
    index, episode = columns["index"].to_numpy(), columns["episode_index"].to_numpy()
    if not (np.array_equal(index, expected_index) and np.array_equal(episode, expected_episode)):
        raise DatasetError(
            f"{path}: its rows' episode_index and index are not those of the shard's episode "
            "metadata (meta/episodes/)"
        )
    status = os.lstat(path)
    if not S_ISREG(status.st_mode) or status.st_nlink != 1:
        # a symlink, or a file linked from elsewhere: the output gets its own copy, so that
        # it shares no inode with anything outside the run
        shutil.copyfile(path, target)
        return
    try:
        os.link(path, target)
    except OSError:  # another filesystem, or one without hard links
        shutil.copyfile(path, target)


def _offset_columns(table: pa.Table, shift: tuple[int, int], task_map: np.ndarray) -> pa.Table:
    """Data rows renumbered: episode_index and index shifted, task_index remapped."""
    updates = {
        "episode_index": table["episode_index"].to_numpy() + shift[0],
        "index": table["index"].to_numpy() + shift[1],
        "task_index": task_map[table["task_index"].to_numpy()],
    }
    for name, values in updates.items():
        table = table.set_column(table.column_names.index(name), name, pa.array(values, pa.int64()))
    return table


def _move_videos(root: Path, info: dict, out: Path, state: dict) -> dict:
    """Move a shard's video files into ``out`` under new file indices; returns
    ``{(key, chunk, file): (new_chunk, new_file)}``."""
    mapping = {}
    videos = Path(root) / VIDEOS_DIR
    if not videos.is_dir():
        return mapping
    for key_dir in sorted(p for p in videos.iterdir() if p.is_dir()):
        key = key_dir.name
        for path in sorted(key_dir.glob("chunk-*/file-*.mp4")):
            index = state["video_file"].get(key, 0)
            chunk, file = divmod(index, info.get("chunks_size", 1000))
            target = out / info["video_path"].format(
                video_key=key, chunk_index=chunk, file_index=file
            )
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.move(path, target)
            mapping[(key, *_chunk_file(path))] = (chunk, file)
            state["video_file"][key] = index + 1
    return mapping


def _relocated_episodes(meta: pa.Table, data_map: dict) -> pa.Table:
    """The episode rows of a shard merged in place (numbers, tasks and stats kept; no
    videos): only their data file and meta/episodes file indices change."""
    chunks, files = (meta[c].to_numpy() for c in ("data/chunk_index", "data/file_index"))
    moved = np.array([data_map[(c, f)] for c, f in zip(chunks, files, strict=True)]).reshape(-1, 2)
    updates = {
        "data/chunk_index": moved[:, 0],
        "data/file_index": moved[:, 1],
        "meta/episodes/chunk_index": np.zeros(meta.num_rows, np.int64),
        "meta/episodes/file_index": np.zeros(meta.num_rows, np.int64),
    }
    for name, values in updates.items():
        position = meta.column_names.index(name)
        meta = meta.set_column(position, name, pa.array(values, meta.schema.field(name).type))
    return meta


def _offset_episodes(
    meta: pa.Table,
    shift: tuple[int, int],
    task_map: np.ndarray,
    tasks: list[str],
    data_map: dict,
    video_map: dict,
) -> pa.Table:
    """A shard's episode rows renumbered for the merged dataset (see ``merge_frame_shards``);
    ``shift``: what its (episode_index, index) numbering is shifted by."""
    rows = meta.to_pylist()
    task_stats = functools.cache(_task_stats)  # most episodes share their task list
    for row in rows:
        row["episode_index"] += shift[0]
        row["dataset_from_index"] += shift[1]
        row["dataset_to_index"] += shift[1]
        row["data/chunk_index"], row["data/file_index"] = data_map[
            (row["data/chunk_index"], row["data/file_index"])
        ]
        row["meta/episodes/chunk_index"], row["meta/episodes/file_index"] = 0, 0
        for key, chunk, file in video_map:
            if (
                row.get(f"videos/{key}/chunk_index") == chunk
                and row.get(f"videos/{key}/file_index") == file
            ):
                new = video_map[(key, chunk, file)]
                row[f"videos/{key}/chunk_index"], row[f"videos/{key}/file_index"] = new
        for name, offset in (("episode_index", shift[0]), ("index", shift[1])):
            if offset == 0:  # shards numbered in place (augment's): nothing to add
                continue
            for stat in ("min", "max", "mean", "q01", "q10", "q50", "q90", "q99"):
                column = f"stats/{name}/{stat}"
                if column in row:
                    row[column] = (np.asarray(row[column]) + offset).tolist()
        for stat, value in task_stats(tuple(tasks.index(t) for t in row["tasks"])).items():
            if f"stats/task_index/{stat}" in row:
                row[f"stats/task_index/{stat}"] = [value]
    return pa.Table.from_pylist(rows, schema=meta.schema)


def _task_stats(task_ids: tuple[int, ...]) -> dict[str, float]:
    """An episode's task_index stats (min, max, mean, std, q01..q99) from its merged task
    indices."""
    ids = np.array(task_ids, dtype=np.float64)
    stats = {"min": ids.min(), "max": ids.max(), "mean": ids.mean(), "std": ids.std()}
    stats |= {f"q{q:02d}": np.quantile(ids, q / 100) for q in (1, 10, 50, 90, 99)}
    return {k: float(v) for k, v in stats.items()}


def _write_merged_meta(
    out: Path, info: dict, tasks: list[str], episodes: list[pa.Table], state: dict
) -> None:
    import pandas as pd

    table = pa.concat_tables(episodes, promote_options="permissive")
    path = out / EPISODES_DIR / "chunk-000" / "file-000.parquet"
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path)
    frame = pd.DataFrame({"task_index": range(len(tasks))}, index=pd.Index(tasks, name="task"))
    frame.to_parquet(out / TASKS_PATH)
    merged = {**info, "total_episodes": state["episodes"], "total_frames": state["frames"]}
    merged.update(total_tasks=len(tasks), splits={"train": f"0:{state['episodes']}"})
    write_info(out, merged)


def _source_video_rows(view: DatasetView, out: Path, episodes: list[int]) -> list[dict]:
    """Per output episode, the source's ``videos/KEY/...`` metadata (and per-episode video
    stats when the source has them), copying the video files into ``out``."""
    keys = view.video_keys
    if view.version.startswith("v3"):
        wanted = set(episodes)
        rows: dict[int, dict] = {}
        for path in episode_meta_files(view.root):
            columns = [
                c
                for c in pq.read_schema(path).names
                if c == "episode_index"
                or any(c.startswith((f"videos/{k}/", f"stats/{k}/")) for k in keys)
            ]
            for row in pq.read_table(path, columns=columns).to_pylist():
                if row["episode_index"] in wanted:
                    rows[row["episode_index"]] = row
        for key in keys:
            for chunk, file in sorted(
                {
                    (rows[e][f"videos/{key}/chunk_index"], rows[e][f"videos/{key}/file_index"])
                    for e in episodes
                }
            ):
                relative = Path(
                    view.info["video_path"].format(
                        video_key=key, chunk_index=chunk, file_index=file
                    )
                )
                (out / relative).parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(view.root / relative, out / relative)
        return [rows[e] for e in episodes]
    from lerobot.scripts.convert_dataset_v21_to_v30 import (
        DEFAULT_VIDEO_FILE_SIZE_IN_MB,
        convert_videos,
    )

    converted = convert_videos(view.root, out, DEFAULT_VIDEO_FILE_SIZE_IN_MB) or []
    by_episode = {int(r["episode_index"]): r for r in converted}
    stats = _legacy_video_stats(view)
    return [{**by_episode[e], **stats.get(e, {})} for e in episodes]


def _legacy_video_stats(view: DatasetView) -> dict[int, dict]:
    """``stats/KEY/STAT`` of video keys per episode from a v2.1 ``episodes_stats.jsonl``
    (empty when the file is absent, as in older converted datasets)."""
    path = view.root / "meta" / "episodes_stats.jsonl"
    if not path.exists():
        return {}
    return {
        int(row["episode_index"]): {
            f"stats/{k}/{s}": np.asarray(v).tolist()
            for k, stat in row["stats"].items()
            if k in view.video_keys
            for s, v in stat.items()
        }
        for row in read_jsonl(path)
    }


def add_source_videos(view: DatasetView, out: Path, episodes: list[int]) -> None:
    """Give the merged dataset at ``out`` (episodes 0..n-1 = ``episodes`` of the source) the
    source's video features: files, info.json entries, per-episode metadata and stats."""
    if not view.video_keys:
        return
    from demoforge.pipelines.machinery.lerobot_stats import aggregate_stats

    video_rows = _source_video_rows(view, out, episodes)
    position = 0
    for path in episode_meta_files(out):
        table = pq.read_table(path)
        rows = video_rows[position : position + table.num_rows]
        position += table.num_rows
        for name in [c for c in rows[0] if c != "episode_index"]:
            table = table.append_column(name, pa.array([r.get(name) for r in rows]))
        pq.write_table(table, path)
    info, source_info = read_info(out), v3_info(view)
    info["video_path"] = source_info["video_path"]
    info["video_files_size_in_mb"] = source_info.get(
        "video_files_size_in_mb", info.get("video_files_size_in_mb")
    )
    for key in view.video_keys:
        info["features"][key] = source_info["features"][key]
    write_info(out, info)
    stats = read_stats(out)
    source_stats = read_stats(view.root)
    for key in view.video_keys:
        per_episode = [
            {key: {s: np.asarray(r[f"stats/{key}/{s}"]) for s in _stat_names(r, key)}}
            for r in video_rows
            if _stat_names(r, key)
        ]
        if len(per_episode) == len(video_rows):
            stats[key] = {
                s: np.asarray(v).tolist() for s, v in aggregate_stats(per_episode)[key].items()
            }
        elif key in source_stats:
            stats[key] = source_stats[key]
    (out / "meta" / "stats.json").write_text(json.dumps(stats, indent=4))


def _stat_names(row: dict, key: str) -> list[str]:
    prefix = f"stats/{key}/"
    return [c[len(prefix) :] for c in row if c.startswith(prefix) and row[c] is not None]


def copy_extras(view: DatasetView, out: Path, episodes: list[int], first: int = 0) -> None:
    """Copy ``extras/`` of ``episodes`` into ``out``, renumbered ``first``.. as the data is
    (and ``extras/dataset_meta.json`` with the first of them)."""
    if not view.extras_dir.is_dir():
        return
    extras = out / "extras"
    extras.mkdir(parents=True, exist_ok=True)
    meta = view.extras_dir / "dataset_meta.json"
    if meta.exists() and first == 0:
        shutil.copyfile(meta, extras / meta.name)
    for new, old in enumerate(episodes, start=first):
        source = episode_dir(view.extras_dir, old)
        if source.is_dir():
            _copy_contents(str(source), str(episode_dir(extras, new)))
            if new != old:
                renumber_episode_meta(extras, new)


def _copy_contents(source: str, target: str) -> None:
    """A new folder ``target`` with the contents of the folder ``source`` (files and links
    as their targets' contents, subfolders by ``copytree``): the output's files are its own,
    not stamped as the input's. Plain opens, not ``shutil.copyfile``, whose checks cost more
    than copying an episode's three small files."""
    os.mkdir(target)
    with os.scandir(source) as entries:
        for entry in entries:
            path = os.path.join(target, entry.name)
            if entry.is_dir():
                shutil.copytree(entry.path, path, copy_function=shutil.copyfile)
                continue
            if not entry.is_file():  # a pipe or a device would block or never end
                raise DatasetError(f"{entry.path}: not a file or folder; extras hold files")
            with open(entry.path, "rb") as read, open(path, "xb") as write:
                shutil.copyfileobj(read, write)


LEROBOT_STATS = frozenset({"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"})


def _foreign_stats(stats: dict) -> bool:
    """True when a stats.json has a feature whose stats lerobot would not have written (no
    ``count``, or keys lerobot does not compute)."""
    return any(
        isinstance(v, dict) and ("count" not in v or not set(v) <= LEROBOT_STATS)
        for v in stats.values()
    )


def copy_source_meta(view: DatasetView, out: Path) -> list[str]:
    """Copy what demoforge does not read from the input's ``meta/`` into ``out``'s, unchanged
    (RoboCasa's GR00T ``modality.json`` and ``embodiment.json``, any other file or folder not
    in ``KNOWN_META_ENTRIES``), and, when the input's ``meta/stats.json`` was not written by
    lerobot (GR00T-style: mean/std/min/max/q01/q99, no count), that file as
    ``meta/source_stats.json`` (an input's own ``source_stats.json``, from an earlier step,
    is carried over instead). Returns the ``meta/`` paths written, sorted."""
    meta = view.root / "meta"
    written = []
    for entry in sorted(meta.iterdir()) if meta.is_dir() else []:
        if entry.name in KNOWN_META_ENTRIES:
            continue
        target = Path(out) / "meta" / entry.name
        if entry.is_dir():
            shutil.copytree(entry, target)
        else:
            shutil.copyfile(entry, target)
        written.append(f"meta/{entry.name}")
    earlier, stats = view.root / SOURCE_STATS_PATH, view.root / STATS_PATH
    kept_stats = earlier if earlier.is_file() else stats
    if kept_stats is earlier or (stats.is_file() and _foreign_stats(read_stats(view.root))):
        shutil.copyfile(kept_stats, Path(out) / SOURCE_STATS_PATH)
        written.append(SOURCE_STATS_PATH.as_posix())
    return sorted(written)


def replicate_dataset(source: Path, out: Path, copies: int) -> None:
    """``copies`` copies of the dataset at ``source`` as one dataset at ``out`` (episodes of
    copy i follow those of copy i-1), merged as shards are, with the extras of every copy
    renumbered: big inputs for benchmarks and tests. (lerobot's ``aggregate_datasets`` does
    the same but rewrites its growing output on every copy: minutes at 100 copies.)"""
    import tempfile

    from demoforge.pipelines.machinery.dataset_io import open_dataset

    view = open_dataset(source)
    with tempfile.TemporaryDirectory(dir=Path(out).parent, prefix=f".{Path(out).name}.work-") as t:
        roots = []
        for i in range(copies):
            root = Path(t) / f"copy-{i:05d}"
            shutil.copytree(source, root, ignore=shutil.ignore_patterns("extras", "README.md"))
            roots.append(root)
        merge_frame_shards(roots, Path(out))
    copy_extras(view, out, [e.index for e in view.episodes] * copies)
