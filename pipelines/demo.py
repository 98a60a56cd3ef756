"""``demoforge demo``: every pipeline on the embedded Door dataset, ending with a table."""

from __future__ import annotations

import shutil
import time
from dataclasses import dataclass
from pathlib import Path

from rich.table import Table

from evaluators.sim_env import DoorEnvConfig
from pipelines.augment import AugmentConfig, augment
from pipelines.collect import CollectConfig, collect
from pipelines.progress import console, wide_console
from pipelines.query import format_table, query
from pipelines.shards import ExecutorConfig
from pipelines.view import Sink, view_dataset

ACT_STEPS = 600  # lerobot-train steps of the demo's tiny ACT (about 3 minutes on 2 cores)


@dataclass
class StageResult:
    stage: str
    path: Path
    figure: str
    seconds: float


class Stages:
    """The demo's results; each stage is timed from the end of the one before."""

    def __init__(self) -> None:
        self.results: list[StageResult] = []
        self._start = time.perf_counter()

    def done(self, stage: str, path: Path, figure: str) -> None:
        now = time.perf_counter()
        self.results.append(StageResult(stage, Path(path), figure, now - self._start))
        self._start = now


def run_demo(
    out: Path, episodes: int = 20, workers: int = 2, overwrite: bool = True
) -> list[StageResult]:
    from pipelines.cli import augment_with_progress, collect_with_progress

    out = Path(out)
    if out.exists() and overwrite:
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    stages = Stages()
    cfg = CollectConfig(
        out=out / "door_demo",
        episodes=episodes,
        seed=0,
        env=DoorEnvConfig(),
        executor=ExecutorConfig(workers=workers),
    )
    report = collect_with_progress(cfg, collect)
    stages.done(
        "collect",
        report.out,
        f"expert success {report.success_rate:.0%} ({report.successes}/{report.episodes}), {report.frames} frames",
    )

    augmented = augment_with_progress(
        AugmentConfig(
            source=report.out,
            out=out / "door_demo_handles",
            concat_state=True,
            executor=ExecutorConfig(workers=workers),
        ),
        augment,
    )
    error = augmented.max_eef_error
    stages.done(
        "augment",
        augmented.out,
        f"+11 handle dims (state 16 -> 27), max eef replay error {error:.1e} m",
    )

    rrd = out / "door_demo_handles_episode0.rrd"
    rows = view_dataset(augmented.out, 0, Sink(rrd=rrd))
    stages.done("view", rrd, f"{len(rows)} Rerun entities, {max(rows.values())} frames")

    table = query(
        [augmented.out],
        "SELECT count(*) AS episodes FROM (SELECT episode_index FROM frames GROUP BY ALL "
        'HAVING max("observation.door_openness") >= 0.9)',
    )
    opened = table.column("episodes")[0].as_py()
    by_success = query(
        [augmented.out],
        "SELECT success, count(*) AS episodes, avg(length) AS mean_length FROM episodes GROUP BY 1",
    )
    console.print("query: SELECT success, count(*), avg(length) FROM episodes GROUP BY 1")
    console.print(format_table(by_success, "table"), markup=False)
    stages.done(
        "query", augmented.out, f"{opened}/{report.episodes} episodes reach 90% openness (DuckDB)"
    )

    evaluate_stages(stages, out, report.out, episodes, workers)
    print_summary(stages.results)
    return stages.results


def _sim_figure(summary: dict) -> str:
    low, high = summary["success_rate_wilson95"]
    return (
        f"success {summary['successes']}/{summary['episodes']} = {summary['success_rate']:.0%} "
        f"(Wilson 95% {low:.0%}-{high:.0%})"
    )


def evaluate_stages(stages: Stages, out: Path, dataset: Path, episodes: int, workers: int) -> None:
    """Expert and zero policy in simulation, the expert offline on held-out episodes, a tiny
    LeRobot ACT trained on the rest and scored both ways, and a paired comparison."""
    from pipelines.cli import eval_sim_with_progress
    from pipelines.evaluate import (
        OfflineEvalConfig,
        SimEvalConfig,
        compare_runs,
        eval_offline,
        eval_sim,
    )
    from pipelines.train import TrainConfig, train_policy

    held_out = list(range(max(episodes - 4, 1), episodes))
    runs = out / "eval"
    for policy, n, steps in (("expert", 20, 200), ("zero", 10, 100)):
        cfg = SimEvalConfig(
            policy=policy, out=runs / f"sim_{policy}", episodes=n, max_steps=steps, workers=workers
        )
        summary = eval_sim_with_progress(cfg, eval_sim)
        stages.done(f"eval sim {policy}", cfg.out, _sim_figure(summary))
    compared = compare_runs(runs / "sim_expert", runs / "sim_zero")
    low, high = compared["difference_newcombe95"]
    stages.done(
        "eval compare",
        runs,
        f"expert - zero = {compared['difference']:+.0%} (95% {low:+.0%}..{high:+.0%}), "
        f"McNemar p = {compared['mcnemar_exact_p']:.2g} on {compared['shared_seeds']} shared seeds",
    )
    offline = eval_offline(
        OfflineEvalConfig(
            policy="expert", dataset=dataset, out=runs / "offline_expert", episodes=held_out
        )
    )
    stages.done(
        "eval offline expert",
        runs / "offline_expert",
        f"action MSE {offline['mse_mean']:.1e}, gripper acc {offline['gripper_accuracy']:.0%} on episodes {held_out[0]}-{held_out[-1]}",
    )
    train_episodes = [e for e in range(episodes) if e not in held_out]
    with console.status(f"lerobot-train: tiny ACT, {ACT_STEPS} steps"):
        ckpt = train_policy(
            TrainConfig(
                dataset=dataset, out=out / "act_tiny", steps=ACT_STEPS, episodes=train_episodes
            )
        )
    stages.done(
        "train act (lerobot-train)",
        ckpt,
        f"tiny ACT, {ACT_STEPS} steps on episodes 0-{train_episodes[-1]}, state + agentview",
    )
    cfg = SimEvalConfig(
        policy=f"lerobot:{ckpt}", out=runs / "sim_act", episodes=10, max_steps=200, workers=workers
    )
    summary = eval_sim_with_progress(cfg, eval_sim)
    act_offline = eval_offline(
        OfflineEvalConfig(
            policy=f"lerobot:{ckpt}", dataset=dataset, out=runs / "offline_act", episodes=held_out
        )
    )
    stages.done(
        "eval act",
        runs / "sim_act",
        _sim_figure(summary) + f"; offline action MSE {act_offline['mse_mean']:.3f}",
    )


def print_summary(results: list[StageResult]) -> None:
    table = Table(title="demoforge demo")
    for column in ("stage", "wrote", "key figure", "time"):
        table.add_column(column)
    for r in results:
        table.add_row(r.stage, str(r.path), r.figure, f"{r.seconds:.0f} s")
    wide_console.print(table)
