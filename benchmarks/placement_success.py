"""Expert and blind-policy success for a door placement (a measurement, not a test).

python benchmarks/placement_success.py [--placement wide] [--episodes 20] [--seed 1000]

The blind policy replays the expert's actions of the first two seeds open loop on every other
seed: it succeeds only where the door sits where it sat in the episode it memorised.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from demoforge.evaluators.policies.expert import DoorExpert  # noqa: E402
from demoforge.evaluators.rollout import run_episode  # noqa: E402
from demoforge.evaluators.sim_env import PLACEMENTS, DoorEnvConfig, make_door_env  # noqa: E402


class OpenLoop:
    """Replays a fixed (T, 7) action sequence, holding the last action."""

    name = "open-loop"

    def __init__(self, actions: np.ndarray):
        self.actions, self.t = actions, 0

    def reset(self, env) -> None:
        self.t = 0

    def act(self, observation: dict) -> np.ndarray:
        action = self.actions[min(self.t, len(self.actions) - 1)]
        self.t += 1
        return action


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--placement", default="wide", choices=list(PLACEMENTS))
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=1000)
    parser.add_argument("--max-steps", type=int, default=200)
    args = parser.parse_args()
    cfg = DoorEnvConfig(cameras=(), placement=args.placement)
    env = make_door_env(cfg)
    seeds = range(args.seed, args.seed + args.episodes)
    expert = [run_episode(env, cfg, DoorExpert(), s, args.max_steps, settle_steps=1) for s in seeds]
    wins = sum(r.success for r in expert)
    print(f"{args.placement}: expert {wins}/{args.episodes} = {wins / args.episodes:.0%}")
    print(f"  expert failed seeds: {[r.seed for r in expert if not r.success]}")
    blind, tries = 0, 0
    for source in seeds[:2]:
        memorised = run_episode(env, cfg, DoorExpert(), source, args.max_steps, settle_steps=30)
        for s in seeds[2:]:
            blind += run_episode(
                env, cfg, OpenLoop(memorised.actions), s, args.max_steps, 1
            ).success
            tries += 1
    print(f"  blind open-loop replay {blind}/{tries} = {blind / max(tries, 1):.0%}")


if __name__ == "__main__":
    main()
