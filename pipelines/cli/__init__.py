"""The ``demoforge`` command line: one subcommand per pipeline."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 (lerobot's default video codec): errors only
# our progress bars are rich's; silence the tqdm bars of lerobot and HF datasets underneath
os.environ.setdefault("TQDM_DISABLE", "1")

import logging  # noqa: E402
import math  # noqa: E402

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
from evaluators.policies.registry import spec_usage  # noqa: E402
from pipelines import __version__  # noqa: E402
from pipelines.cli.types import SpecError, parse_cameras, parse_episode_spec  # noqa: E402
from pipelines.machinery.memory import parse_memory  # noqa: E402
from pipelines.machinery.progress import console, loss_ticker, progress_bar, run_with_progress  # noqa: E402
from pipelines.sources import FEATURE_SOURCES  # noqa: E402

FEATURE_SOURCE_NAMES = tuple(FEATURE_SOURCES)


class _Commands(typer.core.TyperGroup):
    """The root command group: every command runs under ``user_errors``."""

    def invoke(self, ctx: click.Context) -> Any:
        with user_errors():
            return super().invoke(ctx)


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


def _fail(message: str, code: int = 2) -> NoReturn:
    """One short error line, printed as text (never as markup: paths may contain brackets)."""
    line = "; ".join(part.strip() for part in str(message).splitlines() if part.strip())
    console.print(Text.assemble(("error: ", "bold red"), line), soft_wrap=True)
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
    except Exception as exc:
        message = user_error_message(exc)
        if writing is not None and isinstance(exc, OSError) and not exc.filename:
            message = os_error_message(exc, writing) or message
        if message is None:
            _report_bug(exc)
        _fail(message)


def executor_config(kind: str, workers: int, ray_address: str | None, gpus_per_shard: float = 0.0):
    from pipelines.machinery.shards import ExecutorConfig

    return ExecutorConfig(
        kind=kind, workers=workers, ray_address=ray_address, gpus_per_shard=gpus_per_shard
    )


WorkersOpt = Annotated[
    int, typer.Option(min=1, help="Worker processes (local) or CPUs of a local Ray.")
]
ExecutorOpt = Annotated[
    str, typer.Option(help="Where shards run: local (spawned processes) or ray.")
]
RayAddressOpt = Annotated[
    str | None,
    typer.Option(
        help="Ray cluster to connect to: HOST:PORT (its GCS, e.g. head:6379), auto (the one "
        "this machine runs) or ray://HOST:10001 (Ray Client: needs ray[client], not installed "
        "by demoforge); without it, --executor ray starts a local Ray with --workers CPUs."
    ),
]
ShardSizeOpt = Annotated[
    int | None,
    typer.Option(min=1, help="Items (episodes, seeds) per shard; default: about 64 shards."),
]
MaxMemoryOpt = Annotated[
    str | None,
    typer.Option(
        help="Memory budget, e.g. 8G: work whose estimated peak is above it is refused before it "
        "starts (default: half of this machine's RAM)."
    ),
]
ResumeOpt = Annotated[
    bool,
    typer.Option(
        help="Continue an interrupted run: finished shards of the same input and options are "
        "kept; other work is refused, naming what differs."
    ),
]


@app.command()
def collect(
    out: Annotated[Path, typer.Option(help="Output dataset folder (must not exist).")],
    env: Annotated[
        str,
        typer.Option(help="Simulation task: door (robosuite Door) or cabinet (two-door cabinet)."),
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
    settle_steps: Annotated[
        int, typer.Option(min=1, help="Frames recorded after success before the episode ends.")
    ] = 10,
    use_latch: Annotated[
        bool, typer.Option(help="Use the Door's latch (the handle must be turned).")
    ] = False,
    placement: Annotated[
        str, typer.Option(help="Door placement ranges: default or wide.")
    ] = "default",
    workers: WorkersOpt = 1,
    executor: ExecutorOpt = "local",
    ray_address: RayAddressOpt = None,
    shard_size: ShardSizeOpt = None,
    resume: ResumeOpt = False,
    action_free: Annotated[
        bool,
        typer.Option(help="Drop the action column; true actions go to ground_truth/ for scoring."),
    ] = False,
    visual_shift: Annotated[
        str, typer.Option(help="Rendering shift: none, light, camera or texture.")
    ] = "none",
    drop_failed: Annotated[
        bool,
        typer.Option(
            "--drop-failed/--keep-failed",
            help="Leave failed expert episodes out of the dataset (kept by default; the card "
            "counts them either way). Seeds stay those of the episodes' ep_meta.",
        ),
    ] = False,
) -> None:
    """Record scripted-expert demonstrations of a door task as a LeRobot dataset.

    A LeRobot v3.0 dataset with RoboCasa-style extras/ (saved MuJoCo states, model XML, episode
    metadata) and a data card. Runs as shards of seeds; --resume continues an interrupted run
    of the same options."""
    from evaluators.sim_env import SUPPORTED_ENVS, env_config
    from evaluators.visual_shift import VISUAL_SHIFTS
    from pipelines.collect import CollectConfig
    from pipelines.collect import collect as run_collect
    from pipelines.machinery.guard import check_config

    if env not in SUPPORTED_ENVS:
        _fail(f"unknown env {env!r}; supported: {', '.join(SUPPORTED_ENVS)}")
    if visual_shift not in VISUAL_SHIFTS:
        _fail(f"unknown visual shift {visual_shift!r}; choose {', '.join(VISUAL_SHIFTS)}")
    if action_free and out.exists():
        _fail(f"{out} already exists; choose another output")
    # --action-free: collect beside the output, then copy without the action column
    final_out, out = out, (out.with_name(f".{out.name}.with-actions") if action_free else out)
    with user_errors():
        cfg = CollectConfig(
            out=out,
            episodes=episodes,
            seed=seed,
            max_steps=max_steps,
            settle_steps=settle_steps,
            env=env_config(
                env,
                cameras=parse_cameras(cameras),
                image_size=image_size,
                use_latch=use_latch,
                visual_shift=visual_shift,
                placement=placement,
            ),
            executor=executor_config(executor, workers, ray_address),
            resume=resume,
            shard_size=shard_size,
            drop_failed=drop_failed,
        )
        check_config(cfg)
        report = run_with_progress(
            "collect", cfg.episodes, lambda tick: run_collect(cfg, on_episodes=tick)
        )
        if action_free:
            from pipelines.label import make_action_free

            make_action_free(out, final_out)
            report.out = final_out
            __import__("shutil").rmtree(out)
    if report.skipped:
        console.print(
            f"{out} is complete already for these options (--resume): nothing to do", markup=False
        )
        return
    console.print(
        f"wrote {report.out}: {report.episodes} episodes, {report.frames} frames, "
        f"{report.describe()}",
        markup=False,
    )


@app.command()
def augment(
    source: Annotated[
        Path, typer.Argument(help="Input LeRobot dataset (v3.0 or v2.1) with extras/.")
    ],
    out: Annotated[Path, typer.Argument(help="Output dataset folder (v3.0; must not exist).")],
    concat_state: Annotated[
        bool, typer.Option(help="Also append the 11 handle values to observation.state.")
    ] = False,
    as_environment_state: Annotated[
        bool,
        typer.Option(
            help="Write the 11 handle values as observation.environment_state (LeRobot's slot "
            "for privileged object state, read by ACT and diffusion) instead of separate keys."
        ),
    ] = False,
    episodes: Annotated[str | None, typer.Option(help="Episodes to augment, e.g. 0,3,5-9.")] = None,
    features: Annotated[
        str,
        typer.Option(help=f"Feature source: {', '.join(FEATURE_SOURCE_NAMES)} (default handles)."),
    ] = "handles",
    videos: Annotated[
        bool, typer.Option(help="Copy the source's videos (--no-videos: a state-only copy).")
    ] = True,
    workers: WorkersOpt = 1,
    executor: ExecutorOpt = "local",
    ray_address: RayAddressOpt = None,
    shard_size: ShardSizeOpt = None,
    resume: ResumeOpt = False,
    door_joint: Annotated[
        str | None, typer.Option(help="Door hinge joint name (overrides discovery).")
    ] = None,
    handle: Annotated[
        str | None, typer.Option(help="Handle site/body/geom name (overrides discovery).")
    ] = None,
    eef: Annotated[str | None, typer.Option(help="End-effector site/body name.")] = None,
    handle_point: Annotated[
        str,
        typer.Option(
            help="Which element of the door's handle is handle_pos: auto (the fixture's own "
            "naming first: RoboCasa's bar geom ..._door_handle_handle; else a handle site, "
            "then body, then geom: robosuite's Door site Door_handle), site, body or geom."
        ),
    ] = "auto",
    allow_fidelity_error: Annotated[
        bool,
        typer.Option(
            help="Write episodes whose replayed eef is more than 1 cm from the recorded one "
            "(by default that is an error naming the episode and frame)."
        ),
    ] = False,
    target_door: Annotated[
        str | None,
        typer.Option(
            help="Target door: a door joint name, 'opened' (the door the episode opens most) or "
            "'nearest' (the handle nearest the gripper when it first closes, else at frame 0). "
            "Default: ep_meta's fixture_refs.fxtr, then 'opened', then 'nearest'."
        ),
    ] = None,
) -> None:
    """Replay each episode's saved MuJoCo states into a new dataset with handle features.

    The features: handle_pos, handle_to_eef_pos, door_openness, handle_xaxis, hinge_direction.
    Runs as shards of episodes (OUT.partial/shards/), on local processes or Ray; --resume
    continues an interrupted run of the same input and options."""
    from extractors.doors import HANDLE_POINTS
    from extractors.episode_features import Overrides
    from pipelines.augment import AugmentConfig
    from pipelines.augment import augment as run_augment
    from pipelines.machinery.dataset_io import open_dataset
    from pipelines.machinery.guard import check_config

    with user_errors():
        if handle_point not in HANDLE_POINTS:
            raise SpecError(
                f"--handle-point {handle_point!r}: expected one of {', '.join(HANDLE_POINTS)}"
            )
        cfg = AugmentConfig(
            source=source,
            out=out,
            feature_source=features,
            videos=videos,
            concat_state=concat_state,
            as_environment_state=as_environment_state,
            episodes=parse_episode_spec(episodes),
            executor=executor_config(executor, workers, ray_address),
            resume=resume,
            shard_size=shard_size,
            overrides=Overrides(
                door_joint=door_joint,
                handle=handle,
                eef=eef,
                target_door=target_door,
                handle_point=handle_point,
            ),
            allow_fidelity_error=allow_fidelity_error,
        )
        check_config(cfg)  # before the progress bar: nothing starts
        total = len(cfg.episodes or open_dataset(source).episodes)
        report = run_with_progress(
            "augment", total, lambda tick: run_augment(cfg, on_episodes=tick)
        )
    if report.skipped:
        console.print(
            f"{out} is complete already for this input and options (--resume): nothing to do",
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


@app.command()
def card(
    path: Annotated[Path, typer.Argument(help="Dataset folder.")],
    check: Annotated[
        bool, typer.Option(help="Only verify that README.md matches the data.")
    ] = False,
) -> None:
    """Regenerate a dataset's card (README.md) from its files and provenance, or check it."""
    from pipelines.cards import check_card, write_card

    with user_errors():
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


@app.command()
def view(
    path: Annotated[
        Path, typer.Argument(help="A dataset folder (v3.0 or v2.1) or an eval run folder.")
    ],
    episode: Annotated[int, typer.Option(help="Episode to show (datasets).")] = 0,
    rrd: Annotated[
        Path | None,
        typer.Option(help="Write a .rrd recording here (must not exist; never inside PATH)."),
    ] = None,
    spawn: Annotated[bool, typer.Option(help="Open a local Rerun viewer.")] = False,
    serve: Annotated[
        int | None,
        typer.Option(help="Serve the recording over gRPC on this port (127.0.0.1 unless --host)."),
    ] = None,
    web: Annotated[
        bool,
        typer.Option(
            help="Serve Rerun's web viewer with the recording (open the printed URL); runs "
            "until Ctrl-C."
        ),
    ] = False,
    port: Annotated[int, typer.Option(help="HTTP port of the --web viewer page.")] = 9090,
    grpc_port: Annotated[
        int, typer.Option(help="gRPC port the --web page reads the recording from.")
    ] = 9876,
    host: Annotated[
        str,
        typer.Option(
            help="Address --serve and --web listen on; anything but 127.0.0.1 exposes the data."
        ),
    ] = "127.0.0.1",
    ground_truth: Annotated[
        Path | None,
        typer.Option(help="Labeled dataset: overlay these true actions on the predicted ones."),
    ] = None,
    clip: Annotated[
        str | None, typer.Option(help="Clip id to show (track outputs; default the first).")
    ] = None,
    backend: Annotated[
        str | None, typer.Option(help="Tracker backend to show (track outputs).")
    ] = None,
) -> None:
    """Show a dataset episode, an eval run or a track output in Rerun.

    For a dataset episode: camera frames, named state/action series on the frame_index and
    timestamp timelines, and for augmented datasets the handle, end effector, the
    eef-to-handle arrow, the hinge axis (from extras/) and the door openness. For an eval
    run folder: per-episode success and door openness, and the run summary. For a track
    output: a clip with its tracks (visible green, occluded red, short tails) beside the
    simulator ground truth. Every recording carries its layout (a Rerun blueprint)."""
    from contextlib import nullcontext

    from pipelines.view import (
        Sink,
        grpc_server,
        view_dataset,
        view_eval_run,
        view_track_clip,
        web_server,
    )

    if sum([rrd is not None, spawn, serve is not None, web]) != 1:
        _fail("choose exactly one of --rrd OUT, --spawn, --serve PORT, --web")
    is_run = (path / "episodes.parquet").exists() and (path / "summary.json").exists()
    is_track = (path / "clips.parquet").exists()
    with user_errors():
        server = (
            grpc_server(serve, host)
            if serve is not None
            else (web_server(port, grpc_port, host) if web else nullcontext())
        )
        with server as served:
            url = served.grpc_url if web else served
            sink = Sink(rrd, spawn, url)
            if ground_truth is not None:
                from pipelines.view import view_labeled

                rows = view_labeled(path, episode, ground_truth, sink)
            elif is_track:
                rows = view_track_clip(path, clip, backend, sink)
            elif is_run:
                rows = view_eval_run(path, sink)
            else:
                rows = view_dataset(path, episode, sink)
            where = (
                f"wrote {rrd}"
                if rrd
                else (
                    "spawned viewer"
                    if spawn
                    else (f"serving on {url}" if web else f"serving on {url} (rerun {url})")
                )
            )
            what = (
                f"{max(rows.values(), default=0)} episodes"
                if is_run and ground_truth is None
                else (
                    "one clip"
                    if is_track and ground_truth is None
                    else f"episode {episode}, {max(rows.values(), default=0)} frames"
                )
            )
            console.print(f"{where}: {what}, {len(rows)} entities", markup=False)
            if serve is not None:
                typer.prompt("press enter to stop serving", default="", show_default=False)
            if web:
                _serve_until_interrupted(served)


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


@app.command()
def query(
    paths: Annotated[
        list[Path], typer.Argument(help="Datasets (v3.0 or v2.1) and/or eval run folders.")
    ],
    sql: Annotated[
        str, typer.Option("--sql", "-q", help="SQL over the views frames, episodes, tasks, evals.")
    ],
    format: Annotated[
        str, typer.Option(help="table, csv (lists as JSON text), json or parquet.")
    ] = "table",
    out: Annotated[
        Path | None,
        typer.Option(help="Write the result to this file (required for parquet; not inside PATH)."),
    ] = None,
    allow_external_access: Annotated[
        bool,
        typer.Option(
            help="Let the SQL read and write files other than the views (read_csv, COPY TO...)."
        ),
    ] = False,
    max_memory: Annotated[
        str,
        typer.Option(
            help="DuckDB's memory limit, e.g. 4G: larger aggregations and sorts spill to its "
            "temporary directory (.tmp in the working directory)."
        ),
    ] = "1G",
) -> None:
    """Run SQL over datasets and eval runs with DuckDB, reading the files in place.

    Views: frames (one row per frame; vector elements also as "feature.name" columns),
    episodes (joined with extras ep_meta.json), tasks, evals. The SQL can touch no other
    file unless --allow-external-access. Example:

      demoforge query runs/demo/door_demo -q "SELECT success, avg(length) FROM episodes GROUP BY 1"
    """
    from pipelines.query import FORMATS, check_output_path, format_table
    from pipelines.query import query as run_query

    if format not in FORMATS:
        _fail(f"unknown format {format!r}; use {', '.join(FORMATS)}")
    if format == "parquet" and out is None:
        _fail("--format parquet needs --out FILE")
    with user_errors(writing=out):
        if out is not None:
            check_output_path(out, paths)
        table = run_query(
            paths,
            sql,
            allow_external_access=allow_external_access,
            memory_limit=parse_memory(max_memory),
        )
        text = format_table(table, format, out, inputs=paths)
    if text:
        typer.echo(text)


TrustRemoteCode = Annotated[
    bool,
    typer.Option(
        help="Let a lerobot: checkpoint's processor import the module paths it names "
        "(runs code from the checkpoint)."
    ),
]


def _trust_remote_code(trust: bool) -> None:
    """Pass --trust-remote-code to every process that builds the policy (workers too)."""
    from evaluators.policies.registry import TRUST_REMOTE_CODE_ENV

    if trust:
        os.environ[TRUST_REMOTE_CODE_ENV] = "1"
    else:
        os.environ.pop(TRUST_REMOTE_CODE_ENV, None)


eval_app = typer.Typer(
    help="Score policies in simulation and offline, and compare runs.", no_args_is_help=True
)
app.add_typer(eval_app, name="eval")


@eval_app.command("sim")
def eval_sim_cmd(
    policy: Annotated[str, typer.Option(help=f"Policy spec: {spec_usage()}.")],
    out: Annotated[Path, typer.Option(help="Run folder to write (must not exist).")],
    env: Annotated[
        str, typer.Option(help="Simulation task: door (robosuite Door) or cabinet (two doors).")
    ] = "door",
    episodes: Annotated[int, typer.Option(min=1, help="Episodes, one seed each.")] = 50,
    seed: Annotated[
        int, typer.Option(help="Seed of the first episode; episode i uses seed + i.")
    ] = 1000,
    max_steps: Annotated[int, typer.Option(min=1, help="Steps per episode at most.")] = 500,
    workers: Annotated[
        int, typer.Option(min=1, help="Worker processes; results do not depend on it.")
    ] = 1,
    executor: ExecutorOpt = "local",
    ray_address: RayAddressOpt = None,
    shard_size: ShardSizeOpt = None,
    resume: ResumeOpt = False,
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
    trust_remote_code: TrustRemoteCode = False,
) -> None:
    """Roll a policy out in simulation on seeded episodes and measure its success rate.

    Writes episodes.parquet and summary.json (success rate with a Wilson 95% interval), videos
    and a Rerun recording when asked."""
    _trust_remote_code(trust_remote_code)
    from pipelines.evaluate import SimEvalConfig, eval_sim
    from pipelines.machinery.guard import check_config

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
        executor=executor,
        ray_address=ray_address,
        resume=resume,
        shard_size=shard_size,
        placement=placement,
    )
    with user_errors():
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
        f"wrote {out}: {policy} success ({criterion}) {summary['successes']}/"
        f"{summary['episodes']} = {summary['success_rate']:.1%} (Wilson 95% [{low:.1%}, "
        f"{high:.1%}]), median steps {summary['steps_median']:.0f}; closed within 2 cm of the "
        f"handle in {progress['closed_near_handle_episodes']}, median closest approach "
        f"{progress['min_handle_distance_m_median'] * 100:.1f} cm, median max openness "
        f"{progress['max_door_openness_median']:.2f}",
        markup=False,
    )


@eval_app.command("offline")
def eval_offline_cmd(
    policy: Annotated[str, typer.Option(help=f"Policy spec: {spec_usage()}.")],
    dataset: Annotated[Path, typer.Option(help="Dataset with the held-out demonstrations.")],
    out: Annotated[Path, typer.Option(help="Run folder to write (must not exist).")],
    episodes: Annotated[str | None, typer.Option(help="Episodes to score, e.g. 15-19.")] = None,
    trust_remote_code: TrustRemoteCode = False,
    allow_training_episodes: Annotated[
        bool,
        typer.Option(
            help="Score episodes the checkpoint was trained on (flagged in the summary) "
            "instead of refusing."
        ),
    ] = False,
) -> None:
    """Score a policy's actions against the recorded ones of held-out episodes.

    The episodes are checked against the checkpoint's train_config.json. One-step,
    whole-chunk-at-every-frame and open-loop queue errors, per dimension in action units and
    normalised, gripper accuracy and balanced accuracy, and the constant-predictor baseline
    beside each."""
    _trust_remote_code(trust_remote_code)
    from pipelines.evaluate import OfflineEvalConfig, eval_offline
    from pipelines.machinery.guard import check_config

    cfg = OfflineEvalConfig(
        policy=policy,
        dataset=dataset,
        out=out,
        episodes=parse_episode_spec(episodes),
        allow_training_episodes=allow_training_episodes,
    )
    with user_errors():
        check_config(cfg)
        with progress_bar() as bar:
            total = len(cfg.episodes) if cfg.episodes else None
            task = bar.add_task(f"offline {policy}", total=total, status="")
            summary = eval_offline(cfg, on_episode=lambda ep: bar.update(task, advance=1))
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
    """Compare two eval runs, paired on the seeds (or episodes) they share.

    Sim runs: success difference with Newcombe's 95% interval and the exact McNemar p-value;
    offline runs: per-dimension error differences."""
    import json

    from rich.table import Table
    from rich.text import Text

    from pipelines.evaluate import compare_rows, compare_runs

    if format not in ("table", "json"):
        _fail(f"unknown format {format!r}; use table or json")
    with user_errors():
        result = compare_runs(run_a, run_b)
    if format == "json":
        typer.echo(json.dumps(result, indent=2))
        return
    table = Table(title=f"eval compare ({result['kind']})")
    table.add_column("figure")
    table.add_column("value")
    for figure, value in compare_rows(result):
        table.add_row(Text(figure), Text(value))
    console.print(table)


def _preset_help() -> str:
    from pipelines.train import PRESETS

    return "; ".join(
        f"{name}: {p.policy}, {p.steps} steps, batch {p.batch_size} ({p.doc})"
        for name, p in PRESETS.items()
    )


def parse_policy_options(items: list[str]) -> dict:
    """``["optimizer_lr=3e-4", "use_vae=false"]`` -> ``{"optimizer_lr": 3e-4, "use_vae":
    False}``: values parse as JSON (numbers, true/false, null, lists), else stay strings."""
    import json

    options = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or not key.strip():
            _fail(f"bad --policy-option {item!r}: expected KEY=VALUE, e.g. optimizer_lr=3e-4")
        try:
            options[key.strip()] = json.loads(text)
        except json.JSONDecodeError:
            options[key.strip()] = text
    return options


@app.command()
def train(
    dataset: Annotated[Path, typer.Argument(help="LeRobot v3.0 dataset to train on.")],
    out: Annotated[
        Path, typer.Argument(help="Folder to write; the checkpoint lands in OUT/pretrained_model.")
    ],
    preset: Annotated[str, typer.Option(help="Training recipe.")] = "tiny-act",
    policy: Annotated[
        str | None, typer.Option(help="LeRobot policy type (default: the preset's).")
    ] = None,
    steps: Annotated[
        int | None, typer.Option(min=1, help="Optimiser steps (default: the preset's).")
    ] = None,
    batch_size: Annotated[
        int | None, typer.Option(min=1, help="Batch size (default: the preset's).")
    ] = None,
    lr: Annotated[
        float | None, typer.Option(min=0, help="Learning rate (policy.optimizer_lr).")
    ] = None,
    chunk_size: Annotated[
        int | None, typer.Option(min=1, help="Actions predicted per call.")
    ] = None,
    n_action_steps: Annotated[
        int | None, typer.Option(min=1, help="Actions executed per call (<= chunk size).")
    ] = None,
    dim_model: Annotated[int | None, typer.Option(min=1, help="Transformer width (ACT).")] = None,
    vae: Annotated[bool | None, typer.Option(help="ACT's VAE objective.")] = None,
    policy_option: Annotated[
        list[str] | None,
        typer.Option(help="Any field of the policy's lerobot config, KEY=VALUE (repeatable)."),
    ] = None,
    threads: Annotated[
        int,
        typer.Option(
            min=1,
            help="torch threads of the training process. One is fastest on a shared machine "
            "(0.13 s a tiny-ACT step, against 1-2 s with every thread); two one-thread "
            "trainings can run side by side on two cores.",
        ),
    ] = 1,
    seed: Annotated[int, typer.Option()] = 0,
    episodes: Annotated[str | None, typer.Option(help="Training episodes, e.g. 0-15.")] = None,
) -> None:
    """Train a LeRobot policy with lerobot-train itself, offline on the CPU.

    No hub, no wandb, no pretrained backbone; evaluate the result with
    lerobot:OUT/pretrained_model. lerobot-train's log is written to OUT/train_log.txt as it
    runs. Options given explicitly override the preset's."""
    from pipelines.machinery.guard import check_config
    from pipelines.train import (
        PRESETS,
        TrainConfig,
        TrainError,
        checked_policy_kwargs,
        train_policy,
    )

    named = {
        "optimizer_lr": lr,
        "chunk_size": chunk_size,
        "n_action_steps": n_action_steps,
        "dim_model": dim_model,
        "use_vae": vae,
    }
    kwargs = {k: v for k, v in named.items() if v is not None}
    kwargs |= parse_policy_options(policy_option or [])
    if lr is not None and not math.isfinite(lr):
        _fail(f"--lr must be a finite number, got {lr}")
    with user_errors():
        if preset not in PRESETS:
            raise SpecError(f"unknown preset {preset!r}; choose {', '.join(PRESETS)}")
        cfg = TrainConfig(
            dataset=dataset,
            out=out,
            preset=preset,
            policy=policy,
            steps=steps,
            batch_size=batch_size,
            seed=seed,
            episodes=parse_episode_spec(episodes),
            threads=threads,
            policy_kwargs=kwargs,
        )
        try:  # train.py's checks raise ValueError: here they are option errors
            policy_type, total, _, resolved = cfg.resolved()
            checked_policy_kwargs(policy_type, resolved)
        except ValueError as exc:
            raise SpecError(str(exc)) from exc
    with user_errors():
        check_config(cfg)
        try:
            path = run_with_progress(
                f"lerobot-train {policy_type}",
                total,
                lambda tick: train_policy(cfg, loss_ticker(tick)),
            )
        except TrainError as exc:  # lerobot-train's own failure: its output's end is the message
            _fail(str(exc))
    console.print(f"wrote {path}", markup=False)


idm_app = typer.Typer(help="Inverse-dynamics models (UniPi): train on episodes with actions.")
app.add_typer(idm_app, name="idm")


def _parse_device(device: str) -> str:
    if device not in ("auto", "cpu", "cuda"):
        _fail(f"unknown device {device!r}; use auto, cpu or cuda")
    return device


@idm_app.command("train")
def idm_train_cmd(
    dataset: Annotated[Path, typer.Argument(help="LeRobot dataset with actions and video.")],
    out: Annotated[Path, typer.Argument(help="Model folder to write (must not exist).")],
    camera: Annotated[
        str | None, typer.Option(help="Camera to learn from (default: the only one).")
    ] = None,
    frame_gap: Annotated[int, typer.Option(min=1, help="k: the model sees (o_t, o_t+k).")] = 1,
    episodes: Annotated[
        str | None,
        typer.Option(
            help="Episodes to learn from, e.g. 0-17 (default: all); leave failed or action-free "
            "ones out here."
        ),
    ] = None,
    val_episodes: Annotated[
        str | None,
        typer.Option(
            help="Held-out validation episodes among them, e.g. 16-19 (default: the last 20%)."
        ),
    ] = None,
    steps: Annotated[int, typer.Option(min=1, help="Optimiser steps per ensemble member.")] = 2000,
    batch: Annotated[int, typer.Option(min=1, help="Transitions per batch.")] = 32,
    lr: Annotated[float, typer.Option(help="Adam learning rate (UniPi: 1e-4).")] = 1e-4,
    warmup: Annotated[int, typer.Option(min=0, help="Linear warm-up steps.")] = 200,
    val_every: Annotated[int, typer.Option(min=1, help="Validate every N steps.")] = 250,
    image_size: Annotated[int, typer.Option(min=8, help="Frames are resized to this square.")] = 32,
    channels: Annotated[int, typer.Option(min=1, help="Convolution channels.")] = 32,
    shift: Annotated[
        int,
        typer.Option(
            min=0, help="Random-shift augmentation: both frames moved by up to N px (0: none)."
        ),
    ] = 0,
    with_state: Annotated[
        bool, typer.Option(help="Also feed observation.state of both frames.")
    ] = False,
    device: Annotated[str, typer.Option(help="auto (CUDA when present), cpu or cuda.")] = "auto",
    ensemble: Annotated[
        int, typer.Option(min=1, help="K members with seeds S..S+K-1 (uncertainty).")
    ] = 1,
    seed: Annotated[int, typer.Option(help="Seed of the first member.")] = 0,
    threads: Annotated[
        int, typer.Option(min=0, help="torch CPU threads (0: torch's default).")
    ] = 0,
    max_memory: MaxMemoryOpt = None,
) -> None:
    """Train UniPi's inverse-dynamics model on a dataset's episodes that have actions.

    The best validation checkpoint of each member is kept. Writes model.safetensors,
    config.json, metrics.json and train_log.jsonl."""
    from labelers.idm import TrainSettings
    from pipelines.idm import IDMTrainConfig, train_on_dataset
    from pipelines.machinery.guard import check_config

    if threads:
        import torch

        torch.set_num_threads(threads)
    settings = TrainSettings(
        steps=steps,
        batch=batch,
        lr=lr,
        warmup_steps=warmup,
        val_every=val_every,
        seed=seed,
        ensemble=ensemble,
        device=_parse_device(device),
        shift=shift,
    )
    with user_errors():
        cfg = IDMTrainConfig(
            dataset=dataset,
            out=out,
            camera=camera,
            frame_gap=frame_gap,
            val_episodes=parse_episode_spec(val_episodes),
            image_size=image_size,
            channels=channels,
            with_state=with_state,
            settings=settings,
            episodes=parse_episode_spec(episodes),
            max_memory=parse_memory(max_memory),
        )
    with user_errors():
        check_config(cfg)
        with progress_bar() as bar:
            task = bar.add_task("idm train", total=steps * ensemble, status="")

            def tick(row: dict) -> None:
                status = f"member {row['seed'] - seed + 1}/{ensemble} loss {row['loss']:.3f}"
                if "val_mse" in row:
                    status += f" val mse {row['val_mse']:.2e}"
                bar.update(task, advance=1, status=status)

            metrics = train_on_dataset(cfg, on_step=tick)
    ens, const = metrics["ensemble"], metrics["constant_mean"]
    r2 = ", ".join(f"{k} {v:.2f}" for k, v in ens["r2"].items() if v is not None)
    console.print(
        f"wrote {out}: validation R² {r2}; MSE {ens['mse_mean']:.3g} (constant mean "
        f"{const['mse_mean']:.3g}); gripper accuracy {ens['gripper_accuracy']:.1%}"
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


@label_app.command("run", hidden=True)
def label_cmd(
    source: Annotated[
        Path, typer.Argument(help="Action-free LeRobot dataset, or a folder of .mp4 files.")
    ],
    out: Annotated[Path, typer.Argument(help="Labeled dataset to write (v3.0; must not exist).")],
    idm: Annotated[Path, typer.Option(help="Model folder written by idm train.")],
    camera: Annotated[
        str | None, typer.Option(help="Source camera (must be the model's; default: it).")
    ] = None,
    workers: WorkersOpt = 1,
    executor: ExecutorOpt = "local",
    ray_address: RayAddressOpt = None,
    resume: ResumeOpt = False,
    device: Annotated[str, typer.Option(help="auto (CUDA when present), cpu or cuda.")] = "auto",
    shard_size: Annotated[int, typer.Option(min=1, help="Episodes per shard.")] = 4,
    threads: Annotated[
        int, typer.Option(min=0, help="torch CPU threads per worker (0: torch's default).")
    ] = 0,
    annotated: Annotated[
        str | None,
        typer.Option(
            help="Episodes that keep their recorded actions (from SOURCE's ground_truth/) "
            "instead of labels, e.g. 0-17: annotated + labeled data for training a policy."
        ),
    ] = None,
    max_memory: MaxMemoryOpt = None,
) -> None:
    """Label every frame transition of every video with the IDM's predicted action.

    Writes a LeRobot v3.0 dataset (videos copied) with action (the training dataset's names
    and order), action.std (ensemble spread, K > 1), provenance and the model's validation
    metrics on the card."""
    from pipelines.label import LabelConfig, label
    from pipelines.machinery.guard import check_config

    with user_errors():
        gpus = 0.0 if device == "cpu" else float(executor == "ray" and _cuda_available())
        cfg = LabelConfig(
            source=source,
            out=out,
            idm=idm,
            camera=camera,
            device=_parse_device(device),
            executor=executor_config(executor, workers, ray_address, gpus),
            resume=resume,
            shard_size=shard_size,
            threads=threads,
            annotated=parse_episode_spec(annotated) or [],
            max_memory=parse_memory(max_memory),
        )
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
    console.print(f"wrote {out}: {frames} frames labeled in {len(summaries)} shards")


def _cuda_available() -> bool:
    import torch

    return torch.cuda.is_available()


def labeling_idm(labeled: Path) -> Path:
    """The IDM folder that the card of ``labeled`` says labeled it."""
    from pipelines.cards import read_card_meta

    meta = read_card_meta(labeled)
    steps = [p for p in (meta.provenance if meta else []) if p.step == "label"]
    if not steps or not steps[-1].parameters.get("idm"):
        raise SpecError(f"{labeled}: the card names no IDM that labeled it; pass --idm MODEL")
    return Path(steps[-1].parameters["idm"])


@label_app.command("score")
def label_score_cmd(
    labeled: Annotated[Path, typer.Argument(help="Dataset written by label.")],
    ground_truth: Annotated[
        Path, typer.Option(help="ground_truth/actions.parquet, or the action-free dataset.")
    ],
    out: Annotated[
        Path | None, typer.Option(help="Score folder (default: LABELED_score next to LABELED).")
    ] = None,
    sim: Annotated[
        bool, typer.Option(help="Also execute labeled, true and zero actions in simulation.")
    ] = False,
    workers: Annotated[int, typer.Option(min=1, help="Processes for --sim.")] = 1,
    episodes: Annotated[
        str | None,
        typer.Option(
            help="Episodes to score, e.g. 18-36 (default: all): leave out annotated or failed ones."
        ),
    ] = None,
    follow: Annotated[
        bool,
        typer.Option(
            help="With --sim: also execute each video with the IDM closed-loop (UniPi): at every "
            "step it sees the live frame and the video's next frame."
        ),
    ] = False,
    idm: Annotated[
        Path | None,
        typer.Option(help="IDM for --follow (default: the one the card says labeled LABELED)."),
    ] = None,
) -> None:
    """Score labels against the true actions, and optionally in simulation.

    Per-dimension R², MSE and gripper accuracy against the true actions; with --sim, success
    and end-effector error of the labels executed open-loop from each episode's saved initial
    state, beside the true actions (upper bound) and zero actions (lower bound). Writes
    score.parquet (per episode) and summary.json, queryable with demoforge query."""
    from pipelines.label import ScoreConfig, score_labels

    out = out or labeled.with_name(f"{labeled.name}_score")
    with user_errors():
        with console.status("scoring labels" + (" (simulating)" if sim else "")):
            if follow and not sim:
                raise SpecError("--follow executes videos in simulation: add --sim")
            cfg = ScoreConfig(
                labeled,
                ground_truth,
                out,
                sim,
                workers,
                episodes=parse_episode_spec(episodes),
                follow_idm=(idm or labeling_idm(labeled)) if follow else None,
            )
            summary = score_labels(cfg)
    r2 = ", ".join(f"{k} {v:.2f}" for k, v in summary["r2"].items() if v is not None)
    console.print(
        f"wrote {out}: R² {r2}; MSE {summary['mse_mean']:.3g}; "
        f"gripper accuracy {summary['gripper_accuracy']:.1%}"
    )
    if sim:
        s = summary["sim"]
        names = {"labeled": "labels", "true": "true actions", "zero": "zero actions"}
        names |= {"follow": "video followed by the IDM"} if follow else {}
        console.print(
            "re-execution success: "
            + ", ".join(f"{n} {s[k]['successes']}/{s['episodes']}" for k, n in names.items()),
            markup=False,
        )


@app.command()
def track(
    source: Annotated[
        Path,
        typer.Argument(help="LeRobot dataset (v3.0 or v2.1) or a folder of mp4/mkv/webm files."),
    ],
    out: Annotated[Path, typer.Argument(help="Output folder (must not exist).")],
    camera: Annotated[
        str | None, typer.Option(help="Camera stream, e.g. agentview (default: the first).")
    ] = None,
    clip_seconds: Annotated[float, typer.Option(help="Clip length in seconds.")] = 4.5,
    stride_seconds: Annotated[
        float | None, typer.Option(help="Seconds between clip starts (default: clip length).")
    ] = None,
    min_seconds: Annotated[
        float, typer.Option(help="Videos shorter than this give no clip (they are counted).")
    ] = 4.0,
    grid: Annotated[int, typer.Option(help="Queries: a grid x grid lattice on frame 0.")] = 20,
    margin: Annotated[
        float | None, typer.Option(help="Grid margin in pixels (default 5% of the short side).")
    ] = None,
    jitter: Annotated[
        float, typer.Option(help="Jitter grid points by this fraction of a cell.")
    ] = 0.0,
    backend: Annotated[str, typer.Option(help="Tracker backend(s), comma-separated.")] = "lk",
    ground_truth: Annotated[
        str, typer.Option(help="auto (when extras/ holds simulator states), on or off.")
    ] = "auto",
    episodes: Annotated[
        str | None, typer.Option(help="Episodes (or video numbers), e.g. 0,3,5-9.")
    ] = None,
    workers: WorkersOpt = 1,
    executor: ExecutorOpt = "local",
    ray_address: RayAddressOpt = None,
    shard_size: ShardSizeOpt = None,
    resume: ResumeOpt = False,
    as_features: Annotated[
        Path | None,
        typer.Option(
            help="Also write a copy of the dataset here with per-frame observation.tracks.<camera> "
            "and observation.tracks_visible.<camera> of the first backend."
        ),
    ] = None,
    max_memory: MaxMemoryOpt = None,
) -> None:
    """Cut videos into clips and track a grid of points through each clip (Track2Act style).

    The grid is put on each clip's first frame, first and last frames are kept, and each
    tracker is scored against simulator ground truth when the dataset has saved states. Pixel
    (x, y), (0, 0) at the top-left corner of the top-left pixel."""
    from pipelines.machinery.guard import check_config
    from pipelines.track import ClipSpec, TrackConfig, check_as_features, check_settings
    from pipelines.track import track as run_track

    with user_errors():
        cfg = TrackConfig(
            source=source,
            out=out,
            camera=camera,
            clips=ClipSpec(clip_seconds, stride_seconds, min_seconds),
            grid=grid,
            margin=margin,
            jitter=jitter,
            backends=tuple(b.strip() for b in backend.split(",") if b.strip()),
            ground_truth=ground_truth,
            episodes=parse_episode_spec(episodes),
            shard_size=shard_size,
            executor=executor_config(executor, workers, ray_address),
            resume=resume,
            max_memory=parse_memory(max_memory),
        )
        check_settings(cfg)
        check_config(cfg)
        if as_features is not None:  # the tracks written to OUT are read by --as-features
            check_as_features(source, out, as_features)
        with progress_bar() as bar:
            task = bar.add_task("track", total=None, status="")
            report = run_track(
                cfg,
                on_shard=lambda shard, summary, resumed: bar.update(
                    task, advance=len(shard.items), status=f"{summary['clips']} clips"
                ),
            )
    if report.skipped:
        console.print(f"{out} is complete already (--resume): nothing to do")
        return
    console.print(
        f"wrote {report.out}: {report.clips} clips from {report.videos} videos "
        f"({len(report.videos_without_clip)} too short for a clip)"
    )
    for name, m in report.metrics.items():
        if "average_jaccard" in m:
            console.print(
                f"  {name}: AJ {m['average_jaccard']:.3f}  δ_avg {m['delta_avg']:.3f}  "
                f"OA {m['occlusion_accuracy']:.3f}  ({m['frames_per_second']:.0f} frames/s)"
            )
    if as_features is not None:
        from pipelines.track import write_track_features

        with user_errors():
            written = write_track_features(source, out, as_features, cfg.backends[0], cfg.executor)
        console.print(f"wrote {written.out}: {written.episodes} episodes with track features")


@app.command()
def demo(
    out: Annotated[Path, typer.Option(help="Folder for everything the demo writes.")] = Path(
        "runs/demo"
    ),
    episodes: Annotated[
        int, typer.Option(min=6, help="Episodes of the demo dataset (the last 4 are held out).")
    ] = 12,
    workers: Annotated[int, typer.Option(min=1, help="Worker processes for simulation.")] = 2,
    overwrite: Annotated[
        bool,
        typer.Option(
            help="Replace a folder an earlier demo wrote (any other existing folder is refused)."
        ),
    ] = True,
) -> None:
    """Run every pipeline on a dataset it collects itself and print a summary table."""
    from pipelines.demo import run_demo

    with user_errors():
        run_demo(out, episodes=episodes, workers=workers, overwrite=overwrite)
