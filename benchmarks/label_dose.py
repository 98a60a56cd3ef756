"""How good must IDM labels be for a policy to learn from them? Arm (b) of a label-downstream
run (``runs/demo/policy``, the demo's, by default) retrained with its labels moved toward the
truth: on every labeled episode, label(λ) = true + λ (label - true), so λ = 1 is (b)'s own
labels and λ = 0 the true actions of (c). Only the action column of (b)'s training set changes;
the recipe, training seed and sim seeds are the run's. Each λ's row gives the labels' R² per
dimension, the success with its Wilson interval, the paired test against the run's (a), (b)
and (c), and label usefulness (b(λ) - a) / (c - a).

An oracle diagnostic: it needs the true actions of the labeled episodes, which a labeling run
does not have. It tells which label R² the usefulness goal needs, not how to reach it.

    python benchmarks/label_dose.py [--run runs/demo/policy] [--lambdas 0.5,0.25]
                                    [--out runs/bench/label_dose]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("MUJOCO_GL", "egl")

from benchmarks.results import write_result  # noqa: E402
from demoforge.labelers.idm.metrics import action_metrics  # noqa: E402
from demoforge.pipelines.evaluate import SimEvalConfig, compare_runs, eval_sim  # noqa: E402
from demoforge.pipelines.label.downstream import label_usefulness  # noqa: E402
from demoforge.pipelines.machinery.dataset_io import (  # noqa: E402
    column_values,
    open_dataset,
    read_info,
    stored_columns,
    write_frames_dataset,
)
from demoforge.pipelines.machinery.lerobot_stats import compute_episodes_stats  # noqa: E402
from demoforge.pipelines.machinery.shards import ExecutorConfig  # noqa: E402
from demoforge.pipelines.train import TrainConfig, train_side_by_side  # noqa: E402


def all_frames(root: Path) -> pa.Table:
    """Every frame row of the dataset at ``root``, episode after episode, each by frame."""
    view = open_dataset(root)
    tables = view.episodes_frames(e.index for e in view.episodes)
    return pa.concat_tables([tables[e.index] for e in view.episodes])


def dosed_actions(labels: np.ndarray, true: np.ndarray, lam: float) -> np.ndarray:
    """labels, true: (N, A) float actions of the same frames. Returns (N, A)
    ``true + lam * (labels - true)``: the labels' error scaled by ``lam``."""
    return true + lam * (labels - true)


def write_with_actions(source: Path, out: Path, actions: np.ndarray) -> Path:
    """A copy of the video-free dataset at ``source`` at ``out`` with its ``action`` column
    replaced by ``actions`` (N, A), in the order of ``all_frames``, and every episode's stats
    recomputed by lerobot's rules."""
    view, frames = open_dataset(source), all_frames(source)
    info = read_info(source)
    column = pa.array(list(actions.astype(np.float32)), type=frames.schema.field("action").type)
    frames = frames.set_column(frames.column_names.index("action"), "action", column)
    numeric = [k for k in frames.column_names if info["features"][k]["dtype"] != "string"]
    lengths = [e.length for e in view.episodes]
    stats = stored_columns(
        compute_episodes_stats(
            {k: column_values(frames[k]) for k in numeric}, lengths, info["features"]
        )
    )
    episodes = [{"tasks": e.tasks, "length": e.length} for e in view.episodes]
    shutil.rmtree(out, ignore_errors=True)
    write_frames_dataset(out, info, view.tasks, frames, episodes, stats)
    return out


def labeled_rows(frames: pa.Table, annotated: int) -> np.ndarray:
    """(N,) bool: the frames of the labeled episodes (index ``annotated`` and after)."""
    return frames["episode_index"].to_numpy() >= annotated


def run_eval_settings(run: Path) -> dict:
    """The sim settings of the run's arm (b), from its summary: seeds, steps and placement."""
    summary = json.loads((run / "sim_b" / "summary.json").read_text())
    seeds = summary["seeds"]
    if seeds != list(range(seeds[0], seeds[0] + len(seeds))):
        raise SystemExit(f"{run}/sim_b: seeds are not consecutive: {seeds}")
    env = summary["env"]
    return {"episodes": len(seeds), "seed": seeds[0], "max_steps": env["max_steps"],
            "placement": env["placement"], "env": env["name"]}  # fmt: skip


def train_and_score(run: Path, out: Path, data: dict[str, Path]) -> dict[str, Path]:
    """The door-state recipe on each dataset of ``data`` (name -> path), side by side, each
    scored with the run's sim settings; returns name -> its eval run folder."""
    checkpoints = train_side_by_side(
        {name: TrainConfig(path, out / f"act_{name}", preset="door-state")
         for name, path in data.items()}
    )  # fmt: skip
    settings = run_eval_settings(run)
    folders = {}
    for name, path in data.items():
        folders[name] = out / f"sim_{name}"
        shutil.rmtree(folders[name], ignore_errors=True)
        eval_sim(
            SimEvalConfig(
                policy=f"lerobot:{checkpoints[name]}",
                out=folders[name],
                dataset=path,
                executor=ExecutorConfig(workers=2),
                **settings,
            )
        )
    return folders


def row(name: str, r2: dict, sim: Path, run: Path, rates: dict[str, float]) -> str:
    """One table row: λ, label R² per dimension and mean, success, Wilson, tests, usefulness."""
    summary = json.loads((sim / "summary.json").read_text())
    low, high = summary["success_rate_wilson95"]
    tests = []
    for arm in "abc":
        c = compare_runs(sim, run / f"sim_{arm}")
        tests.append(f"{c['discordant']['only_a']}/{c['discordant']['only_b']}, "
                     f"p {c['mcnemar_exact_p']:.2g}")  # fmt: skip
    useful = label_usefulness(rates["a"], summary["success_rate"], rates["c"])
    dims = " ".join(f"{v:.2f}" for v in r2["r2"].values() if v is not None)
    return (
        f"| {name} | {dims} | {r2['r2_mean']:.2f} | {summary['successes']}/{summary['episodes']} "
        f"| {low:.0%}-{high:.0%} | {' | '.join(tests)} | "
        f"{'n/a' if useful is None else f'{useful:.2f}'} |"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, default=Path("runs/demo/policy"))
    parser.add_argument("--lambdas", default="0.5,0.25", help="label error scales to train on")
    parser.add_argument("--annotated", type=int, default=10, help="the run's annotated episodes")
    parser.add_argument("--out", type=Path, default=Path("runs/bench/label_dose"))
    args = parser.parse_args()
    run, out = args.run, args.out
    out.mkdir(parents=True, exist_ok=True)
    labeled, truth = all_frames(run / "state_labeled"), all_frames(run / "state_true")
    if not np.array_equal(column_values(labeled["index"]), column_values(truth["index"])):
        raise SystemExit(f"{run}: state_labeled and state_true do not hold the same frames")
    labels, true = column_values(labeled["action"]), column_values(truth["action"])
    rows = labeled_rows(labeled, args.annotated)
    names = open_dataset(run / "state_true").names("action")
    data, scores = {}, {}
    for lam in [float(x) for x in args.lambdas.split(",")]:
        actions = np.where(rows[:, None], dosed_actions(labels, true, lam), true)
        tag = f"lambda{lam:g}"
        scores[tag] = action_metrics(actions[rows], true[rows], names)
        data[tag] = write_with_actions(run / "state_labeled", out / f"state_{tag}", actions)
    sims = train_and_score(run, out, data)
    rates = {
        arm: json.loads((run / f"sim_{arm}" / "summary.json").read_text())["success_rate"]
        for arm in "abc"
    }
    own = action_metrics(labels[rows], true[rows], names)
    header = " ".join(n.replace("delta_eef_", "") for n in names)
    lines = [
        f"Run {run}: arms a {rates['a']:.0%}, b {rates['b']:.0%}, c {rates['c']:.0%} on its sim "
        f"seeds; {int(rows.sum())} labeled frames. Tests: only this row / only the arm, McNemar.",
        "",
        f"| labels | R² ({header}) | mean | success | Wilson 95% | vs a | vs b | vs c | usefulness |",
        "|---|---|---|---|---|---|---|---|---|",
        row("λ = 1 (the run's arm b)", own, run / "sim_b", run, rates),
        *(row(f"λ = {t[6:]} (trained here)", scores[t], sims[t], run, rates) for t in scores),
    ]
    print("\n".join(lines))
    print(f"wrote {write_result('label_dose', lines)}")


if __name__ == "__main__":
    main()
