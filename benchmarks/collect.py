"""Frames per second of ``collect`` with and without rendering, against a bare robosuite
``env.step`` loop with the same settings, measured in the same run.

    python benchmarks/collect.py [--episodes 4] [--image-size 128]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from demoforge.evaluators.sim_env import DoorEnvConfig, make_door_env, reset_door_env  # noqa: E402
from demoforge.pipelines.collect import CollectConfig, collect  # noqa: E402


def bare_step_fps(cfg: DoorEnvConfig, frames: int, seed: int = 0) -> float:
    """robosuite env.step with zero actions, same cameras and size; reset excluded."""
    env = make_door_env(cfg)
    reset_door_env(env, seed)
    action = np.zeros(env.action_dim)
    start = time.perf_counter()
    for _ in range(frames):
        env.step(action)
    elapsed = time.perf_counter() - start
    env.close()
    return frames / elapsed


def collect_fps(cfg: DoorEnvConfig, episodes: int) -> tuple[float, int]:
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        report = collect(CollectConfig(out=Path(tmp) / "ds", episodes=episodes, env=cfg))
        return report.frames / (time.perf_counter() - start), report.frames


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--image-size", type=int, default=128)
    args = parser.parse_args()
    rows = []
    for label, cameras in (("no render", ()), ("render agentview", ("agentview",))):
        cfg = DoorEnvConfig(cameras=cameras, image_size=args.image_size)
        fps, frames = collect_fps(cfg, args.episodes)
        base = bare_step_fps(cfg, frames)
        rows.append((label, fps, base))
    print(f"{'setting':<18} {'collect fps':>12} {'bare step fps':>14} {'ratio':>7}")
    for label, fps, base in rows:
        print(f"{label:<18} {fps:12.1f} {base:14.1f} {fps / base:7.2f}")


if __name__ == "__main__":
    main()
