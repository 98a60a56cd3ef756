"""Merging shard datasets into one LeRobot v3.0 dataset with lerobot's own aggregation, and
putting back what shards do not carry: the source's videos (unchanged) and ``extras/``."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipelines.dataset_io import (
    DatasetView,
    episode_meta_files,
    read_info,
    read_stats,
    v3_info,
    write_info,
)
from pipelines.extras import episode_dir


def merge_frame_shards(
    shard_roots: list[Path], out: Path, concatenate_videos: bool = False
) -> None:
    """Aggregate the shard datasets at ``shard_roots`` (in order) into ``out`` with
    ``lerobot.datasets.aggregate.aggregate_datasets``: episodes renumbered in shard order,
    one data file per shard (no file is rewritten, so the merge is linear), videos (when the
    shards have them) concatenated by stream copy, stats combined with ``aggregate_stats``."""
    from lerobot.datasets.aggregate import aggregate_datasets

    aggregate_datasets(
        repo_ids=[f"local/{Path(r).name}" for r in shard_roots],
        aggr_repo_id=f"local/{Path(out).name}",
        roots=[Path(r) for r in shard_roots],
        aggr_root=Path(out),
        concatenate_data=False,
        concatenate_videos=concatenate_videos,
    )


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
    out = {}
    for line in path.read_text(encoding="utf-8").splitlines():
        if line.strip():
            row = json.loads(line)
            out[int(row["episode_index"])] = {
                f"stats/{k}/{s}": np.asarray(v).tolist()
                for k, stat in row["stats"].items()
                if k in view.video_keys
                for s, v in stat.items()
            }
    return out


def add_source_videos(view: DatasetView, out: Path, episodes: list[int]) -> None:
    """Give the merged dataset at ``out`` (episodes 0..n-1 = ``episodes`` of the source) the
    source's video features: files, info.json entries, per-episode metadata and stats."""
    if not view.video_keys:
        return
    from lerobot.datasets.compute_stats import aggregate_stats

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


def copy_extras(view: DatasetView, out: Path, episodes: list[int]) -> None:
    """Copy ``extras/`` of ``episodes`` into ``out``, renumbered 0..n-1 as the data is."""
    if not view.extras_dir.is_dir():
        return
    extras = out / "extras"
    extras.mkdir(parents=True, exist_ok=True)
    meta = view.extras_dir / "dataset_meta.json"
    if meta.exists():
        shutil.copyfile(meta, extras / meta.name)
    for new, old in enumerate(episodes):
        source = episode_dir(view.extras_dir, old)
        if source.is_dir():
            shutil.copytree(source, episode_dir(extras, new))


def replicate_dataset(source: Path, out: Path, copies: int) -> None:
    """``copies`` copies of the dataset at ``source`` as one dataset at ``out``, aggregated
    with lerobot's ``aggregate_datasets`` (videos concatenated by stream copy), with the
    extras of every copy renumbered: big inputs for benchmarks and tests."""
    from lerobot.datasets.aggregate import aggregate_datasets

    from pipelines.dataset_io import open_dataset

    view = open_dataset(source)
    aggregate_datasets(
        repo_ids=[f"local/copy{i}" for i in range(copies)],
        aggr_repo_id=f"local/{Path(out).name}",
        roots=[Path(source)] * copies,
        aggr_root=Path(out),
    )
    episodes = [e.index for e in view.episodes]
    copy_extras(view, out, episodes * copies)
