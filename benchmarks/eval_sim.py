"""``eval sim`` throughput: episodes per minute with 1 and 2 workers (the scaling ratio), and
the evaluator's per-step overhead against a bare robosuite ``env.step`` loop with the same
settings, measured in the same run.

    python benchmarks/eval_sim.py [--episodes 24] [--steps 100]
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
from demoforge.pipelines.evaluate import SimEvalConfig, eval_sim  # noqa: E402
from demoforge.pipelines.machinery.shards import ExecutorConfig  # noqa: E402


def bare_loop_seconds_per_step(episodes: int, steps: int) -> float:
    """Reset + zero-action env.step loop, no cameras (as eval sim of the zero policy)."""
    env = make_door_env(DoorEnvConfig(cameras=(), horizon=steps))
    action = np.zeros(env.action_dim)
    start = time.perf_counter()
    for i in range(episodes):
        reset_door_env(env, 1000 + i)
        for _ in range(steps):
            env.step(action)
    return (time.perf_counter() - start) / (episodes * steps)


def eval_seconds(episodes: int, steps: int, workers: int) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        eval_sim(
            SimEvalConfig(
                policy="zero",
                out=Path(tmp) / "run",
                episodes=episodes,
                max_steps=steps,
                executor=ExecutorConfig(workers=workers),
            )
        )
        return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--episodes", type=int, default=24)
    parser.add_argument("--steps", type=int, default=100)
    args = parser.parse_args()
    bare = bare_loop_seconds_per_step(args.episodes, args.steps)
    one = eval_seconds(args.episodes, args.steps, 1)
    two = eval_seconds(args.episodes, args.steps, 2)
    per_step = one / (args.episodes * args.steps)
    print(f"zero policy, {args.episodes} episodes x {args.steps} steps, no rendering")
    print(f"1 worker   {60 * args.episodes / one:7.1f} episodes/min")
    print(f"2 workers  {60 * args.episodes / two:7.1f} episodes/min   scaling {one / two:5.2f}x")
    print(
        f"per step: eval {per_step * 1e3:6.2f} ms, bare env.step {bare * 1e3:6.2f} ms, "
        f"overhead {per_step / bare:5.2f}x (includes process start, env build, writing)"
    )


if __name__ == "__main__":
    main()
