"""Our shard merge (``machinery.merge.merge_frame_shards``) against lerobot's own
``aggregate_datasets`` on the same inputs: the same frames, episodes, info and stats, and
LeRobot reads the same items from both."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from demoforge.pipelines.machinery.dataset_io import (
    data_files,
    episode_meta_files,
    load_lerobot,
    read_stats,
)
from demoforge.pipelines.machinery.merge import merge_frame_shards

RENUMBERED = ("episode_index", "index")
EPISODE_COLUMNS = ["episode_index", "length", "dataset_from_index", "dataset_to_index", "tasks"]


@pytest.fixture(scope="module")
def merged_both_ways(door_dataset, tmp_path_factory):
    """(ours, lerobot's): door_dataset merged with a copy of itself."""
    from lerobot.datasets.aggregate import aggregate_datasets

    root = tmp_path_factory.mktemp("merge")
    copies = []
    for name in ("a", "b", "c", "d"):
        shutil.copytree(door_dataset, root / name)
        copies.append(root / name)
    ours = root / "ours"
    merge_frame_shards(copies[:2], ours)  # moves the shards' files
    lerobots = root / "lerobot"
    aggregate_datasets(["local/c", "local/d"], "local/lerobot", roots=copies[2:],
                       aggr_root=lerobots, concatenate_data=False, concatenate_videos=False)  # fmt: skip
    return ours, lerobots


def _frames(root) -> pa.Table:
    table = pa.concat_tables([pq.read_table(p) for p in data_files(root)])
    return table.sort_by("index")


def test_the_same_frames_and_episodes(merged_both_ways):
    ours, lerobots = merged_both_ways
    a, b = _frames(ours), _frames(lerobots)
    assert a.column_names == b.column_names and a.num_rows == b.num_rows
    for name in a.column_names:  # values (lerobot writes list<float> where the source had
        assert a[name].to_pylist() == b[name].to_pylist(), name  # fixed_size_list: both load)
    ep_a = pa.concat_tables([pq.read_table(p) for p in episode_meta_files(ours)])
    ep_b = pa.concat_tables([pq.read_table(p) for p in episode_meta_files(lerobots)])
    for name in EPISODE_COLUMNS:
        assert ep_a[name].to_pylist() == ep_b[name].to_pylist(), name


def test_the_same_info_and_stats(merged_both_ways):
    ours, lerobots = merged_both_ways
    info_a, info_b = (json.loads((r / "meta" / "info.json").read_text()) for r in merged_both_ways)
    for key in ("total_episodes", "total_frames", "total_tasks", "features", "fps"):
        assert info_a[key] == info_b[key], key
    stats_a, stats_b = (
        json.loads((r / "meta" / "stats.json").read_text()) for r in (ours, lerobots)
    )
    assert stats_a.keys() == stats_b.keys()
    # lerobot combines the sources' stats of the columns it renumbers as they were (episode
    # index max 2 after merging two 3-episode datasets); ours are those of the merged data
    frames = _frames(ours)
    for feature in RENUMBERED:
        values = frames[feature].to_numpy()
        assert stats_a[feature]["min"] == [values.min()] and stats_a[feature]["max"] == [
            values.max()
        ]
    for feature, by_stat in stats_b.items():
        if feature in RENUMBERED:
            continue
        for stat, value in by_stat.items():
            np.testing.assert_allclose(
                stats_a[feature][stat], value, rtol=1e-6, atol=1e-9, err_msg=f"{feature}/{stat}"
            )


def test_lerobot_reads_the_same_items_from_both(merged_both_ways):
    ours, lerobots = (load_lerobot(r) for r in merged_both_ways)
    assert len(ours) == len(lerobots)
    for i in (0, len(ours) // 2, len(ours) - 1):
        a, b = ours[i], lerobots[i]
        for key, value in b.items():
            if isinstance(value, torch.Tensor):
                assert torch.equal(a[key], value), (i, key)
            else:
                assert a[key] == value, (i, key)


def _shard(root, first: tuple[int, int], episodes: int, length: int = 4):
    """A two-column shard dataset of ``episodes`` episodes numbered from ``first``."""
    from demoforge.pipelines.machinery.dataset_io import stats_columns, write_frames_dataset

    e0, f0 = first
    n = episodes * length
    frames = pa.table(
        {
            "value": pa.array(np.arange(n, dtype=np.float32) + 100 * episodes),
            "frame_index": pa.array(np.tile(np.arange(length), episodes)),
            "episode_index": pa.array(np.repeat(np.arange(e0, e0 + episodes), length)),
            "index": pa.array(np.arange(f0, f0 + n)),
            "task_index": pa.array(np.zeros(n, dtype=np.int64)),
        }
    )
    scalar = {"dtype": "float32", "shape": [1], "names": None}
    features = {k: {**scalar, "dtype": "int64"} for k in frames.column_names[1:]}
    info = {"codebase_version": "v3.0", "fps": 10, "chunks_size": 1000,
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "features": {"value": scalar, **features}}  # fmt: skip
    column = {k: frames[k].to_numpy()[:, None] for k in frames.column_names}  # value: float32
    stats = [
        {
            k: {
                "min": v[i : i + length].min(0),
                "max": v[i : i + length].max(0),
                "mean": v[i : i + length].mean(0),
                "std": v[i : i + length].std(0),
                "count": np.array([length]),
            }
            for k, v in column.items()
        }  # fmt: skip
        for i in range(0, n, length)
    ]
    episode_rows = [{"tasks": ["open the door"], "length": length}] * episodes
    stats = stats_columns(stats)
    write_frames_dataset(root, info, {0: "open the door"}, frames, episode_rows, stats, first)
    return root


def test_shards_numbered_in_place_merge_as_shards_numbered_from_zero(tmp_path):
    from demoforge.pipelines.machinery.dataset_io import DatasetError

    from_zero = [_shard(tmp_path / "z0", (0, 0), 3), _shard(tmp_path / "z1", (0, 0), 2)]
    in_place = [_shard(tmp_path / "p0", (0, 0), 3), _shard(tmp_path / "p1", (3, 12), 2)]
    shard_bytes = data_files(in_place[1])[0].read_bytes()
    merge_frame_shards(from_zero, tmp_path / "a")
    merge_frame_shards(in_place, tmp_path / "b", shard_stats=True)
    a, b = _frames(tmp_path / "a"), _frames(tmp_path / "b")
    assert a.equals(b) and b["index"].to_pylist() == list(range(20))
    ep_a, ep_b = (
        pa.concat_tables([pq.read_table(p) for p in episode_meta_files(tmp_path / r)])
        for r in ("a", "b")
    )
    assert ep_a.equals(ep_b)
    # the in-place shards' stats.json, taken as they are, equal stats aggregated again
    assert read_stats(tmp_path / "a") == read_stats(tmp_path / "b")
    (in_place[1] / "meta" / "stats.json").unlink()  # a shard without one: its rows are read
    merge_frame_shards(in_place, tmp_path / "d", shard_stats=True)
    assert read_stats(tmp_path / "d") == read_stats(tmp_path / "a")
    assert data_files(tmp_path / "b")[1].read_bytes() == shard_bytes  # taken unchanged
    # a shard whose rows are not numbered as its episode metadata says is refused
    bad = _shard(tmp_path / "bad", (3, 12), 2)
    path = data_files(bad)[0]
    table = pq.read_table(path)
    index = table["index"].to_numpy().copy()
    index[5] += 1
    pq.write_table(table.set_column(3, "index", pa.array(index)), path)
    first = _shard(tmp_path / "q0", (0, 0), 3)
    with pytest.raises(DatasetError, match=rf"{path.name}: its rows' episode_index and index"):
        merge_frame_shards([first, bad], tmp_path / "c")


def test_a_shard_file_linked_from_outside_is_copied_not_linked(tmp_path):
    import os

    first = _shard(tmp_path / "s0", (0, 0), 3)
    second = _shard(tmp_path / "s1", (3, 12), 2)
    outside = tmp_path / "users_file.parquet"
    os.link(data_files(second)[0], outside)  # the shard file now has a second name outside
    symlinked = _shard(tmp_path / "s2", (5, 20), 1)
    data = data_files(symlinked)[0]
    elsewhere = tmp_path / "elsewhere.parquet"
    data.rename(elsewhere)
    data.symlink_to(elsewhere)
    merge_frame_shards([first, second, symlinked], tmp_path / "out")
    merged = data_files(tmp_path / "out")
    assert merged[0].stat().st_nlink == 2  # linked: the shard's own file
    assert not merged[1].samefile(outside) and merged[1].read_bytes() == outside.read_bytes()
    assert not merged[2].is_symlink() and not merged[2].samefile(elsewhere)
    assert merged[2].read_bytes() == elsewhere.read_bytes()
