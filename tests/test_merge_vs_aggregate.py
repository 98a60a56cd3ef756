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

from demoforge.pipelines.machinery.dataset_io import data_files, episode_meta_files, load_lerobot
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
