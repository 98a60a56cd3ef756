"""Shards at work: the same output on any executor, kill and resume, a corrupt episode."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from demoforge.pipelines.augment import AugmentConfig, augment
from demoforge.pipelines.collect import CollectConfig, collect
from demoforge.pipelines.evaluate import SimEvalConfig, eval_sim
from demoforge.pipelines.machinery.dataset_io import (
    data_files,
    load_lerobot,
    open_dataset,
    read_stats,
)
from demoforge.pipelines.machinery.merge import replicate_dataset
from demoforge.pipelines.machinery.shards import ExecutorConfig, ResumeError, ShardError
from tests.conftest import SMALL_ENV

EXECUTORS = {
    "local-1": ExecutorConfig(workers=1),
    "local-2": ExecutorConfig(workers=2),
    "ray-2": ExecutorConfig(kind="ray", workers=2),
}


def frames_table(root: Path):
    """Every data row of a dataset, in (episode, frame) order, video columns aside."""
    import pyarrow as pa

    table = pa.concat_tables([pq.read_table(p) for p in data_files(root)])
    return table.sort_by([("episode_index", "ascending"), ("frame_index", "ascending")])


def assert_same_dataset(a: Path, b: Path) -> None:
    assert frames_table(a).equals(frames_table(b))
    stats_a, stats_b = read_stats(a), read_stats(b)
    assert set(stats_a) == set(stats_b)
    for key in stats_a:
        for stat in stats_a[key]:
            np.testing.assert_allclose(
                stats_a[key][stat],
                stats_b[key][stat],
                rtol=1e-6,
                atol=1e-7,
                err_msg=f"{key}/{stat}",
            )
    assert load_lerobot(a).num_frames == load_lerobot(b).num_frames


@pytest.fixture(scope="module")
def collected(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("executors")
    out = {}
    for name, executor in EXECUTORS.items():
        out[name] = root / name
        collect(
            CollectConfig(
                out=out[name],
                episodes=2,
                max_steps=25,
                env=SMALL_ENV,
                executor=executor,
                shard_size=1,
            )
        )
    return out


def test_collect_is_the_same_on_every_executor(collected):
    assert_same_dataset(collected["local-1"], collected["local-2"])
    assert_same_dataset(collected["local-1"], collected["ray-2"])
    for path in collected.values():
        assert load_lerobot(path).num_episodes == 2
        assert sorted(p.name for p in (path / "extras").iterdir())[:2] == [
            "dataset_meta.json",
            "episode_000000",
        ]


def test_augment_is_the_same_on_every_executor(door_dataset, tmp_path):
    outs = {}
    for name, executor in EXECUTORS.items():
        outs[name] = tmp_path / name
        augment(
            AugmentConfig(
                source=door_dataset,
                out=outs[name],
                executor=executor,
                shard_size=1,
                concat_state=True,
            )
        )
    assert_same_dataset(outs["local-1"], outs["local-2"])
    assert_same_dataset(outs["local-1"], outs["ray-2"])


@pytest.fixture(scope="module")
def big_dataset(door_dataset, tmp_path_factory) -> Path:
    """Four copies of the 3-episode dataset: 12 episodes, aggregated with lerobot's tools."""
    out = tmp_path_factory.mktemp("big") / "big"
    replicate_dataset(door_dataset, out, 4)
    return out


def _kill_after_first_shard(command: list[str], partial: Path, timeout_s: float = 300) -> set[str]:
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    proc = subprocess.Popen(command, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + timeout_s
    try:
        while not list((partial / "shards").glob("*/done.json")):
            assert proc.poll() is None, "the run ended before a shard was done"
            assert time.monotonic() < deadline, "no shard finished in time"
            time.sleep(0.01)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait()
    return {p.parent.name for p in (partial / "shards").glob("*/done.json")}


def test_killed_augment_resumes_without_redoing_finished_shards(big_dataset, tmp_path):
    out = tmp_path / "out"
    command = [
        sys.executable,
        "-m",
        "demoforge.pipelines.cli",
        "augment",
        str(big_dataset),
        str(out),
        "--shard-size",
        "1",
    ]
    done = _kill_after_first_shard(command, tmp_path / "out.partial")
    assert not out.exists() and 1 <= len(done) < 12
    report = augment(AugmentConfig(source=big_dataset, out=out, shard_size=1, resume=True))
    assert report.resumed_shards == len(done)
    reference = tmp_path / "reference"
    augment(AugmentConfig(source=big_dataset, out=reference, shard_size=1))
    assert_same_dataset(out, reference)
    assert open_dataset(out).info["total_episodes"] == 12


def test_killed_eval_sim_resumes_to_the_same_rows(tmp_path):
    out = tmp_path / "run"
    command = [
        sys.executable,
        "-m",
        "demoforge.pipelines.cli",
        "eval",
        "sim",
        "--policy",
        "random",
        "--out",
        str(out),
        "--episodes",
        "6",
        "--max-steps",
        "15",
        "--shard-size",
        "1",
    ]
    done = _kill_after_first_shard(command, tmp_path / "run.partial")
    assert not out.exists() and len(done) < 6
    # another policy's resume would report the random policy's episodes as its own
    with pytest.raises(ResumeError, match='policy: "random" -> "zero"'):
        eval_sim(SimEvalConfig(policy="zero", out=out, episodes=6, max_steps=15, shard_size=1,
                               resume=True))  # fmt: skip
    finished = []
    cfg = SimEvalConfig(
        policy="random", out=out, episodes=6, max_steps=15, shard_size=1, resume=True
    )
    eval_sim(cfg, on_episodes=lambda n, _s: finished.append(n))
    reference = tmp_path / "reference"
    eval_sim(SimEvalConfig(policy="random", out=reference, episodes=6, max_steps=15, shard_size=1))
    rows = pq.read_table(out / "episodes.parquet").drop(["wall_time_s"])
    assert rows.equals(pq.read_table(reference / "episodes.parquet").drop(["wall_time_s"]))
    summary = json.loads((out / "summary.json").read_text())
    assert summary["episodes"] == 6


def test_corrupt_episode_fails_its_shard_and_resume_completes_after_the_fix(door_dataset, tmp_path):
    import shutil

    src = tmp_path / "src"
    shutil.copytree(door_dataset, src)
    path = src / "extras" / "episode_000001" / "states.npz"
    good = path.read_bytes()
    path.write_bytes(good[: len(good) // 2])  # truncated
    out = tmp_path / "out"
    with pytest.raises(
        ShardError, match=r"shard-00001 \(episodes 1\).*episode 1: cannot read states"
    ):
        augment(AugmentConfig(source=src, out=out, shard_size=1))
    kept = sorted(p.parent.name for p in (tmp_path / "out.partial" / "shards").glob("*/done.json"))
    assert kept == ["shard-00000", "shard-00002"]
    path.write_bytes(good)
    report = augment(AugmentConfig(source=src, out=out, shard_size=1, resume=True))
    assert report.resumed_shards == 2 and report.episodes == 3
