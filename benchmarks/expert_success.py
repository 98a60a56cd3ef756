"""Success rate of the scripted expert over N seeded episodes (no rendering), on the Door or
the two-door cabinet (target door drawn per seed).

python benchmarks/expert_success.py [--env door|cabinet] [--placement default|wide]
    [--episodes 50] [--seed 0]
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from demoforge.evaluators.policies.expert import DoorExpert  # noqa: E402
from demoforge.evaluators.rollout import run_episode  # noqa: E402
from demoforge.evaluators.sim_env import SUPPORTED_ENVS, env_config, make_door_env  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--use-latch", action="store_true")
    parser.add_argument("--env", choices=SUPPORTED_ENVS, default="door")
    parser.add_argument("--placement", default="default")
    args = parser.parse_args()
    latch = {"use_latch": True} if args.use_latch else {}
    cfg = env_config(args.env, cameras=(), placement=args.placement, **latch)
    env = make_door_env(cfg)
    rollouts = [
        run_episode(env, cfg, DoorExpert(), args.seed + i, 300) for i in range(args.episodes)
    ]
    successes = sum(r.success for r in rollouts)
    steps = sorted(r.steps for r in rollouts)
    print(
        f"expert success {successes}/{args.episodes} = {successes / args.episodes:.1%}; "
        f"steps median {steps[len(steps) // 2]}, max {steps[-1]}"
    )
    failed = [
        (r.seed, r.meta.get("target_door")) if r.meta else r.seed for r in rollouts if not r.success
    ]
    if failed:
        print(f"failed seeds: {failed}")


if __name__ == "__main__":
    main()
