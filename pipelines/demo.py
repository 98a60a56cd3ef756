"""``demoforge demo``: every pipeline on the embedded Door dataset, ending with a table.

The dataset is collected with the wide door placement (a policy blind to the door cannot
memorise where it is) and with frames recorded after the door opens, so that 4.5 s track clips
exist. The stages: collect, augment, view, query, the expert and the zero policy in simulation
and offline, point tracks against simulator ground truth, and whether the data changes a
policy (``pipelines.label.downstream``): the handle-feature ablation (the same small LeRobot
ACT trained by lerobot-train with and without the handle features, scored on the same seeds),
inverse-dynamics labels judged by the policy trained on them, and the labeled videos executed
by the IDM closed-loop.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

from rich.table import Table

from demoforge.evaluators.sim_env import DoorEnvConfig
from demoforge.pipelines.augment import AugmentConfig, augment
from demoforge.pipelines.collect import CollectConfig, collect
from demoforge.pipelines.evaluate import (
    OfflineEvalConfig,
    SimEvalConfig,
    compare_runs,
    eval_offline,
    eval_sim,
)
from demoforge.pipelines.machinery.atomic import (
    OWNER_FILE,
    NotOursError,
    OutputExistsError,
    claim,
    owner,
    remove_owned,
)
from demoforge.pipelines.machinery.guard import output_lock
from demoforge.pipelines.machinery.progress import console, run_with_progress, wide_console
from demoforge.pipelines.machinery.shards import ExecutorConfig
from demoforge.pipelines.query import format_table, query
from demoforge.pipelines.view import Sink, view_dataset

PLACEMENT = "wide"
SETTLE_STEPS = 40  # frames recorded after success: ~100-frame (5 s) episodes at 20 Hz
# a failed expert episode of the demo dataset is cut here (it is kept, and counted by the card)
COLLECT_MAX_FRAMES = 150
POLICY_SEEDS = 60  # expert seeds recorded for the policies (failures dropped)
POLICY_IMAGE_SIZE = 48  # their video
# The IDM's input: on the same 17 held-out episodes, 32 px labeled with R2 mean 0.67 against
# 0.70 at 48 px, and trained 2.5x faster (201 against 499 s, docs/labeling.md)
IDM_IMAGE_SIZE = 32
# The IDM's camera: the wrist camera shows the fingers. IDMs trained on the same 10 annotated
# episodes labeled 17 held-out ones with R2 0.69 mean, 0.94 on the gripper (wrist) against
# 0.54 and 0.61 (agentview) (docs/labeling.md).
POLICY_CAMERA = "robot0_eye_in_hand"
ANNOTATED = 10  # of them, the episodes that keep their actions for the IDM and arm (a)
IDM_STEPS = 1000  # validation R2 on the demo data: 0.39-0.93 at 750, 0.49-0.93 at 1125 steps
# a failed expert episode runs to this many frames and is dropped; the kept ones end within
# about 70 (successes take ~50 steps at the wide placement, then 10 settle frames)
POLICY_MAX_FRAMES = 150
FOLLOW_EPISODES = 3  # labeled episodes also replayed open-loop and followed in simulation
POLICY_EVAL_SEEDS = 25  # sim seeds shared by every policy
# Steps per scored episode: 42 of the 43 successes of the four policies in a demo run of
# 2026-12-20 took 45-64 steps (one 122), so most of a longer limit is spent on failed episodes
POLICY_EVAL_STEPS = 120
TRACK_EPISODES = [0, 1, 2]
CABINET_EPISODES = 4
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
    out: Path, episodes: int, workers: int = 2, overwrite: bool = True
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
        track_stage(stages, out, dataset, executor)
        cabinet_row(stages, out, executor)
        policy_stages(stages, out, executor)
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
        max_steps=COLLECT_MAX_FRAMES,
        settle_steps=SETTLE_STEPS,
        env=DoorEnvConfig(placement=PLACEMENT),
        executor=executor,
    )
    report = run_with_progress("collect", episodes, lambda tick: collect(cfg, on_episodes=tick))
    stages.done(
        "collect",
        report.out,
        f"{report.describe()}, {report.frames} frames, {PLACEMENT} door placement",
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
    for policy, n, steps in (("expert", 10, 200), ("zero", 10, 100)):
        cfg = SimEvalConfig(
            policy=policy,
            out=runs / f"sim_{policy}",
            episodes=n,
            max_steps=steps,
            executor=ExecutorConfig(workers=workers),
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


def policy_stages(stages: Stages, out: Path, executor: ExecutorConfig) -> None:
    """Does the data change a policy? (``pipelines.label.downstream``): on one set of expert
    episodes with video, the ``door-state`` recipe trained with and without the handle
    features (the ablation), and on annotated / annotated + IDM-labeled / all true actions
    (label usefulness), all scored on the same wide-placement seeds; the labeled videos are
    also executed by the IDM closed-loop (follow)."""
    from demoforge.pipelines.label.downstream import ARMS, DownstreamConfig, run_downstream

    cfg = DownstreamConfig(
        out=out / "policy",
        seeds=POLICY_SEEDS,
        annotated=ANNOTATED,
        camera=POLICY_CAMERA,
        image_size=POLICY_IMAGE_SIZE,
        idm_image_size=IDM_IMAGE_SIZE,
        max_steps=POLICY_MAX_FRAMES,
        idm_steps=IDM_STEPS,
        follow_episodes=FOLLOW_EPISODES,
        eval_seeds=POLICY_EVAL_SEEDS,
        eval_max_steps=POLICY_EVAL_STEPS,
        executor=executor,
    )
    console.print("policy data: record, train the IDM, label, train four policies", style="bold")
    result = run_downstream(cfg, say=lambda line: console.print(line, markup=False))
    root = Path(cfg.out)
    stages.done(  # this row's time is the whole run: recording, IDM, labels, 4 trainings
        "policy data: record, IDM, train, eval", root / "videos", result.recorded.describe()
    )
    stages.done("label (IDM)", root / "label_score", _label_figure(result.label_score))
    if result.sim_score:
        stages.done(
            "label follow (IDM)", root / "label_score_sim", _follow_figure(result.sim_score)
        )
    for arm, summary in result.sims.items():
        stages.done(f"ACT {arm}: {ARMS[arm]}", root / f"sim_{arm}", _sim_figure(summary))
    stages.done(
        "ablation: handle features",
        root,
        _compare_figure(result.comparisons["c-blind"], "with handles", "blind"),
    )
    useful = result.usefulness
    stages.done(
        "label usefulness (b-a)/(c-a)",
        root,
        ("n/a (c = a)" if useful is None else f"{useful:.2f}")
        + "; "
        + _compare_figure(result.comparisons["b-a"], "b", "a"),
    )


def track_stage(stages: Stages, out: Path, dataset: Path, executor: ExecutorConfig) -> None:
    """Point tracks of 4.5 s clips of a few episodes, each backend against simulator ground
    truth (TAP-Vid AJ, delta_avg, OA)."""
    from demoforge.pipelines.track import TrackConfig, track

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


def cabinet_row(stages: Stages, out: Path, executor: ExecutorConfig) -> None:
    """The two-door cabinet (RoboCasa's HingeCabinet, our MJCF): expert episodes, augmented,
    and whether augment found each episode's own target door."""
    from demoforge.pipelines.cabinet import cabinet_stage

    result = cabinet_stage(out, episodes=CABINET_EPISODES, executor=executor)
    stages.done("cabinet (two doors)", result.augmented, result.figure())


def _label_figure(score: dict) -> str:
    r2 = [v for v in score["r2"].values() if v is not None]
    switch = score["diagnostics"]["gripper_switch/offset_frames"]
    return (
        f"labels of {score['episodes']} held-out episodes: R2 mean {score['r2_mean']:.2f} "
        f"(min {min(r2):.2f}), gripper accuracy {score['gripper_accuracy']:.0%}, gripper "
        f"switch {switch:+.1f} frames from the truth on average"
    )


def _follow_figure(score: dict) -> str:
    sim, n = score["sim"], score["sim"]["episodes"]
    ratio = sim.get("follow_over_true")
    return (
        f"video followed by the IDM {sim['follow']['successes']}/{n}"
        + (f" ({ratio:.2f}x the true actions)" if ratio is not None else "")
        + f"; labels replayed open-loop {sim['labeled']['successes']}/{n}, true actions "
        f"{sim['true']['successes']}/{n}, zero actions {sim['zero']['successes']}/{n}"
        + (
            f"; arm steered to the recorded poses {sim['steer']['successes']}/{n}"
            if "steer" in sim
            else ""
        )
    )


def print_summary(results: list[StageResult]) -> None:
    table = Table(title="demoforge demo")
    for column in ("stage", "wrote", "key figure", "time"):
        table.add_column(column)
    for r in results:
        table.add_row(r.stage, str(r.path), r.figure, f"{r.seconds:.0f} s")
    wide_console.print(table)
