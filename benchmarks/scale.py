"""``augment`` at the size users have, on each executor, against the I/O + compute limit
measured in the same run.

Builds a dataset of many episodes by aggregating copies of a collected one with lerobot's
own tools (extras copied), then augments it with the local executor at 1 and 2 workers and
with Ray at 2, each in a fresh driver process: frames/s, scaling over workers and peak driver
memory (RSS). The limit is a bare pyarrow read + write of the same data files plus model
compilation and a bare ``mj_kinematics`` replay of the same states, serial.

    python benchmarks/scale.py [--frames 100000] [--source-episodes 16] [--runs local-1,local-2,ray-2]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import mujoco  # noqa: E402
import pyarrow.parquet as pq  # noqa: E402

from evaluators.sim_env import DoorEnvConfig  # noqa: E402
from extractors.scene import load_model  # noqa: E402
from pipelines.collect import CollectConfig, collect  # noqa: E402
from pipelines.machinery.dataset_io import data_files, open_dataset  # noqa: E402
from pipelines.machinery.merge import replicate_dataset  # noqa: E402
from pipelines.machinery.shards import ExecutorConfig  # noqa: E402

DRIVER = """
import json, resource, sys, time
from pathlib import Path
from pipelines.augment import AugmentConfig, augment
from pipelines.machinery.shards import ExecutorConfig
kind, workers, src, out = sys.argv[1], int(sys.argv[2]), Path(sys.argv[3]), Path(sys.argv[4])
start = time.perf_counter()
report = augment(AugmentConfig(source=src, out=out, executor=ExecutorConfig(kind=kind, workers=workers)))
print(json.dumps({"seconds": time.perf_counter() - start, "episodes": report.episodes,
                  "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def build_dataset(tmp: Path, frames: int, source_episodes: int) -> Path:
    src = tmp / "src"
    collect(
        CollectConfig(
            out=src,
            episodes=source_episodes,
            env=DoorEnvConfig(cameras=()),
            executor=ExecutorConfig(workers=2),
        )
    )
    per_copy = open_dataset(src).info["total_frames"]
    copies = max(1, -(-frames // per_copy))
    big = tmp / "big"
    replicate_dataset(src, big, copies)
    return big


def io_limit_seconds(root: Path, tmp: Path) -> float:
    """Bare pyarrow read + write of every data file."""
    start = time.perf_counter()
    for i, path in enumerate(data_files(root)):
        pq.write_table(pq.read_table(path), tmp / f"io-{i}.parquet")
    return time.perf_counter() - start


def replay_limit_seconds(root: Path) -> float:
    """Model compilation plus a bare ``mj_kinematics`` pass over every saved state."""
    view = open_dataset(root)
    start = time.perf_counter()
    for ep in view.episodes:
        extras = view.extras(ep.index)
        model = load_model(extras.model_path)
        data = mujoco.MjData(model)
        for row in extras.states:
            data.qpos[:] = row[1 : 1 + model.nq]
            mujoco.mj_kinematics(model, data)
    return time.perf_counter() - start


def run_driver(kind: str, workers: int, src: Path, out: Path) -> dict:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "TQDM_DISABLE": "1"}
    result = subprocess.run(
        [sys.executable, "-c", DRIVER, kind, str(workers), str(src), str(out)],
        capture_output=True,
        text=True,
        env=env,
    )
    if result.returncode != 0:
        raise SystemExit(f"augment {kind} x{workers} failed:\n{result.stderr[-3000:]}")
    return json.loads(result.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--frames", type=int, default=100_000)
    parser.add_argument("--source-episodes", type=int, default=16)
    parser.add_argument("--runs", default="local-1,local-2,ray-2")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(dir=ROOT / "runs" if (ROOT / "runs").is_dir() else None) as t:
        tmp = Path(t)
        big = build_dataset(tmp, args.frames, args.source_episodes)
        info = open_dataset(big).info
        frames, episodes = info["total_frames"], info["total_episodes"]
        io_s = io_limit_seconds(big, tmp)
        replay_s = replay_limit_seconds(big)
        limit_s = io_s + replay_s
        print(f"dataset: {frames} frames, {episodes} episodes ({len(data_files(big))} data files)")
        print(
            f"limit (serial): pyarrow read+write {io_s:.1f} s + compile+mj_kinematics {replay_s:.1f} s"
            f" = {limit_s:.1f} s ({frames / limit_s:.0f} frames/s)"
        )
        base = None
        for name in args.runs.split(","):
            kind, workers = name.rsplit("-", 1)
            r = run_driver(kind, int(workers), big, tmp / f"out-{name}")
            fps = frames / r["seconds"]
            base = base or fps
            print(
                f"augment {name:8s} {r['seconds']:6.1f} s {fps:8.0f} frames/s  scaling {fps / base:4.2f}x  "
                f"peak driver RSS {r['peak_rss_mb']:6.0f} MB  ratio to the serial limit "
                f"{limit_s / r['seconds']:4.2f}x (target >= 0.5x)"
            )


if __name__ == "__main__":
    main()
