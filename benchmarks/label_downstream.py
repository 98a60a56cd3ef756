"""Labels judged by the policies trained on them (UniPi's setting in miniature): (a) annotated
episodes only, (b) annotated + IDM-labeled, (c) every episode with true actions; the same
``door-state`` recipe, scored in simulation on the same seeds, with Wilson intervals, paired
McNemar tests and label usefulness (b - a) / (c - a). Writes the table to
docs/results/label_downstream.md with the commit and the machine.

    python benchmarks/label_downstream.py [--seeds 60] [--annotated 10] [--eval-seeds 30]
                                          [--out runs/bench/label_downstream]
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("MUJOCO_GL", "egl")

from benchmarks.results import machine_line, write_result  # noqa: E402
from demoforge.pipelines.label.downstream import ARMS, DownstreamConfig, run_downstream  # noqa: E402


def table(result) -> list[str]:
    lines = ["| arm | trained on | success | Wilson 95% |", "|---|---|---|---|"]
    for arm, s in result.sims.items():
        name = ARMS[arm]
        low, high = s["success_rate_wilson95"]
        lines.append(
            f"| ({arm}) | {name} | {s['successes']}/{s['episodes']} | {low:.0%}-{high:.0%} |"
        )
    lines += ["", "| pair | difference (Newcombe 95%) | only first / only second | McNemar p |"]
    lines.append("|---|---|---|---|")
    for pair, c in result.comparisons.items():
        low, high = c["difference_newcombe95"]
        lines.append(
            f"| {pair} | {c['difference']:+.0%} ({low:+.0%}..{high:+.0%}) | "
            f"{c['discordant']['only_a']} / {c['discordant']['only_b']} | {c['mcnemar_exact_p']:.3g} |"
        )
    u = result.usefulness
    lines += [
        "",
        f"label usefulness (b - a) / (c - a) = {'n/a (c = a)' if u is None else f'{u:.2f}'}",
    ]
    return lines


def label_lines(score: dict, sim_score: dict | None) -> list[str]:
    r2 = ", ".join(f"{k} {v:.2f}" for k, v in score["r2"].items() if v is not None)
    d = score["diagnostics"]
    lines = [
        f"labels of {score['episodes']} held-out episodes: R2 {r2}",
        f"arm MSE approach {d['approach/arm_mse']:.3g}, grasp {d['grasp/arm_mse']:.3g}; "
        f"gripper switch offset mean {d['gripper_switch/offset_frames']} frames "
        f"(max |offset| {d['gripper_switch_abs_offset_max']}), labels never closing in "
        f"{d['gripper_never_closed_episodes']} episodes",
    ]
    if sim_score:
        sim = sim_score["sim"]
        lines.append(
            f"in simulation on {sim['episodes']} of them: "
            + ", ".join(
                f"{kind} {sim[kind]['successes']}/{sim['episodes']}"
                for kind in ("labeled", "follow", "true", "zero")
            )
            + " (labeled: replayed open-loop; follow: the IDM executes the video closed-loop)"
        )
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=60)
    parser.add_argument("--annotated", type=int, default=10)
    parser.add_argument("--eval-seeds", type=int, default=30)
    parser.add_argument("--idm-steps", type=int, default=1500)
    parser.add_argument("--out", type=Path, default=Path("runs/bench/label_downstream"))
    args = parser.parse_args()
    cfg = DownstreamConfig(
        out=args.out,
        seeds=args.seeds,
        annotated=args.annotated,
        eval_seeds=args.eval_seeds,
        idm_steps=args.idm_steps,
    )
    result = run_downstream(cfg)
    lines = [
        f"{result.recorded.describe()}: {result.recorded.episodes} expert episodes with video "
        f"(wide placement), {len(result.annotated)} annotated, recipe {cfg.preset}, "
        f"{cfg.eval_seeds} sim seeds from {cfg.eval_seed}",
        "",
        *label_lines(result.label_score, result.sim_score),
        "",
        *table(result),
    ]
    print("\n".join(lines))
    print(f"wrote {write_result('label_downstream', lines)} ({machine_line()})")


if __name__ == "__main__":
    main()
