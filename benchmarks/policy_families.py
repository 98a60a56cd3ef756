"""Policy families on Door at the same budget: with and without handle features, single-step
vs chunked execution, lerobot's ACT vs lerobot's diffusion policy; each trained by
lerobot-train on the same expert episodes (wide placement, failures dropped) and scored in
simulation on the same seeds, with Wilson intervals and McNemar against the first arm.
Writes the table to docs/results/policy_families.md with the commit and the machine.

    python benchmarks/policy_families.py [--seeds 60] [--eval-seeds 30] [--steps 1250]
                                         [--arms act-handles-1,act-blind-1,...] [--parallel 2]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("MUJOCO_GL", "egl")

from benchmarks.results import machine_line, write_result  # noqa: E402
from demoforge.evaluators.sim_env import DoorEnvConfig  # noqa: E402
from demoforge.pipelines.augment import AugmentConfig, augment  # noqa: E402
from demoforge.pipelines.collect import CollectConfig, collect  # noqa: E402
from demoforge.pipelines.evaluate import SimEvalConfig, compare_runs, eval_sim  # noqa: E402
from demoforge.pipelines.machinery.shards import ExecutorConfig  # noqa: E402
from demoforge.pipelines.train import TrainConfig, train_side_by_side  # noqa: E402

# A small U-Net and DDIM with 10 denoising steps: lerobot's defaults (down_dims 512-2048,
# 100 DDPM steps) take minutes per step budget and seconds per action on these CPUs.
DIFFUSION = {
    "down_dims": [64, 128, 256],
    "n_obs_steps": 2,
    "horizon": 16,
    "noise_scheduler_type": "DDIM",
    "num_inference_steps": 10,
    "optimizer_lr": 3e-4,
}


@dataclass(frozen=True)
class Arm:
    features: str  # the feature source written as observation.environment_state
    policy: str
    policy_kwargs: dict


ARMS = {
    "act-handles-1": Arm("handles", "act", {"n_action_steps": 1}),
    "act-blind-1": Arm("eef", "act", {"n_action_steps": 1}),
    "act-handles-10": Arm("handles", "act", {"n_action_steps": 10}),
    "act-blind-10": Arm("eef", "act", {"n_action_steps": 10}),
    "diffusion-handles-1": Arm("handles", "diffusion", {**DIFFUSION, "n_action_steps": 1}),
    "diffusion-blind-1": Arm("eef", "diffusion", {**DIFFUSION, "n_action_steps": 1}),
    "diffusion-handles-8": Arm("handles", "diffusion", {**DIFFUSION, "n_action_steps": 8}),
    "diffusion-blind-8": Arm("eef", "diffusion", {**DIFFUSION, "n_action_steps": 8}),
}


def datasets(out: Path, seeds: int, executor: ExecutorConfig) -> dict[str, Path]:
    """The expert dataset, once per feature source (as observation.environment_state)."""
    source = out / "door_state"
    if not source.exists():
        env = DoorEnvConfig(placement="wide", cameras=())
        collect(CollectConfig(source, seeds, 0, env=env, executor=executor, drop_failed=True))
    made = {}
    for features in {arm.features for arm in ARMS.values()}:
        made[features] = out / f"door_state_{features}"
        if not made[features].exists():
            augment(
                AugmentConfig(
                    source=source,
                    out=made[features],
                    feature_source=features,
                    as_environment_state=True,
                    videos=False,
                    executor=executor,
                )
            )
    return made


def training_key(cfg: TrainConfig) -> str:
    """Arms that differ only in ``n_action_steps`` train the same model (it is used only when
    the policy acts): they share one training."""
    kwargs = {k: v for k, v in cfg.policy_kwargs.items() if k != "n_action_steps"}
    return json.dumps([str(cfg.dataset), cfg.policy, cfg.steps, kwargs], sort_keys=True)


def with_action_steps(source: Path, out: Path, n_action_steps: int) -> Path:
    """A copy of the checkpoint folder ``source`` that executes ``n_action_steps`` actions per
    call (lerobot reads it from the checkpoint's config.json)."""
    if not out.exists():
        shutil.copytree(source, out)
        config = out / "pretrained_model" / "config.json"
        config.write_text(
            json.dumps({**json.loads(config.read_text()), "n_action_steps": n_action_steps})
        )
    return out / "pretrained_model"


def train_once(configs: dict[str, TrainConfig], parallel: int) -> dict[str, Path]:
    """One lerobot-train run per training key (``parallel`` at a time; a checkpoint already
    on disk is reused), then each arm's checkpoint with its own ``n_action_steps``."""
    first: dict[str, str] = {}
    for name, cfg in configs.items():
        first.setdefault(training_key(cfg), name)
    todo = [n for n in first.values() if not (configs[n].out / "pretrained_model").exists()]
    for start in range(0, len(todo), parallel):
        train_side_by_side({n: configs[n] for n in todo[start : start + parallel]})
    checkpoints = {}
    for name, cfg in configs.items():
        trained = configs[first[training_key(cfg)]].out
        steps = cfg.policy_kwargs["n_action_steps"]
        checkpoints[name] = (
            trained / "pretrained_model"
            if trained == cfg.out
            else with_action_steps(trained, cfg.out, steps)
        )
    return checkpoints


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=60)
    parser.add_argument("--eval-seeds", type=int, default=30)
    parser.add_argument("--steps", type=int, default=1250)
    parser.add_argument("--arms", default=",".join(ARMS))
    parser.add_argument("--parallel", type=int, default=2, help="trainings at once")
    parser.add_argument("--out", type=Path, default=Path("runs/bench/policy_families"))
    args = parser.parse_args()
    names = [a.strip() for a in args.arms.split(",") if a.strip()]
    executor = ExecutorConfig(workers=2)
    data = datasets(args.out, args.seeds, executor)
    configs = {
        name: TrainConfig(
            data[ARMS[name].features],
            args.out / f"ckpt_{name}",
            preset="door-state",
            policy=ARMS[name].policy,
            steps=args.steps,
            policy_kwargs=ARMS[name].policy_kwargs,
        )
        for name in names
    }
    checkpoints = train_once(configs, args.parallel)
    lines = [
        f"{args.seeds} expert seeds (wide placement, failures dropped), {args.steps} steps, "
        f"batch 64, one thread each; {args.eval_seeds} sim seeds from 1000",
        "",
        "| arm | policy | success | Wilson 95% | vs first arm (McNemar p) |",
        "|---|---|---|---|---|",
    ]
    for name in names:
        run = args.out / f"sim_{name}"
        summary = eval_sim(
            SimEvalConfig(
                policy=f"lerobot:{checkpoints[name]}",
                out=run,
                episodes=args.eval_seeds,
                max_steps=200,
                executor=ExecutorConfig(workers=2),
                placement="wide",
                dataset=data[ARMS[name].features],
            )
        )
        low, high = summary["success_rate_wilson95"]
        versus = ""
        if name != names[0]:
            c = compare_runs(run, args.out / f"sim_{names[0]}")
            versus = f"{c['difference']:+.0%} (p = {c['mcnemar_exact_p']:.3g})"
        lines.append(
            f"| {name} | {ARMS[name].policy} {ARMS[name].policy_kwargs} | "
            f"{summary['successes']}/{summary['episodes']} | {low:.0%}-{high:.0%} | {versus} |"
        )
        print(lines[-1], flush=True)
    print("\n".join(lines))
    print(f"wrote {write_result('policy_families', lines)} ({machine_line()})")


if __name__ == "__main__":
    main()
