"""An augment shard worker imports what its shard needs: no torch and no lerobot, and the
stats it computes with its light copy of lerobot's ``compute_stats`` are lerobot's."""

from __future__ import annotations

import json
import os
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from demoforge.pipelines.augment import AugmentConfig, AugmentJob, augment_shard
from demoforge.pipelines.machinery.dataset_io import open_dataset, read_stats, v3_info
from demoforge.pipelines.machinery.lerobot_stats import light_compute_stats
from demoforge.pipelines.machinery.shards import Shard
from tests.robocasa_layout import write_robocasa_dataset

WORKER = """
import json, pickle, sys, time
start = time.perf_counter()
from demoforge.pipelines.machinery.shards import execute_shard
job, shard, shards_dir = pickle.loads(open(sys.argv[1], "rb").read())
from demoforge.pipelines.augment import augment_shard
execute_shard(augment_shard, job, shard, shards_dir, "test")
print(json.dumps({"seconds": time.perf_counter() - start,
                  "modules": sorted({m.split(".")[0] for m in sys.modules})}))
"""


@pytest.fixture(scope="module")
def robocasa(tmp_path_factory) -> Path:
    return write_robocasa_dataset(tmp_path_factory.mktemp("robocasa_imports") / "OpenCabinet")


def _job(root: Path) -> AugmentJob:
    view = open_dataset(root)
    return AugmentJob(
        AugmentConfig(source=root, out=root / "unused", concat_state=True), v3_info(view)
    )


def run_worker(job: AugmentJob, shard: Shard, shards_dir: Path, tmp_path: Path) -> dict:
    """Run one shard in a fresh interpreter, as a spawned worker does; its modules and time."""
    args = tmp_path / "args.pkl"
    args.write_bytes(pickle.dumps((job, shard, shards_dir)))
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    result = subprocess.run(
        [sys.executable, "-c", WORKER, str(args)], capture_output=True, text=True, env=env
    )
    assert result.returncode == 0, result.stderr[-3000:]
    return json.loads(result.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("dataset", ["door_dataset", "robocasa"])
def test_an_augment_worker_imports_neither_torch_nor_lerobot(dataset, request, tmp_path):
    root = request.getfixturevalue(dataset)
    job, shard = _job(root), Shard(0, (0, 1))
    report = run_worker(job, shard, tmp_path / "shards", tmp_path)
    assert "mujoco" in report["modules"] and "pyarrow" in report["modules"]
    assert "torch" not in report["modules"] and "lerobot" not in report["modules"]
    in_process = tmp_path / "in-process"
    augment_shard(job, shard, in_process)  # this process has lerobot's real module
    assert "lerobot" in sys.modules
    assert read_stats(tmp_path / "shards" / shard.id) == read_stats(in_process)


def _random_stats_input(rng: np.random.Generator) -> tuple[dict, dict]:
    data = {
        "vector": rng.normal(size=(57, 5)).astype(np.float32),
        "wide": rng.normal(size=(40, 27)),
        "scalar": rng.normal(size=57).astype(np.float32),
        "column": rng.integers(0, 9, size=(57, 1)),
        "one_frame": rng.normal(size=(1, 3)).astype(np.float32),
        "index": np.arange(57, dtype=np.int64),
        "constant": np.full((30, 2), 0.7, dtype=np.float32),
        "two_frames": rng.normal(size=(2, 4)),
        "long": rng.normal(size=(70_000, 2)).astype(np.float32),  # past np.histogram's block
        "with_nan": np.where(rng.random((30, 2)) < 0.1, np.nan, 1.0).astype(np.float32),
        "with_inf": np.where(rng.random((30, 2)) < 0.1, np.inf, rng.normal(size=(30, 2))),
        "ties": np.repeat(rng.integers(-3, 3, size=(20, 3)), 5, axis=0).astype(np.float32),
    }
    dtypes = {"wide": "float64", "column": "int64", "index": "int64", "two_frames": "float64"}
    return data, {k: {"dtype": dtypes.get(k, "float32")} for k in data}


def test_the_light_stats_are_lerobots():
    light = light_compute_stats()
    from lerobot.datasets import compute_stats as real

    assert light is not real and light.__name__ != real.__name__
    assert light.RunningQuantileStats.__name__ == "ExactQuantileStats"  # the faster counting
    rng = np.random.default_rng(0)
    episodes = [_random_stats_input(rng) for _ in range(3)]
    ours = [light.compute_episode_stats(d, f) for d, f in episodes]
    theirs = [real.compute_episode_stats(d, f) for d, f in episodes]
    for a, b in zip(ours, theirs, strict=True):
        assert set(a) == set(b)
        for key in a:
            assert set(a[key]) == set(b[key])
            for stat in a[key]:
                np.testing.assert_array_equal(a[key][stat], b[key][stat], err_msg=f"{key}/{stat}")
    merged_ours, merged_theirs = light.aggregate_stats(ours), real.aggregate_stats(theirs)
    assert json.dumps(_lists(merged_ours), sort_keys=True) == json.dumps(
        _lists(merged_theirs), sort_keys=True
    )


def _lists(stats: dict) -> dict:
    return {k: {s: np.asarray(v).tolist() for s, v in vs.items()} for k, vs in stats.items()}


def test_the_faster_quantile_stats_equal_lerobots_over_several_updates():
    """After a second update the copy holds lerobot's histogram and goes on as lerobot does
    (rescaling it when the range grows)."""
    light = light_compute_stats()
    from lerobot.datasets.compute_stats import RunningQuantileStats

    rng = np.random.default_rng(1)
    batches = [rng.normal(size=(40, 3)), 3 * rng.normal(size=(25, 3)), rng.normal(size=(9, 3))]
    ours, theirs = light.RunningQuantileStats(), RunningQuantileStats()
    for batch in batches:
        ours.update(batch)
        theirs.update(batch)
    a, b = ours.get_statistics(), theirs.get_statistics()
    assert set(a) == set(b)
    for stat in a:
        np.testing.assert_array_equal(a[stat], b[stat], err_msg=stat)


def test_the_stats_of_episodes_laid_end_to_end_are_lerobots_per_episode():
    """``compute_episodes_stats`` (all of a shard's episodes at once) gives, row by row,
    the numbers of lerobot's ``compute_episode_stats``: flat, partly constant, plateaued
    float32, tied, integer, boolean and extreme columns; NaN and one-frame episodes go through
    lerobot's own code."""
    from lerobot.datasets import compute_stats as real

    from demoforge.pipelines.machinery.lerobot_stats import compute_episodes_stats

    rng = np.random.default_rng(2)
    for lengths in ([int(n) for n in rng.integers(2, 90, size=30)] + [2, 500], [5, 1, 7]):
        n = sum(lengths)
        columns = {
            "vector": rng.normal(size=(n, 5)).astype(np.float32),
            "wide": rng.normal(size=(n, 7)) * 1e3,
            "scalar": rng.normal(size=n).astype(np.float32),
            "index": np.arange(n, dtype=np.int64) + 10**6,
            "partly_constant": np.stack([np.full(n, 0.7), rng.normal(size=n)], 1).astype(
                np.float32
            ),
            "zero": np.zeros(n, np.float32),
            "plateau": (1000.0 + rng.normal(size=(n, 3)) * 1e-4).astype(np.float32),
            "ties": rng.integers(-3, 3, size=(n, 3)).astype(np.float32),
            "flag": rng.random((n, 2)) < 0.3,
            "tiny": rng.normal(size=(n, 2)) * 1e-300,
            "with_nan": np.where(rng.random((n, 2)) < 0.05, np.nan, 1.0).astype(np.float32),
        }
        features = {k: {"dtype": "float32"} for k in columns}
        ours = compute_episodes_stats(columns, lengths, features)
        bounds = np.concatenate(([0], np.cumsum(lengths)))
        for e, (start, stop) in enumerate(zip(bounds[:-1], bounds[1:], strict=True)):
            episode = {k: v[start:stop] for k, v in columns.items()}
            theirs = real.compute_episode_stats(episode, features)
            assert set(ours) == set(theirs)
            for key, stats in theirs.items():
                assert set(ours[key]) == set(stats)
                for stat, value in stats.items():
                    assert ours[key][stat][e].shape == value.shape, (e, key, stat)
                    np.testing.assert_array_equal(
                        ours[key][stat][e], value, err_msg=f"episode {e} {key}/{stat}"
                    )
