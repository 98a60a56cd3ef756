"""lerobot-train on a state-only dataset: LeRobot's own dataset path against the same training
with its items cached in memory (``pipelines.machinery.cached_items``), in the same run.
Both runs use one thread and the same seed; their checkpoints must be byte-identical.

    python benchmarks/train_items.py [--episodes 20] [--steps 500] [--preset door-state]
"""

from __future__ import annotations

import argparse
import hashlib
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.results import write_result  # noqa: E402
from demoforge.evaluators.sim_env import DoorEnvConfig  # noqa: E402
from demoforge.pipelines.augment import AugmentConfig, augment  # noqa: E402
from demoforge.pipelines.collect import CollectConfig, collect  # noqa: E402
from demoforge.pipelines.train import TrainConfig, train_policy  # noqa: E402


def timed_training(cfg: TrainConfig) -> tuple[float, str]:
    """(seconds, sha256 of model.safetensors) of one training."""
    start = time.perf_counter()
    checkpoint = train_policy(cfg)
    seconds = time.perf_counter() - start
    return seconds, hashlib.sha256((checkpoint / "model.safetensors").read_bytes()).hexdigest()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--steps", type=int, default=500)
    parser.add_argument("--preset", default="door-state")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(dir="runs") as tmp:
        root = Path(tmp)
        recorded = collect(
            CollectConfig(root / "door", args.episodes, env=DoorEnvConfig(cameras=()))
        )
        data = root / "state"
        augment(AugmentConfig(recorded.out, data, as_environment_state=True, videos=False))
        runs = {}
        for name, cached in (("lerobot dataset", False), ("items cached", True)):
            cfg = TrainConfig(data, root / name, preset=args.preset, steps=args.steps,
                              cache_items=cached)  # fmt: skip
            runs[name] = timed_training(cfg)
    (plain, plain_hash), (fast, fast_hash) = runs.values()
    lines = [
        f"{args.steps} steps of `{args.preset}` on {args.episodes} episodes, one thread, "
        "start-up included.",
        "",
        "| dataset path | seconds | steps/s |",
        "|---|---|---|",
        *(f"| {name} | {s:.1f} | {args.steps / s:.1f} |" for name, (s, _) in runs.items()),
        "",
        f"ratio {plain / fast:.2f}x; checkpoints identical: {plain_hash == fast_hash}",
    ]
    print("\n".join(lines))
    print(f"wrote {write_result('train_items', lines)}")


if __name__ == "__main__":
    main()
