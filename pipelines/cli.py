"""The ``demoforge`` command line: one subcommand per pipeline."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 (lerobot's default video codec): errors only
# our progress bars are rich's; silence the tqdm bars of lerobot and HF datasets underneath
os.environ.setdefault("TQDM_DISABLE", "1")

import logging  # noqa: E402

# lerobot logs a long traceback when torchcodec cannot load FFmpeg; we pick pyav explicitly.
logging.getLogger("lerobot.utils.import_utils").setLevel(logging.ERROR)

from pathlib import Path  # noqa: E402
from typing import Annotated  # noqa: E402

import typer  # noqa: E402

from pipelines import __version__  # noqa: E402
from pipelines.progress import console, progress_bar  # noqa: E402

app = typer.Typer(
    name="demoforge",
    help="Turn demonstrations and videos into training-ready LeRobot datasets, and score policies.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"demoforge {__version__}")
        raise typer.Exit()


@app.callback()
def main(
    version: Annotated[
        bool,
        typer.Option(
            "--version", callback=_version, is_eager=True, help="Print the version and exit."
        ),
    ] = False,
) -> None:
    """demoforge: dataset engineering and offline evaluation for robot learning."""


def _fail(message: str) -> None:
    console.print(f"[bold red]error:[/] {message}")
    raise typer.Exit(code=2)


def parse_cameras(text: str) -> tuple[str, ...]:
    return tuple(c.strip() for c in text.split(",") if c.strip())


@app.command()
def collect(
    out: Annotated[Path, typer.Option(help="Output dataset folder (must not exist).")],
    env: Annotated[
        str, typer.Option(help="Simulation task; only 'door' (robosuite Door, Panda).")
    ] = "door",
    episodes: Annotated[int, typer.Option(min=1, help="Number of episodes (one seed each).")] = 20,
    seed: Annotated[
        int, typer.Option(help="Seed of the first episode; episode i uses seed + i.")
    ] = 0,
    image_size: Annotated[
        int, typer.Option(min=16, help="Square camera resolution in pixels.")
    ] = 128,
    cameras: Annotated[
        str,
        typer.Option(help="Comma-separated robosuite cameras, e.g. agentview,robot0_eye_in_hand."),
    ] = "agentview",
    max_steps: Annotated[int, typer.Option(min=1, help="Frames per episode at most.")] = 300,
    use_latch: Annotated[
        bool, typer.Option(help="Use the Door's latch (the handle must be turned).")
    ] = False,
    workers: Annotated[int, typer.Option(min=1, help="Worker processes for simulation.")] = 1,
) -> None:
    """Record scripted-expert demonstrations of a door task as a LeRobot v3.0 dataset with
    RoboCasa-style extras/ (saved MuJoCo states, model XML, episode metadata) and a data card."""
    from evaluators.sim_env import SUPPORTED_ENVS, DoorEnvConfig
    from pipelines.atomic import OutputExistsError
    from pipelines.collect import CollectConfig
    from pipelines.collect import collect as run_collect

    if env not in SUPPORTED_ENVS:
        _fail(f"unknown env {env!r}; supported: {', '.join(SUPPORTED_ENVS)}")
    cfg = CollectConfig(
        out=out,
        episodes=episodes,
        seed=seed,
        max_steps=max_steps,
        workers=workers,
        env=DoorEnvConfig(
            cameras=parse_cameras(cameras), image_size=image_size, use_latch=use_latch
        ),
    )
    try:
        report = collect_with_progress(cfg, run_collect)
    except OutputExistsError as exc:
        _fail(str(exc))
    console.print(
        f"wrote {report.out}: {report.episodes} episodes, {report.frames} frames, "
        f"expert success {report.success_rate:.1%} ({report.successes}/{report.episodes})"
    )


def collect_with_progress(cfg, run_collect):
    with progress_bar() as bar:
        task = bar.add_task("collect", total=cfg.episodes, status="")
        successes = [0]

        def tick(rollout) -> None:
            successes[0] += int(rollout.success)
            bar.update(task, advance=1, status=f"success {successes[0]}")

        return run_collect(cfg, on_episode=tick)


@app.command()
def augment(
    source: Annotated[
        Path, typer.Argument(help="Input LeRobot dataset (v3.0 or v2.1) with extras/.")
    ],
    out: Annotated[Path, typer.Argument(help="Output dataset folder (v3.0; must not exist).")],
    concat_state: Annotated[
        bool, typer.Option(help="Also append the 11 handle values to observation.state.")
    ] = False,
    episodes: Annotated[str | None, typer.Option(help="Episodes to augment, e.g. 0,3,5-9.")] = None,
    workers: Annotated[int, typer.Option(min=1, help="Worker processes for replay.")] = 1,
    resume: Annotated[
        bool, typer.Option(help="Reuse finished episodes of an interrupted run.")
    ] = False,
    door_joint: Annotated[
        str | None, typer.Option(help="Door hinge joint name (overrides discovery).")
    ] = None,
    handle: Annotated[
        str | None, typer.Option(help="Handle site/body/geom name (overrides discovery).")
    ] = None,
    eef: Annotated[str | None, typer.Option(help="End-effector site/body name.")] = None,
) -> None:
    """Replay the saved MuJoCo states of every episode and write a new dataset with handle
    features: handle_pos, handle_to_eef_pos, door_openness, handle_xaxis, hinge_direction."""
    from extractors.episode_features import Overrides
    from pipelines.augment import AugmentConfig, parse_episode_spec
    from pipelines.augment import augment as run_augment

    cfg = AugmentConfig(
        source=source,
        out=out,
        concat_state=concat_state,
        episodes=parse_episode_spec(episodes),
        workers=workers,
        resume=resume,
        overrides=Overrides(door_joint=door_joint, handle=handle, eef=eef),
    )
    try:
        report = augment_with_progress(cfg, run_augment)
    except (ValueError, FileExistsError) as exc:
        _fail(str(exc))
    if report.skipped:
        console.print(f"{out} is complete already (--resume): nothing to do")
        return
    for warning in report.warnings:
        console.print(f"[yellow]warning:[/] {warning}")
    error = report.max_eef_error
    fidelity = f", max eef replay error {error:.2e} m" if error is not None else ""
    console.print(f"wrote {report.out}: {len(report.episodes)} episodes augmented{fidelity}")


def augment_with_progress(cfg, run_augment):
    from pipelines.dataset_io import open_dataset

    total = len(cfg.episodes) if cfg.episodes else len(open_dataset(cfg.source).episodes)
    with progress_bar() as bar:
        task = bar.add_task("augment", total=total, status="")
        return run_augment(
            cfg, on_episode=lambda ep: bar.update(task, advance=1, status=ep.target_door)
        )


@app.command()
def card(
    path: Annotated[Path, typer.Argument(help="Dataset folder.")],
    check: Annotated[
        bool, typer.Option(help="Only verify that README.md matches the data.")
    ] = False,
) -> None:
    """Regenerate a dataset's card (README.md) from its files and provenance, or check it."""
    from pipelines.cards import check_card, write_card
    from pipelines.dataset_io import DatasetError

    try:
        if check:
            diff = check_card(path)
            if diff:
                console.print(
                    f"card does not match the data in {path}:", style="bold red", markup=False
                )
                console.print("\n".join(diff[:40]), markup=False)
                raise typer.Exit(code=1)
            console.print(
                f"{path / 'README.md'} matches the data (figures recomputed from the data)",
                markup=False,
            )
            return
        console.print(f"wrote {write_card(path)}", markup=False)
    except (DatasetError, ValueError) as exc:
        _fail(str(exc))


@app.command()
def view(
    path: Annotated[
        Path, typer.Argument(help="A dataset folder (v3.0 or v2.1) or an eval run folder.")
    ],
    episode: Annotated[int, typer.Option(help="Episode to show (datasets).")] = 0,
    rrd: Annotated[Path | None, typer.Option(help="Write a .rrd recording here.")] = None,
    spawn: Annotated[bool, typer.Option(help="Open a local Rerun viewer.")] = False,
    serve: Annotated[
        int | None, typer.Option(help="Serve the recording over gRPC on this port.")
    ] = None,
) -> None:
    """Show a dataset episode in Rerun: camera frames, named state/action series on the
    frame_index and timestamp timelines, and for augmented datasets the handle, end effector,
    the eef-to-handle arrow, the hinge axis (from extras/) and the door openness. For an eval
    run folder: per-episode success and door openness, and the run summary."""
    from pipelines.dataset_io import DatasetError
    from pipelines.view import Sink, view_dataset, view_eval_run

    if sum([rrd is not None, spawn, serve is not None]) != 1:
        _fail("choose exactly one of --rrd OUT, --spawn, --serve PORT")
    try:
        if (path / "episodes.parquet").exists() and (path / "summary.json").exists():
            rows = view_eval_run(path, Sink(rrd, spawn, serve))
        else:
            rows = view_dataset(path, episode, Sink(rrd, spawn, serve))
    except (DatasetError, ValueError) as exc:
        _fail(str(exc))
    where = f"wrote {rrd}" if rrd else ("spawned viewer" if spawn else f"serving on port {serve}")
    console.print(
        f"{where}: episode {episode}, {max(rows.values(), default=0)} frames, {len(rows)} entities"
    )
    if serve is not None:
        typer.prompt("press enter to stop serving", default="", show_default=False)


@app.command()
def query(
    paths: Annotated[
        list[Path], typer.Argument(help="Datasets (v3.0 or v2.1) and/or eval run folders.")
    ],
    sql: Annotated[
        str, typer.Option("--sql", "-q", help="SQL over the views frames, episodes, tasks, evals.")
    ],
    format: Annotated[str, typer.Option(help="table, csv, json or parquet.")] = "table",
    out: Annotated[
        Path | None, typer.Option(help="Write the result to this file (required for parquet).")
    ] = None,
) -> None:
    """Run SQL over datasets and eval runs with DuckDB, reading the files in place.

    Views: frames (one row per frame; vector elements also as "feature.name" columns),
    episodes (joined with extras ep_meta.json), tasks, evals. Example:

      demoforge query runs/demo/door_demo -q "SELECT success, avg(length) FROM episodes GROUP BY 1"
    """
    from pipelines.query import QueryError, format_table
    from pipelines.query import query as run_query

    if format not in ("table", "csv", "json", "parquet"):
        _fail(f"unknown format {format!r}; use table, csv, json or parquet")
    if format == "parquet" and out is None:
        _fail("--format parquet needs --out FILE")
    try:
        table = run_query(paths, sql)
    except (QueryError, ValueError) as exc:
        _fail(str(exc))
    text = format_table(table, format, out)
    if text:
        typer.echo(text)


eval_app = typer.Typer(
    help="Score policies in simulation and offline, and compare runs.", no_args_is_help=True
)
app.add_typer(eval_app, name="eval")


@eval_app.command("sim")
def eval_sim_cmd(
    policy: Annotated[
        str,
        typer.Option(
            help="expert, zero, random, replay:DATASET[:EP], lerobot:PATH, python:mod:factory"
        ),
    ],
    out: Annotated[Path, typer.Option(help="Run folder to write (must not exist).")],
    env: Annotated[str, typer.Option(help="Simulation task; only 'door'.")] = "door",
    episodes: Annotated[int, typer.Option(min=1, help="Episodes, one seed each.")] = 50,
    seed: Annotated[
        int, typer.Option(help="Seed of the first episode; episode i uses seed + i.")
    ] = 1000,
    max_steps: Annotated[int, typer.Option(min=1, help="Steps per episode at most.")] = 500,
    workers: Annotated[
        int, typer.Option(min=1, help="Worker processes; results do not depend on it.")
    ] = 1,
    success: Annotated[
        str,
        typer.Option(
            help="Success criterion: target-door (the task's: target door >= threshold of its "
            "range), any-door, all-doors, or env (robosuite's own, hinge > 0.3 rad)."
        ),
    ] = "target-door",
    threshold: Annotated[
        float, typer.Option(help="Openness threshold in (0, 1] of the door criteria.")
    ] = 0.9,
    placement: Annotated[
        str, typer.Option(help="Door placement ranges: default or wide.")
    ] = "default",
    videos: Annotated[int, typer.Option(min=0, help="Write videos of the first K episodes.")] = 0,
    rrd: Annotated[
        bool, typer.Option(help="Also write a Rerun recording of the rollouts.")
    ] = False,
    dataset: Annotated[
        Path | None, typer.Option(help="Training dataset: observations follow its info.json.")
    ] = None,
) -> None:
    """Roll a policy out on seeded episodes; writes episodes.parquet and summary.json (success
    rate with a Wilson 95% interval), videos and a Rerun recording when asked."""
    from evaluators.policies.registry import PolicySpecError
    from pipelines.evaluate import SimEvalConfig, eval_sim

    cfg = SimEvalConfig(
        policy=policy,
        out=out,
        env=env,
        episodes=episodes,
        seed=seed,
        max_steps=max_steps,
        workers=workers,
        success=success,
        threshold=threshold,
        videos=videos,
        rrd=rrd,
        dataset=dataset,
        placement=placement,
    )
    try:
        summary = eval_sim_with_progress(cfg, eval_sim)
    except (ValueError, FileExistsError, PolicySpecError) as exc:
        _fail(str(exc))
    low, high = summary["success_rate_wilson95"]
    progress = summary["progress"]
    criterion = summary["criterion"] + (
        f" >= {summary['threshold']}" if summary["threshold"] is not None else ""
    )
    console.print(
        f"wrote {out}: {policy} success ({criterion}) {summary['successes']}/"
        f"{summary['episodes']} = {summary['success_rate']:.1%} (Wilson 95% [{low:.1%}, "
        f"{high:.1%}]), median steps {summary['steps_median']:.0f}; closed within 2 cm of the "
        f"handle in {progress['closed_near_handle_episodes']}, median closest approach "
        f"{progress['min_handle_distance_m_median'] * 100:.1f} cm, median max openness "
        f"{progress['max_door_openness_median']:.2f}",
        markup=False,
    )


def eval_sim_with_progress(cfg, run):
    with progress_bar() as bar:
        task = bar.add_task(f"eval {cfg.policy}", total=cfg.episodes, status="")
        wins = [0]

        def tick(result) -> None:
            wins[0] += int(result.success)
            bar.update(task, advance=1, status=f"success {wins[0]}")

        return run(cfg, on_episode=tick)


@eval_app.command("offline")
def eval_offline_cmd(
    policy: Annotated[str, typer.Option(help="Policy spec, as for eval sim.")],
    dataset: Annotated[Path, typer.Option(help="Dataset with the held-out demonstrations.")],
    out: Annotated[Path, typer.Option(help="Run folder to write (must not exist).")],
    episodes: Annotated[str | None, typer.Option(help="Episodes to score, e.g. 15-19.")] = None,
    allow_training_episodes: Annotated[
        bool,
        typer.Option(
            help="Score episodes the checkpoint was trained on (flagged in the summary) "
            "instead of refusing."
        ),
    ] = False,
) -> None:
    """Score a policy's actions against recorded ones of held-out episodes (checked against
    the checkpoint's train_config.json): one-step, whole-chunk-at-every-frame and open-loop
    queue errors, per dimension in action units and normalised, gripper accuracy and balanced
    accuracy, and the constant-predictor baseline beside each."""
    from evaluators.policies.registry import PolicySpecError
    from pipelines.augment import parse_episode_spec
    from pipelines.evaluate import OfflineEvalConfig, eval_offline

    cfg = OfflineEvalConfig(
        policy=policy,
        dataset=dataset,
        out=out,
        episodes=parse_episode_spec(episodes),
        allow_training_episodes=allow_training_episodes,
    )
    try:
        with progress_bar() as bar:
            total = len(cfg.episodes) if cfg.episodes else None
            task = bar.add_task(f"offline {policy}", total=total, status="")
            summary = eval_offline(cfg, on_episode=lambda ep: bar.update(task, advance=1))
    except (ValueError, FileExistsError, PolicySpecError) as exc:
        _fail(str(exc))
    console.print(offline_report(summary, out), markup=False)


def offline_report(summary: dict, out: Path) -> str:
    """The lines ``eval offline`` prints: each error under its name, beside the baseline."""
    base = summary["baseline_constant"]
    lines = [f"wrote {out}: {summary['policy']} over {len(summary['episodes'])} episodes"]
    for name, e in summary["errors"].items():
        balanced = e["gripper_balanced_accuracy"]
        lines.append(
            f"  {name}: nmse {e['nmse_mean']:.3g} (constant {base['nmse_mean']:.3g}), arm mse "
            f"{e['arm_mse_mean']:.3g} (constant {base['arm_mse_mean']:.3g}), gripper accuracy "
            f"{e['gripper_accuracy']:.1%} (constant {base['gripper_accuracy']:.1%}), balanced "
            + (f"{balanced:.1%} (constant 50.0%)" if balanced is not None else "n/a")
        )
    held = summary["held_out"]
    if held.get("checked") and not held["held_out"]:
        lines.append(
            f"  WARNING: scored episodes {held['scored_training_episodes']} are training episodes"
        )
    elif not held.get("checked"):
        lines.append(f"  held-out not checked: {held['reason']}")
    return "\n".join(lines)


@eval_app.command("compare")
def eval_compare_cmd(
    run_a: Annotated[Path, typer.Argument(help="First eval run folder.")],
    run_b: Annotated[Path, typer.Argument(help="Second eval run folder.")],
    format: Annotated[str, typer.Option(help="table or json.")] = "table",
) -> None:
    """Paired comparison on shared seeds: success difference with Newcombe's 95% interval and
    the exact McNemar p-value; for offline runs, per-dimension error differences."""
    import json

    from rich.table import Table
    from rich.text import Text

    from pipelines.evaluate import compare_rows, compare_runs

    if format not in ("table", "json"):
        _fail(f"unknown format {format!r}; use table or json")
    try:
        result = compare_runs(run_a, run_b)
    except (ValueError, OSError) as exc:
        _fail(str(exc))
    if format == "json":
        typer.echo(json.dumps(result, indent=2))
        return
    table = Table(title=f"eval compare ({result['kind']})")
    table.add_column("figure")
    table.add_column("value")
    for figure, value in compare_rows(result):
        table.add_row(Text(figure), Text(value))
    console.print(table)


@app.command()
def train(
    dataset: Annotated[Path, typer.Argument(help="LeRobot v3.0 dataset to train on.")],
    out: Annotated[
        Path, typer.Argument(help="Folder to write; the checkpoint lands in OUT/pretrained_model.")
    ],
    policy: Annotated[
        str, typer.Option(help="LeRobot policy type (act gets a tiny CPU config).")
    ] = "act",
    steps: Annotated[int, typer.Option(min=1, help="Optimiser steps.")] = 200,
    batch_size: Annotated[int, typer.Option(min=1)] = 8,
    seed: Annotated[int, typer.Option()] = 0,
    episodes: Annotated[str | None, typer.Option(help="Training episodes, e.g. 0-15.")] = None,
) -> None:
    """Train a LeRobot policy with lerobot-train itself, offline on the CPU (no hub, no
    wandb, no pretrained backbone), for evaluation with lerobot:OUT/pretrained_model.
    lerobot-train's log is written to OUT/train_log.txt as it runs."""
    from pipelines.augment import parse_episode_spec
    from pipelines.train import TrainConfig, TrainError, train_policy

    cfg = TrainConfig(
        dataset=dataset,
        out=out,
        policy=policy,
        steps=steps,
        batch_size=batch_size,
        seed=seed,
        episodes=parse_episode_spec(episodes),
    )
    try:
        with console.status(f"lerobot-train {policy}, {steps} steps"):
            path = train_policy(cfg)
    except (TrainError, FileExistsError) as exc:
        _fail(str(exc))
    console.print(f"wrote {path}")


@app.command()
def demo(
    out: Annotated[Path, typer.Option(help="Folder for everything the demo writes.")] = Path(
        "runs/demo"
    ),
    episodes: Annotated[int, typer.Option(min=2, help="Episodes of the demo dataset.")] = 20,
    workers: Annotated[int, typer.Option(min=1, help="Worker processes for simulation.")] = 2,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing demo folder.")] = True,
) -> None:
    """Run every pipeline on a dataset it collects itself and print a summary table."""
    from pipelines.demo import run_demo

    run_demo(out, episodes=episodes, workers=workers, overwrite=overwrite)


if __name__ == "__main__":
    app()
