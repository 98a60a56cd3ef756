"""``demoforge demo``: every pipeline on the embedded Door dataset, ending with a table.

The dataset is collected with the wide door placement (a policy blind to the door cannot
memorise where it is) and with frames recorded after the door opens, so that 4.5 s track clips
exist. The stages: collect, augment, view, query, the expert and the zero policy in simulation
and offline, the handle-feature ablation (the same tiny LeRobot ACT trained by lerobot-train
with and without the handle features, scored on the same seeds), point tracks against
simulator ground truth, and inverse-dynamics labels of action-free episodes.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

from rich.table import Table

from evaluators.sim_env import DoorEnvConfig
from pipelines.atomic import (
    OWNER_FILE,
    NotOursError,
    OutputExistsError,
    claim,
    owner,
    remove_owned,
)
from pipelines.augment import AugmentConfig, augment
from pipelines.collect import CollectConfig, collect
from pipelines.evaluate import (
    OfflineEvalConfig,
    SimEvalConfig,
    compare_runs,
    eval_offline,
    eval_sim,
)
from pipelines.guard import output_lock
from pipelines.progress import console, run_with_progress, wide_console
from pipelines.query import format_table, query
from pipelines.shards import ExecutorConfig
from pipelines.view import Sink, view_dataset

PLACEMENT = "wide"
SETTLE_STEPS = 40  # frames recorded after success: ~100-frame (5 s) episodes at 20 Hz
ACT_STEPS = 1500  # lerobot-train steps of each ablation policy (about 30 s each here)
ABLATION_EPISODES = 20  # sim seeds shared by both ablation policies
TRACK_EPISODES = [0, 1, 2]
DEMO_MARK = "demoforge demo"  # the owner marker's fingerprint in a demo folder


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
        console.print(f"[bold]{stage}[/]: ", figure, sep="", highlight=False)


def run_demo(
    out: Path, episodes: int = 16, workers: int = 2, overwrite: bool = True
) -> list[StageResult]:
    """Run every stage into ``out``: a new folder, or (``overwrite``) one an earlier demo made;
    any other existing folder is refused, never deleted."""
    out = Path(out)
    with output_lock(out):
        prepare_demo_folder(out, overwrite)
        stages = Stages()
        executor = ExecutorConfig(workers=workers)
        dataset = collect_stage(stages, out, episodes, executor)
        augmented = dataset_stages(stages, out, dataset, executor)
        held_out = list(range(max(episodes - 4, 1), episodes))
        evaluate_stages(stages, out, augmented, held_out, workers)
        ablation_stages(stages, out, dataset, held_out, executor)
        track_stage(stages, out, dataset, executor)
        label_demo_stage(stages, out, dataset, workers)
    print_summary(stages.results)
    return stages.results


def prepare_demo_folder(out: Path, overwrite: bool) -> None:
    """Create ``out`` with the demo's owner marker; an existing one is replaced only when an
    earlier demo made it (its marker says so) and ``overwrite`` is set."""
    if out.exists() or out.is_symlink():
        made = owner(out)
        if made is None or made.get("fingerprint") != DEMO_MARK:
            raise NotOursError(
                f"{out} exists and was not made by demoforge demo (no demo {OWNER_FILE}); "
                "it is left as it is: choose another --out"
            )
        if not overwrite:
            raise OutputExistsError(f"{out} holds an earlier demo; pass --overwrite to replace it")
        remove_owned(out, "an earlier demo")
    claim(out, DEMO_MARK)


def collect_stage(stages: Stages, out: Path, episodes: int, executor: ExecutorConfig) -> Path:
    cfg = CollectConfig(
        out=out / "door_demo",
        episodes=episodes,
        seed=0,
        settle_steps=SETTLE_STEPS,
        env=DoorEnvConfig(placement=PLACEMENT),
        executor=executor,
    )
    report = run_with_progress("collect", episodes, lambda tick: collect(cfg, on_episodes=tick))
    stages.done(
        "collect",
        report.out,
        f"expert success {report.success_rate:.0%} ({report.successes}/{report.episodes}), "
        f"{report.frames} frames, {PLACEMENT} door placement",
    )
    return report.out


def dataset_stages(stages: Stages, out: Path, dataset: Path, executor: ExecutorConfig) -> Path:
    """augment (27-d state), a Rerun recording of episode 0, DuckDB over the result."""
    cfg = AugmentConfig(
        source=dataset, out=out / "door_demo_handles", concat_state=True, executor=executor
    )
    total = len(list(dataset.glob("extras/episode_*")))
    report = run_with_progress("augment", total, lambda tick: augment(cfg, on_episodes=tick))
    stages.done(
        "augment",
        report.out,
        f"+11 handle dims (state 16 -> 27), max eef replay error {report.max_eef_error:.1e} m",
    )
    rrd = out / "door_demo_handles_episode0.rrd"
    rows = view_dataset(report.out, 0, Sink(rrd=rrd))
    stages.done("view", rrd, f"{len(rows)} Rerun entities, {max(rows.values())} frames")
    opened = query(
        [report.out],
        "SELECT count(*) AS episodes FROM (SELECT episode_index FROM frames GROUP BY ALL "
        'HAVING max("observation.door_openness") >= 0.9)',
    ).column("episodes")[0]
    by_success = query(
        [report.out],
        "SELECT success, count(*) AS episodes, avg(length) AS mean_length FROM episodes GROUP BY 1",
    )
    console.print("query: SELECT success, count(*), avg(length) FROM episodes GROUP BY 1")
    console.print(format_table(by_success, "table"), markup=False)
    stages.done("query", report.out, f"{opened} of {total} episodes reach 90% openness (DuckDB)")
    return report.out


def _sim(cfg: SimEvalConfig) -> dict:
    return run_with_progress(
        f"eval {cfg.policy}", cfg.episodes, lambda tick: eval_sim(cfg, on_episodes=tick)
    )


def _sim_figure(summary: dict) -> str:
    low, high = summary["success_rate_wilson95"]
    progress = summary.get("progress", {})
    closest = progress.get("min_handle_distance_m_median")
    extra = f", median closest approach {closest * 100:.1f} cm" if closest is not None else ""
    return (
        f"success {summary['successes']}/{summary['episodes']} = {summary['success_rate']:.0%} "
        f"(Wilson 95% {low:.0%}-{high:.0%}){extra}"
    )


def _compare_figure(compared: dict, a: str, b: str) -> str:
    low, high = compared["difference_newcombe95"]
    return (
        f"{a} - {b} = {compared['difference']:+.0%} (Newcombe 95% {low:+.0%}..{high:+.0%}), "
        f"exact McNemar p = {compared['mcnemar_exact_p']:.2g} on {compared['shared_seeds']} seeds"
    )


def _offline_figure(summary: dict) -> str:
    one_step = summary["errors"]["one_step"]
    baseline = summary["baseline_constant"]
    return (
        f"one-step nMSE {one_step['nmse_mean']:.3g} (constant baseline "
        f"{baseline['nmse_mean']:.3g}), gripper balanced acc "
        f"{one_step['gripper_balanced_accuracy']:.0%} (baseline "
        f"{baseline['gripper_balanced_accuracy']:.0%})"
    )


def evaluate_stages(
    stages: Stages, out: Path, dataset: Path, held_out: list[int], workers: int
) -> None:
    """The expert and the zero policy in simulation and their paired comparison; the expert
    offline on held-out episodes."""
    runs = out / "eval"
    for policy, n, steps in (("expert", 20, 200), ("zero", 10, 100)):
        cfg = SimEvalConfig(
            policy=policy,
            out=runs / f"sim_{policy}",
            episodes=n,
            max_steps=steps,
            workers=workers,
            placement=PLACEMENT,
        )
        stages.done(f"eval sim {policy}", cfg.out, _sim_figure(_sim(cfg)))
    compared = compare_runs(runs / "sim_expert", runs / "sim_zero")
    stages.done("eval compare", runs, _compare_figure(compared, "expert", "zero"))
    offline = eval_offline(
        OfflineEvalConfig(
            policy="expert", dataset=dataset, out=runs / "offline_expert", episodes=held_out
        )
    )
    stages.done("eval offline expert", runs / "offline_expert", _offline_figure(offline))


def ablation_stages(
    stages: Stages, out: Path, dataset: Path, held_out: list[int], executor: ExecutorConfig
) -> None:
    """The same tiny ACT, trained by lerobot-train with the same budget and seed on the same
    episodes, once with the 11 handle features as observation.environment_state and once with
    the end-effector position there instead (no door information), scored on the same seeds."""
    from pipelines.train import TrainConfig, train_policy

    runs, train_episodes = out / "eval", [e for e in range(held_out[0])]
    summaries = {}
    for arm, source in (("handles", "handles"), ("blind", "eef")):
        arm_dataset = out / f"door_demo_{arm}_state"
        augment(
            AugmentConfig(
                source=dataset,
                out=arm_dataset,
                feature_source=source,
                as_environment_state=True,
                videos=False,
                executor=executor,
            )
        )
        with console.status(f"lerobot-train: tiny ACT ({arm}), {ACT_STEPS} steps"):
            ckpt = train_policy(
                TrainConfig(
                    arm_dataset, out / f"act_{arm}", steps=ACT_STEPS, episodes=train_episodes
                )
            )
        cfg = SimEvalConfig(
            policy=f"lerobot:{ckpt}",
            out=runs / f"sim_act_{arm}",
            episodes=ABLATION_EPISODES,
            max_steps=200,
            workers=executor.workers,
            placement=PLACEMENT,
            dataset=arm_dataset,
        )
        summaries[arm] = _sim(cfg)
        offline = eval_offline(
            OfflineEvalConfig(f"lerobot:{ckpt}", arm_dataset, runs / f"offline_act_{arm}", held_out)
        )
        stages.done(
            f"ACT {arm} (lerobot-train)",
            cfg.out,
            _sim_figure(summaries[arm]) + "; offline " + _offline_figure(offline),
        )
    compared = compare_runs(runs / "sim_act_handles", runs / "sim_act_blind")
    stages.done(
        "ablation: handle features", runs, _compare_figure(compared, "with handles", "blind")
    )


def track_stage(stages: Stages, out: Path, dataset: Path, executor: ExecutorConfig) -> None:
    """Point tracks of 4.5 s clips of a few episodes, each backend against simulator ground
    truth (TAP-Vid AJ, delta_avg, OA)."""
    from pipelines.track import TrackConfig, track

    cfg = TrackConfig(
        dataset,
        out / "tracks",
        backends=("lk", "lk-anchored", "dis"),
        episodes=TRACK_EPISODES,
        executor=executor,
    )
    report = track(cfg)
    figures = ", ".join(
        f"{b} AJ {m['average_jaccard']:.3f} / d_avg {m['delta_avg']:.3f} / OA "
        f"{m['occlusion_accuracy']:.3f}"
        for b, m in report.metrics.items()
    )
    stages.done("track", cfg.out, f"{report.clips} clips x 400 points: {figures}")


def label_demo_stage(stages: Stages, out: Path, dataset: Path, workers: int) -> None:
    """Train the inverse-dynamics model, label held-out action-free episodes (in distribution
    and with a visual shift), score against the true actions and by re-execution."""
    from pipelines.label import LabelStageConfig, label_stage

    result = label_stage(LabelStageConfig(dataset=dataset, out=out / "label", workers=workers))
    for shift, score in result["scores"].items():
        stages.done(f"label ({shift})", out / "label" / f"score_{shift}", _label_figure(score))


def _label_figure(score: dict) -> str:
    r2 = score.get("r2_mean")
    sim = score.get("sim", {})
    parts = [f"R2 mean {r2:.2f}" if r2 is not None else "R2 n/a"]
    for name in ("labeled", "true", "zero"):
        if name in sim:
            parts.append(f"re-executed {name} actions {sim[name]['success_rate']:.0%}")
    return ", ".join(parts)


def print_summary(results: list[StageResult]) -> None:
    table = Table(title="demoforge demo")
    for column in ("stage", "wrote", "key figure", "time"):
        table.add_column(column)
    for r in results:
        table.add_row(r.stage, str(r.path), r.figure, f"{r.seconds:.0f} s")
    wide_console.print(table)
