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

import sys  # noqa: E402
import tempfile  # noqa: E402
from collections.abc import Iterator  # noqa: E402
from contextlib import contextmanager  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Annotated, Any, NoReturn  # noqa: E402

import click  # noqa: E402
import typer  # noqa: E402
import typer.core  # noqa: E402
import typer.exceptions  # noqa: E402
from rich.text import Text  # noqa: E402

from demoforge.errors import os_error_message, user_error_message  # noqa: E402
from demoforge.pipelines import __version__  # noqa: E402
from demoforge.pipelines.augment import AugmentConfig  # noqa: E402
from demoforge.pipelines.cli.derive import command, readable_help  # noqa: E402
from demoforge.pipelines.collect import CollectConfig  # noqa: E402
from demoforge.pipelines.commands import (  # noqa: E402
    CardConfig,
    CompareConfig,
    DemoConfig,
    QueryConfig,
    ViewConfig,
)
from demoforge.pipelines.evaluate import OfflineEvalConfig, SimEvalConfig  # noqa: E402
from demoforge.pipelines.idm import IDMTrainConfig  # noqa: E402
from demoforge.pipelines.label import LabelConfig, ScoreConfig  # noqa: E402
from demoforge.pipelines.machinery.progress import (  # noqa: E402
    console,
    loss_ticker,
    progress_bar,
    run_with_progress,
)
from demoforge.pipelines.merge_datasets import MergeConfig  # noqa: E402
from demoforge.pipelines.track import TrackConfig  # noqa: E402
from demoforge.pipelines.train import TrainConfig  # noqa: E402


class _Commands(typer.core.TyperGroup):
    """The root command group: every command runs under ``user_errors``, and a command line
    that does not parse is one error line too (never a box wrapped at the terminal's width)."""

    def invoke(self, ctx: click.Context) -> Any:
        with user_errors():
            return super().invoke(ctx)

    def main(self, *args: Any, standalone_mode: bool = True, **kwargs: Any) -> Any:
        if not standalone_mode:
            return super().main(*args, standalone_mode=False, **kwargs)
        try:
            code = super().main(*args, standalone_mode=False, **kwargs)
        except _CLICK_ERRORS as exc:
            if type(exc).__name__ == "NoArgsIsHelpError":  # the help is printed already
                sys.exit(exc.exit_code)
            ctx = getattr(exc, "ctx", None)
            hint = f" (see {ctx.command_path} --help)" if ctx is not None else ""
            _print_error(exc.format_message() + hint)
            sys.exit(exc.exit_code)
        sys.exit(code if isinstance(code, int) else 0)


# what the command line's own parsing raises on a bad command line (typer vendors click)
_CLICK_ERRORS = tuple(
    module.ClickException
    for module in (click.exceptions, getattr(typer, "_click", None))
    if module is not None and hasattr(module, "ClickException")
)

app = typer.Typer(
    name="demoforge",
    cls=_Commands,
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
            "--version",
            callback=_version,
            is_eager=True,
            metavar="",
            help="Print the version and exit.",
        ),
    ] = False,
) -> None:
    """demoforge: dataset engineering and offline evaluation for robot learning."""


def _print_error(message: str) -> None:
    """One error line, printed as text (never as markup: paths may contain brackets)."""
    line = "; ".join(part.strip() for part in str(message).splitlines() if part.strip())
    console.print(Text.assemble(("error: ", "bold red"), line), soft_wrap=True)


def _fail(message: str, code: int = 2) -> NoReturn:
    _print_error(message)
    raise typer.Exit(code=code)


LOG_DIR_ENV = "DEMOFORGE_LOG_DIR"


def bug_log_dir() -> Path:
    """Where tracebacks of bugs go: ``$DEMOFORGE_LOG_DIR``, else ``demoforge-logs`` in the
    system's temporary folder."""
    return Path(os.environ.get(LOG_DIR_ENV) or Path(tempfile.gettempdir()) / "demoforge-logs")


def _report_bug(exc: BaseException) -> NoReturn:
    """A bug (any exception that is no user error): exit status 1, one line, and the
    traceback in a log file that the line names."""
    import time
    import traceback

    text = "".join(traceback.format_exception(exc))
    try:
        folder = bug_log_dir()
        folder.mkdir(parents=True, exist_ok=True)
        log = folder / f"{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}.log"
        log.write_text(f"demoforge {__version__}\nargv: {sys.argv}\n\n{text}", encoding="utf-8")
        where = f"traceback in {log}"
    except OSError as error:
        sys.stderr.write(text)
        where = f"traceback above (no log file: {error})"
    summary = (str(exc).strip().splitlines() or [""])[0][:300]
    _fail(
        f"internal error (a bug in demoforge, not a problem with your input): "
        f"{type(exc).__name__}: {summary}; {where}",
        code=1,
    )


# what the command line's own parsing raises (typer 0.29 vendors click: its usage errors derive
# from typer.exceptions.TyperException, not from click's): never a bug, click reports them
_CLICK_EXITS: tuple[type[BaseException], ...] = (
    click.exceptions.Exit,
    click.ClickException,
    click.exceptions.Abort,
    typer.Exit,
    typer.Abort,
    *(
        getattr(typer.exceptions, name)
        for name in ("TyperException",)
        if hasattr(typer.exceptions, name)
    ),
)


def _stdout_closed() -> bool:
    """Whether standard output is a pipe whose reading end is closed (poll reports an error
    on the writing end of a pipe that has no reader)."""
    import select

    try:
        poller = select.poll()
        poller.register(sys.stdout.fileno(), select.POLLOUT)
        return any(events & select.POLLERR for _, events in poller.poll(0))
    except (OSError, ValueError):  # no file descriptor (a test's captured output)
        return False


@contextmanager
def user_errors(writing: Path | None = None) -> Iterator[None]:
    """User errors (``DemoforgeError``, OS errors about the user's paths) become one line
    naming the file, episode and frame, exit status 2; any other exception is a bug
    (``_report_bug``: exit status 1, the traceback in a log file). An OS error that names no
    file (a full disk, a file-size limit) names ``writing``, the output being written."""
    try:
        yield
    except _CLICK_EXITS:
        raise
    except BrokenPipeError as exc:
        if not _stdout_closed():
            _report_bug(exc)
        # the reader of our output went away (``demoforge ... --help | head``): nothing to say
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        raise typer.Exit(code=1) from None
    except Exception as exc:
        message = user_error_message(exc)
        if writing is not None and isinstance(exc, OSError) and not exc.filename:
            message = os_error_message(exc, writing) or message
        if message is None:
            _report_bug(exc)
        _fail(message)


@command(app, "collect", CollectConfig)
def collect(cfg: CollectConfig) -> None:
    """Record scripted-expert demonstrations of a door task as a LeRobot dataset.

    A LeRobot v3.0 dataset with RoboCasa-style extras/ (saved MuJoCo states, model XML, episode
    metadata) and a data card. Runs as shards of seeds; --resume continues an interrupted run
    of the same options."""
    from demoforge.pipelines.collect import check_action_free
    from demoforge.pipelines.collect import collect as run_collect
    from demoforge.pipelines.machinery.guard import check_config

    check_config(cfg)
    if cfg.action_free:
        check_action_free(cfg)
    report = run_with_progress(
        "collect", cfg.episodes, lambda tick: run_collect(cfg, on_episodes=tick)
    )
    if report.skipped:
        console.print(
            f"{cfg.out} is complete already for these options (--resume): nothing to do",
            markup=False,
        )
        return
    console.print(
        f"wrote {report.out}: {report.episodes} episodes, {report.frames} frames, "
        f"{report.describe()}",
        markup=False,
    )


@command(app, "augment", AugmentConfig)
def augment(cfg: AugmentConfig) -> None:
    """Replay each episode's saved MuJoCo states into a new dataset with handle features.

    The features: handle_pos, handle_to_eef_pos, door_openness, handle_xaxis, hinge_direction.
    Runs as shards of episodes (OUT.partial/shards/), on local processes or Ray; --resume
    continues an interrupted run of the same input and options."""
    from demoforge.pipelines.augment import augment as run_augment
    from demoforge.pipelines.machinery.dataset_io import open_dataset
    from demoforge.pipelines.machinery.guard import check_config

    check_config(cfg)  # before the progress bar: nothing starts
    total = len(cfg.episodes or open_dataset(cfg.source).episodes)
    report = run_with_progress("augment", total, lambda tick: run_augment(cfg, on_episodes=tick))
    if report.skipped:
        console.print(
            f"{cfg.out} is complete already for this input and options (--resume): nothing to do",
            markup=False,
        )
        return
    error = report.max_eef_error
    fidelity = f", max eef replay error {error:.2e} m" if error is not None else ""
    if report.fidelity_not_checked:
        fidelity = f", fidelity not checked: {report.fidelity_not_checked}"
    console.print(
        f"wrote {report.out}: {report.episodes} episodes augmented{fidelity}", markup=False
    )


@command(app, "card", CardConfig)
def card(cfg: CardConfig) -> None:
    """Regenerate a dataset's card (README.md) from its files and provenance, or check it."""
    from demoforge.pipelines.cards import check_card, write_card

    if cfg.check:
        diff = check_card(cfg.path)
        if diff:
            console.print(
                f"card does not match the data in {cfg.path}:", style="bold red", markup=False
            )
            console.print("\n".join(diff[:40]), markup=False)
            raise typer.Exit(code=1)
        console.print(
            f"{cfg.path / 'README.md'} matches the data (figures recomputed from the data)",
            markup=False,
        )
        return
    console.print(f"wrote {write_card(cfg.path)}", markup=False)


@command(app, "merge", MergeConfig)
def merge(cfg: MergeConfig) -> None:
    """Merge datasets into one, keeping their saved simulator states (extras/).

    lerobot's aggregate_datasets merges the data, videos, tasks and stats; each input's
    extras/ episodes follow, renumbered the same way. The inputs must have the same fps and
    features and, where they have extras/, the same environment."""
    from demoforge.pipelines.merge_datasets import merge_datasets

    report = merge_datasets(cfg)
    extras = "with extras/" if report.extras else "no extras/"
    console.print(
        f"wrote {report.out}: {report.episodes} episodes, {report.frames} frames from "
        f"{len(cfg.sources)} datasets, {extras}",
        markup=False,
    )


@command(app, "view", ViewConfig)
def view(cfg: ViewConfig) -> None:
    """Show a dataset episode, an eval run or a track output in Rerun.

    For a dataset episode: camera frames, named state/action series on the frame_index and
    timestamp timelines, and for augmented datasets the handle, end effector, the
    eef-to-handle arrow, the hinge axis (from extras/) and the door openness. For an eval
    run folder: per-episode success and door openness, and the run summary. For a track
    output: a clip with its tracks (visible green, occluded red, short tails) beside the
    simulator ground truth. Every recording carries its layout (a Rerun blueprint)."""
    from contextlib import nullcontext

    from demoforge.pipelines.view import Sink, grpc_server, web_server

    if cfg.serve is not None:
        server = grpc_server(cfg.serve, cfg.host)
    else:
        server = web_server(cfg.port, cfg.grpc_port, cfg.host) if cfg.web else nullcontext()
    with server as served:
        url = served.grpc_url if cfg.web else served
        what, entities = _record_view(cfg, Sink(cfg.rrd, cfg.spawn, url))
        if cfg.rrd:
            where = f"wrote {cfg.rrd}"
        elif cfg.spawn:
            where = "spawned viewer"
        else:
            where = f"serving on {url}" if cfg.web else f"serving on {url} (rerun {url})"
        console.print(f"{where}: {what}, {entities} entities", markup=False)
        if cfg.serve is not None:
            typer.prompt("press enter to stop serving", default="", show_default=False)
        if cfg.web:
            _serve_until_interrupted(served)


def _record_view(cfg: ViewConfig, sink) -> tuple[str, int]:
    """Log what ``cfg.path`` holds into ``sink``: (what was shown, entities logged)."""
    from demoforge.pipelines import view as views

    path = cfg.path
    if cfg.ground_truth is not None:
        rows = views.view_labeled(path, cfg.episode, cfg.ground_truth, sink)
    elif (path / "clips.parquet").exists():
        rows = views.view_track_clip(path, cfg.clip, cfg.backend, sink)
        return "one clip", len(rows)
    elif (path / "episodes.parquet").exists() and (path / "summary.json").exists():
        rows = views.view_eval_run(path, sink)
        return f"{max(rows.values(), default=0)} episodes", len(rows)
    else:
        rows = views.view_dataset(path, cfg.episode, sink)
    return f"episode {cfg.episode}, {max(rows.values(), default=0)} frames", len(rows)


def _serve_until_interrupted(viewer) -> None:
    """Print where the web viewer is (here and through ssh) and wait for Ctrl-C (or SIGTERM:
    both stop the server; a shell's background job otherwise ignores SIGINT)."""
    import signal
    import time

    def stop(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGTERM, stop)

    console.print(f"open {viewer.page_url()}", markup=False, soft_wrap=True)
    console.print(
        f"from another machine: {viewer.ssh_command()}  then open {viewer.page_url('127.0.0.1')}",
        markup=False,
        soft_wrap=True,
    )
    console.print("press Ctrl-C to stop serving", markup=False)
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        console.print("stopped", markup=False)


@command(app, "query", QueryConfig)
def query(cfg: QueryConfig) -> None:
    """Run SQL over datasets and eval runs with DuckDB, reading the files in place.

    Views: frames (one row per frame; vector elements also as "feature.name" columns),
    episodes (joined with extras ep_meta.json), tasks, evals. The SQL can touch no other
    file unless --allow-external-access. Example:

      demoforge query runs/demo/door_demo -q "SELECT success, avg(length) FROM episodes GROUP BY 1"
    """
    from demoforge.pipelines.query import check_output_path, format_table
    from demoforge.pipelines.query import query as run_query

    with user_errors(writing=cfg.out):
        if cfg.out is not None:
            check_output_path(cfg.out, cfg.paths)
        table = run_query(
            cfg.paths,
            cfg.sql,
            allow_external_access=cfg.allow_external_access,
            memory_limit=cfg.max_memory,
        )
        text = format_table(table, cfg.format, cfg.out, inputs=cfg.paths)
    if text:
        typer.echo(text)


def _trust_remote_code(trust: bool) -> None:
    """Pass --trust-remote-code to every process that builds the policy (workers too)."""
    from demoforge.evaluators.policies.registry import TRUST_REMOTE_CODE_ENV

    if trust:
        os.environ[TRUST_REMOTE_CODE_ENV] = "1"
    else:
        os.environ.pop(TRUST_REMOTE_CODE_ENV, None)


eval_app = typer.Typer(
    help="Score policies in simulation and offline, and compare runs.", no_args_is_help=True
)
app.add_typer(eval_app, name="eval")


@command(eval_app, "eval sim", SimEvalConfig)
def eval_sim_cmd(cfg: SimEvalConfig) -> None:
    """Roll a policy out in simulation on seeded episodes and measure its success rate.

    Writes episodes.parquet and summary.json (success rate with a Wilson 95% interval), videos
    and a Rerun recording when asked."""
    _trust_remote_code(cfg.trust_remote_code)
    from demoforge.pipelines.evaluate import eval_sim
    from demoforge.pipelines.machinery.guard import check_config

    check_config(cfg)
    summary = run_with_progress(
        f"eval {cfg.policy}", cfg.episodes, lambda tick: eval_sim(cfg, on_episodes=tick)
    )
    low, high = summary["success_rate_wilson95"]
    progress = summary["progress"]
    criterion = summary["criterion"] + (
        f" >= {summary['threshold']}" if summary["threshold"] is not None else ""
    )
    console.print(
        f"wrote {cfg.out}: {cfg.policy} success ({criterion}) {summary['successes']}/"
        f"{summary['episodes']} = {summary['success_rate']:.1%} (Wilson 95% [{low:.1%}, "
        f"{high:.1%}]), median steps {summary['steps_median']:.0f}; closed within 2 cm of the "
        f"handle in {progress['closed_near_handle_episodes']}, median closest approach "
        f"{progress['min_handle_distance_m_median'] * 100:.1f} cm, median max openness "
        f"{progress['max_door_openness_median']:.2f}",
        markup=False,
    )


@command(eval_app, "eval offline", OfflineEvalConfig)
def eval_offline_cmd(cfg: OfflineEvalConfig) -> None:
    """Score a policy's actions against the recorded ones of held-out episodes.

    The episodes are checked against the checkpoint's train_config.json. One-step,
    whole-chunk-at-every-frame and open-loop queue errors, per dimension in action units and
    normalised, gripper accuracy and balanced accuracy, and the constant-predictor baseline
    beside each."""
    _trust_remote_code(cfg.trust_remote_code)
    from demoforge.pipelines.evaluate import eval_offline
    from demoforge.pipelines.machinery.guard import check_config

    check_config(cfg)
    with progress_bar() as bar:
        total = len(cfg.episodes) if cfg.episodes else None
        task = bar.add_task(f"offline {cfg.policy}", total=total, status="")
        summary = eval_offline(cfg, on_episode=lambda ep: bar.update(task, advance=1))
    console.print(offline_report(summary, cfg.out), markup=False)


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


@command(eval_app, "eval compare", CompareConfig)
def eval_compare_cmd(cfg: CompareConfig) -> None:
    """Compare two eval runs, paired on the seeds (or episodes) they share.

    Sim runs: success difference with Newcombe's 95% interval and the exact McNemar p-value;
    offline runs: per-dimension error differences."""
    import json

    from rich.table import Table
    from rich.text import Text

    from demoforge.pipelines.evaluate import compare_rows, compare_runs

    result = compare_runs(cfg.run_a, cfg.run_b)
    if cfg.format == "json":
        typer.echo(json.dumps(result, indent=2))
        return
    table = Table(title=f"eval compare ({result['kind']})")
    table.add_column("figure")
    table.add_column("value")
    for figure, value in compare_rows(result):
        table.add_row(Text(figure), Text(value))
    console.print(table)


@command(app, "train", TrainConfig)
def train(cfg: TrainConfig) -> None:
    """Train a LeRobot policy with lerobot-train itself, offline on the CPU.

    No hub, no wandb, no pretrained backbone; evaluate the result with
    lerobot:OUT/pretrained_model. lerobot-train's log is written to OUT/train_log.txt as it
    runs. Options given explicitly override the preset's."""
    from demoforge.pipelines.machinery.guard import check_config
    from demoforge.pipelines.train import TrainError, checked_policy_kwargs, train_policy

    policy_type, total, _, resolved = cfg.resolved()
    checked_policy_kwargs(policy_type, resolved)
    check_config(cfg)
    try:
        path = run_with_progress(
            f"lerobot-train {policy_type}", total, lambda tick: train_policy(cfg, loss_ticker(tick))
        )
    except TrainError as exc:  # lerobot-train's own failure: its output's end is the message
        _fail(str(exc))
    console.print(f"wrote {path}", markup=False)


idm_app = typer.Typer(help="Inverse-dynamics models (UniPi): train on episodes with actions.")
app.add_typer(idm_app, name="idm")


@command(idm_app, "idm train", IDMTrainConfig)
def idm_train_cmd(cfg: IDMTrainConfig) -> None:
    """Train UniPi's inverse-dynamics model on a dataset's episodes that have actions.

    The best validation checkpoint of each member is kept. Writes model.safetensors,
    config.json, metrics.json and train_log.jsonl."""
    from demoforge.pipelines.idm import train_on_dataset
    from demoforge.pipelines.machinery.guard import check_config

    check_config(cfg)
    settings = cfg.settings
    with progress_bar() as bar:
        task = bar.add_task("idm train", total=settings.steps * settings.ensemble, status="")

        def tick(row: dict) -> None:
            member = row["seed"] - settings.seed + 1
            status = f"member {member}/{settings.ensemble} loss {row['loss']:.3f}"
            if "val_mse" in row:
                status += f" val mse {row['val_mse']:.2e}"
            bar.update(task, advance=1, status=status)

        metrics = train_on_dataset(cfg, on_step=tick)
    ens, const = metrics["ensemble"], metrics["constant_mean"]
    r2 = ", ".join(f"{k} {v:.2f}" for k, v in ens["r2"].items() if v is not None)
    console.print(
        f"wrote {cfg.out}: validation R² {r2}; MSE {ens['mse_mean']:.3g} (constant mean "
        f"{const['mse_mean']:.3g}); gripper accuracy {ens['gripper_accuracy']:.1%}"
        + "".join(
            f"; motion {gap.removeprefix('gap_')} frames apart read to "
            f"{m['position_error_mean_m'] * 100:.1f} cm, {m['rotation_error_mean_deg']:.1f} deg "
            f"(no motion: {m['no_motion_position_error_mean_m'] * 100:.1f} cm)"
            for gap, m in ens.get("motion", {}).items()
        ),
        markup=False,
    )


class _LabelGroup(typer.core.TyperGroup):
    """``label SOURCE OUT ...`` runs the hidden ``run`` command; ``label score ...`` scores."""

    def parse_args(self, ctx, args):
        if args and args[0] not in self.commands and args[0] not in ("--help", "-h"):
            args = ["run", *args]
        return super().parse_args(ctx, args)


label_app = typer.Typer(
    cls=_LabelGroup,
    no_args_is_help=True,
    help="Label action-free videos with an IDM, and score labels.\n\n"
    "label SOURCE OUT --idm MODEL labels videos; "
    "label score LABELED --ground-truth PATH [--sim] scores the labels.",
)
app.add_typer(label_app, name="label")


@command(label_app, "label", LabelConfig, name="run", hidden=True)
def label_cmd(cfg: LabelConfig) -> None:
    """Label every frame transition of every video with the IDM's predicted action.

    Writes a LeRobot v3.0 dataset (videos copied) with action (the training dataset's names
    and order), action.std (ensemble spread, K > 1), provenance and the model's validation
    metrics on the card."""
    from demoforge.pipelines.label import label
    from demoforge.pipelines.machinery.guard import check_config

    check_config(cfg)
    with progress_bar() as bar:
        task = bar.add_task("label", total=None, status="")
        summaries = label(
            cfg,
            on_shard=lambda shard, s, resumed: bar.update(
                task, advance=1, status=f"{shard.id}{' (resumed)' if resumed else ''}"
            ),
            on_plan=lambda n: bar.update(task, total=n),
        )
    frames = sum(s["frames"] for s in summaries)
    console.print(
        f"wrote {cfg.out}: {frames} frames labeled in {len(summaries)} shards", markup=False
    )


@command(label_app, "label score", ScoreConfig)
def label_score_cmd(cfg: ScoreConfig) -> None:
    """Score labels against the true actions, and optionally in simulation.

    Per-dimension R², MSE and gripper accuracy against the true actions; with --sim, success
    and end-effector error of the labels executed open-loop from each episode's saved initial
    state, beside the true actions (upper bound) and zero actions (lower bound). Writes
    score.parquet (per episode) and summary.json, queryable with demoforge query."""
    from demoforge.pipelines.label import score_labels

    with console.status("scoring labels" + (" (simulating)" if cfg.sim else "")):
        summary = score_labels(cfg)
    r2 = ", ".join(f"{k} {v:.2f}" for k, v in summary["r2"].items() if v is not None)
    console.print(
        f"wrote {cfg.out}: R² {r2}; MSE {summary['mse_mean']:.3g}; "
        f"gripper accuracy {summary['gripper_accuracy']:.1%}",
        markup=False,
    )
    if cfg.sim:
        s = summary["sim"]
        names = {"labeled": "labels", "true": "true actions", "zero": "zero actions"}
        names |= {"follow": "video followed by the IDM"} if "follow" in s else {}
        console.print(
            "re-execution success: "
            + ", ".join(f"{n} {s[k]['successes']}/{s['episodes']}" for k, n in names.items()),
            markup=False,
        )


@command(app, "track", TrackConfig)
def track(cfg: TrackConfig) -> None:
    """Cut videos into clips and track a grid of points through each clip (Track2Act style).

    The grid is put on each clip's first frame, first and last frames are kept, and each
    tracker is scored against simulator ground truth when the dataset has saved states. Pixel
    (x, y), (0, 0) at the top-left corner of the top-left pixel."""
    from demoforge.pipelines.machinery.guard import check_config
    from demoforge.pipelines.track import check_as_features, check_settings
    from demoforge.pipelines.track import track as run_track

    check_settings(cfg)
    check_config(cfg)
    if cfg.as_features is not None:  # the tracks written to OUT are read by --as-features
        check_as_features(cfg.source, cfg.out, cfg.as_features)
    with progress_bar() as bar:
        task = bar.add_task("track", total=None, status="")
        report = run_track(
            cfg,
            on_shard=lambda shard, summary, resumed: bar.update(
                task, advance=len(shard.items), status=f"{summary['clips']} clips"
            ),
        )
    if report.skipped:
        console.print(f"{cfg.out} is complete already (--resume): nothing to do", markup=False)
        return
    console.print(
        f"wrote {report.out}: {report.clips} clips from {report.videos} videos "
        f"({len(report.videos_without_clip)} too short for a clip)",
        markup=False,
    )
    for name, m in report.metrics.items():
        if "average_jaccard" in m:
            console.print(
                f"  {name}: AJ {m['average_jaccard']:.3f}  δ_avg {m['delta_avg']:.3f}  "
                f"OA {m['occlusion_accuracy']:.3f}  ({m['frames_per_second']:.0f} frames/s)"
            )
    if cfg.as_features is not None:
        from demoforge.pipelines.track import write_track_features

        written = write_track_features(
            cfg.source, cfg.out, cfg.as_features, cfg.backends[0], cfg.executor
        )
        console.print(
            f"wrote {written.out}: {written.episodes} episodes with track features", markup=False
        )


@command(app, "demo", DemoConfig)
def demo(cfg: DemoConfig) -> None:
    """Run every pipeline on a dataset it collects itself and print a summary table."""
    from demoforge.pipelines.demo import run_demo

    run_demo(cfg.out, episodes=cfg.episodes, workers=cfg.workers, overwrite=cfg.overwrite)


readable_help(app)
