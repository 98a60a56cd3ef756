"""``demoforge view``: a dataset episode in Rerun, laid out like lerobot-dataset-viz (camera
frames, ``state`` and ``action`` as named time series on ``frame_index`` and ``timestamp``)
plus, for augmented datasets, the handle and end effector in 3D with the eef-to-handle arrow,
the door's hinge axis and its openness."""

from __future__ import annotations

import socket
import subprocess
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from demoforge.errors import DemoforgeError, InputError, OptionError
from demoforge.pipelines.machinery.dataset_io import DatasetView, open_dataset, read_video_frames
from demoforge.pipelines.machinery.guard import output_guard, output_path

HANDLE_KEYS = (
    "observation.handle_pos",
    "observation.handle_to_eef_pos",
    "observation.door_openness",
)
HINGE_ARROW_M = 0.3  # drawn length of the hinge axis


def panels(timeline: str) -> tuple:
    """Side panels of every layout: the time panel open on ``timeline`` (its stream tree names
    every entity), the blueprint and selection panels folded away."""
    return (
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="expanded", timeline=timeline),
    )


def _camera_views(video_keys: list[str]) -> list:
    return [
        rrb.Spatial2DView(origin=key, contents=[key], name=key.rsplit(".", 1)[-1])
        for key in video_keys
    ]


WORLD_PATHS = ("world/handle", "world/eef", "world/eef_to_handle")
HINGE_PATH = "world/hinge_axis"


def dataset_blueprint(
    video_keys: list[str],
    series: list[str],
    has_handle: bool,
    has_hinge: bool,
    eye: tuple[np.ndarray, np.ndarray] | None = None,
) -> rrb.Blueprint:
    """A dataset episode: the cameras, beside them the 3-D scene (handle, end effector, the
    eef-to-handle arrow and the hinge axis; seen from ``eye`` = (position, look target) when
    given) and the time series (``series`` of ``state``, ``action``, then the door openness),
    every view naming its entity paths."""
    names = {"state": "observation.state", "action": "action"}
    plots = [rrb.TimeSeriesView(origin=p, contents=[p], name=names.get(p, p)) for p in series]
    columns: list = []
    if video_keys:
        columns.append(rrb.Vertical(*_camera_views(video_keys)))
    if has_handle:
        world = [*WORLD_PATHS, *([HINGE_PATH] if has_hinge else [])]
        controls = (
            rrb.EyeControls3D(position=eye[0], look_target=eye[1], eye_up=(0.0, 0.0, 1.0))
            if eye is not None
            else None
        )
        columns.append(
            rrb.Spatial3DView(
                origin="world", contents=world, name="world (m)", eye_controls=controls
            )
        )
        plots.append(rrb.TimeSeriesView(origin="door", contents=["door"], name="door openness"))
    columns.append(rrb.Vertical(*plots))
    return rrb.Blueprint(rrb.Horizontal(*columns), *panels("frame_index"))


EYE_DIRECTION = np.array([-1.0, -0.8, 0.7]) / np.linalg.norm([-1.0, -0.8, 0.7])


def scene_eye(view: DatasetView, episode: int) -> tuple[np.ndarray, np.ndarray]:
    """Where the 3-D view first looks from and at: the middle of the handle's and the end
    effector's path, from behind the robot (-x), to its right and above, far enough to see
    both paths and the hinge beside them."""
    handle = view.column(episode, "observation.handle_pos").reshape(-1, 3)
    eef = handle - view.column(episode, "observation.handle_to_eef_pos").reshape(-1, 3)
    points = np.concatenate([handle, eef])
    low, high = points.min(axis=0), points.max(axis=0)
    target = (low + high) / 2
    radius = max(0.4, float(np.linalg.norm(high - low)) / 2)
    return target + 2.2 * radius * EYE_DIRECTION, target


def blueprint(
    view: DatasetView, has_handle: bool, has_hinge: bool | None = None, episode: int | None = None
) -> rrb.Blueprint:
    """:func:`dataset_blueprint` for the episodes of ``view`` (the 3-D eye set for
    ``episode`` when given)."""
    series = [
        p for p, k in (("state", "observation.state"), ("action", "action")) if k in view.features
    ]
    has_hinge = has_handle and view.extras_dir.is_dir() if has_hinge is None else has_hinge
    eye = scene_eye(view, episode) if has_handle and episode is not None else None
    return dataset_blueprint(list(view.video_keys), series, has_handle, has_hinge, eye)


def eval_blueprint(series: list[str]) -> rrb.Blueprint:
    """An eval run: one plot per per-episode number (``episodes/<name>``) on the ``episode``
    timeline, beside the run summary."""
    plots = [
        rrb.TimeSeriesView(origin=f"episodes/{n}", contents=[f"episodes/{n}"], name=n)
        for n in series
    ]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Grid(*plots, name="per episode"),
            rrb.TextDocumentView(origin="summary", contents=["summary"], name="summary"),
            column_shares=[3, 1],
        ),
        *panels("episode"),
    )


def labeled_blueprint(video_keys: list[str], names: list[str]) -> rrb.Blueprint:
    """A labeled episode: the cameras beside one plot per action dimension with its true and
    predicted labels (``actions/<name>/true``, ``actions/<name>/predicted``)."""
    plots = [
        rrb.TimeSeriesView(
            origin=f"actions/{n}", contents=[f"actions/{n}/true", f"actions/{n}/predicted"], name=n
        )
        for n in names
    ]
    columns = [rrb.Vertical(*_camera_views(video_keys))] if video_keys else []
    return rrb.Blueprint(rrb.Horizontal(*columns, rrb.Grid(*plots)), *panels("frame_index"))


TRACK_LAYERS = ("image", "visible", "occluded", "tails")  # entities under each track view


def track_blueprint(backend: str, has_gt: bool) -> rrb.Blueprint:
    """A track clip: the frames with the predicted tracks of ``backend`` and, side by side, the
    simulator ground truth."""
    origins = [("prediction", backend)] + (
        [("ground_truth", "simulator ground truth")] if has_gt else []
    )
    views = [
        rrb.Spatial2DView(origin=o, contents=[f"{o}/{layer}" for layer in TRACK_LAYERS], name=n)
        for o, n in origins
    ]
    return rrb.Blueprint(rrb.Horizontal(*views), *panels("frame_index"))


def _hinge(view: DatasetView, episode: int) -> tuple[np.ndarray, np.ndarray] | None:
    """Hinge anchor and axis (T, 3) of the episode's target door, from its saved states."""
    if not view.extras_dir.is_dir():
        return None
    from demoforge.extractors.episode_features import episode_features

    extras = view.extras(episode)
    fixture = (extras.ep_meta.get("fixture_refs") or {}).get("fxtr")
    features = episode_features(episode, extras.model_path, extras.states, fixture=fixture)
    return features.hinge_anchor, features.hinge_axis


def log_episode(view: DatasetView, episode: int, rec: rr.RecordingStream) -> dict[str, int]:
    """Log one episode to ``rec``; returns rows logged per entity path."""
    ep = view.episode(episode)
    frames = view.frames(episode)
    timestamps = np.asarray(frames["timestamp"].to_pylist(), dtype=np.float64)
    series = {"state": "observation.state", "action": "action"}
    values = {
        path: view.column(episode, key) for path, key in series.items() if key in view.features
    }
    for path, key in series.items():
        if key in view.features:
            rec.log(path, rr.SeriesLines(names=view.names(key)), static=True)
    has_handle = all(k in view.features for k in HANDLE_KEYS)
    handle = (
        {k: view.column(episode, k).reshape(ep.length, -1) for k in HANDLE_KEYS}
        if has_handle
        else {}
    )
    hinge = _hinge(view, episode) if has_handle else None
    if has_handle:
        rec.log("door", rr.SeriesLines(names=["door_openness"]), static=True)
    videos = {key: read_video_frames(*ep.videos[key], episode=episode) for key in view.video_keys}
    rows: dict[str, int] = {}

    def log(path: str, archetype) -> None:
        rec.log(path, archetype)
        rows[path] = rows.get(path, 0) + 1

    for t in range(ep.length):
        rec.set_time("frame_index", sequence=t)
        rec.set_time("timestamp", duration=float(timestamps[t]))
        for key, video in videos.items():
            if t < len(video):
                log(key, rr.Image(video[t]))
        for path, value in values.items():
            log(path, rr.Scalars(value[t]))
        if has_handle:
            handle_pos = handle["observation.handle_pos"][t]
            eef_pos = handle_pos - handle["observation.handle_to_eef_pos"][t]
            log("world/handle", rr.Points3D([handle_pos], radii=0.012, colors=[255, 140, 0]))
            log("world/eef", rr.Points3D([eef_pos], radii=0.012, colors=[30, 144, 255]))
            log(
                "world/eef_to_handle",
                rr.Arrows3D(origins=[eef_pos], vectors=[handle_pos - eef_pos]),
            )
            log("door", rr.Scalars(handle["observation.door_openness"][t]))
            if hinge is not None:
                log(
                    "world/hinge_axis",
                    rr.Arrows3D(origins=[hinge[0][t]], vectors=[hinge[1][t] * HINGE_ARROW_M]),
                )
    return rows


@dataclass(frozen=True)
class Sink:
    """Where a recording goes: exactly one of a ``.rrd`` file, a spawned viewer, or the gRPC
    URL of a running server (``grpc_server``)."""

    rrd: Path | None = output_path(None)  # must not exist
    spawn: bool = False
    serve_url: str | None = None


LOCALHOST = "127.0.0.1"


class ServeError(DemoforgeError, RuntimeError):
    """The ``rerun`` gRPC server could not be started."""


def rerun_executable() -> Path:
    """The ``rerun`` binary shipped with rerun-sdk (not its Python wrapper, so that stopping
    it stops the server)."""
    import rerun_cli

    return Path(rerun_cli.__file__).parent / "rerun"


def _wait_listening(
    host: str, ports: list[int], server: subprocess.Popen, what: str, timeout_s: float
) -> None:
    deadline = time.monotonic() + timeout_s
    waiting = list(ports)
    while waiting and time.monotonic() < deadline:
        if server.poll() is not None:
            err = server.stderr.read().decode(errors="replace") if server.stderr else ""
            raise ServeError(f"{what} on {host}:{ports} exited: {err.strip()[-400:]}")
        try:
            socket.create_connection((host, waiting[0]), timeout=0.2).close()
            waiting.pop(0)
        except OSError:
            time.sleep(0.1)
    if waiting:
        raise ServeError(f"{what} did not listen on {host}:{waiting[0]} within {timeout_s:.0f} s")


def _check_free(host: str, ports: list[int]) -> None:
    """Each port can be bound on ``host``: a server started on a port that another process
    holds would fail, and the wait for it would find the other process listening there."""
    for port in ports:
        with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as probe:
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as servers bind
            try:
                probe.bind((host, port))
            except OSError as exc:
                raise ServeError(
                    f"{host}:{port} is in use by another process ({exc.strerror}): choose "
                    "another port"
                ) from None


@contextmanager
def _rerun_server(arguments: list[str], host: str, ports: list[int], timeout_s: float):
    """The ``rerun`` binary run with ``arguments`` until the context exits; waits until it
    listens on every port of ``ports``. Its log (stderr) goes to a temporary file, read back
    for errors."""
    import tempfile

    what = f"rerun {' '.join(arguments[:1])}"
    _check_free(host, ports)
    with tempfile.TemporaryFile() as log:
        server = subprocess.Popen(
            [str(rerun_executable()), *arguments], stdout=subprocess.DEVNULL, stderr=log
        )
        try:
            try:
                _wait_listening(host, ports, server, what, timeout_s)
            except ServeError as exc:
                log.seek(0)
                raise ServeError(f"{exc}: {log.read().decode(errors='replace')[-400:]}") from None
            yield
        finally:
            server.terminate()
            try:
                server.wait(timeout=10)
            except subprocess.TimeoutExpired:
                server.kill()
                server.wait()


@contextmanager
def grpc_server(port: int, host: str = LOCALHOST, timeout_s: float = 20.0) -> Iterator[str]:
    """A ``rerun --serve-grpc`` server listening on ``host:port`` only (loopback unless told
    otherwise: rerun-sdk's own ``serve_grpc`` binds every interface); yields the URL a
    recording connects to. The server keeps the data for viewers connecting later
    (``rerun rerun+http://HOST:PORT/proxy``) and is stopped on exit."""
    with _rerun_server(
        ["--serve-grpc", "--bind", host, "--port", str(port)], host, [port], timeout_s
    ):
        yield f"rerun+http://{host}:{port}/proxy"


WILDCARD_HOSTS = ("0.0.0.0", "::", "")


def _machine_name() -> str:
    name = socket.getfqdn()
    return socket.gethostname() if name.startswith("localhost") else name


@dataclass(frozen=True)
class WebViewer:
    """Rerun's web viewer served over HTTP on ``host:web_port``, with the gRPC server its page
    reads the recording from on ``host:grpc_port``."""

    host: str
    web_port: int
    grpc_port: int

    @property
    def grpc_url(self) -> str:
        """Where a recording is sent."""
        return f"rerun+http://{self.host}:{self.grpc_port}/proxy"

    def page_url(self, host: str | None = None) -> str:
        """The page to open; ``host`` is the name the browser reaches this machine by (default:
        the bound address, this machine's name when that is a wildcard)."""
        from urllib.parse import quote

        if host is None:
            host = _machine_name() if self.host in WILDCARD_HOSTS else self.host
        grpc = quote(f"rerun+http://{host}:{self.grpc_port}/proxy", safe="")
        return f"http://{host}:{self.web_port}/?url={grpc}"

    def ssh_command(self) -> str:
        """The ``ssh -L`` line that forwards both ports from another machine; there,
        ``page_url("127.0.0.1")`` opens the viewer."""
        import getpass

        target = LOCALHOST if self.host in WILDCARD_HOSTS else self.host
        if ":" in target:
            target = f"[{target}]"
        forwards = " ".join(
            f"-L {port}:{target}:{port}" for port in (self.web_port, self.grpc_port)
        )
        return f"ssh -N {forwards} {getpass.getuser()}@{_machine_name()}"


@contextmanager
def web_server(
    web_port: int = 9090, grpc_port: int = 9876, host: str = LOCALHOST, timeout_s: float = 20.0
) -> Iterator[WebViewer]:
    """``rerun --serve-web``: Rerun's own web viewer (shipped in rerun-sdk) on
    ``host:web_port`` and its gRPC server on ``host:grpc_port``, both bound to ``host`` only
    (loopback unless told otherwise); stopped on exit. A recording sent to the yielded
    viewer's ``grpc_url`` is kept for every page that connects later."""
    arguments = [
        "--serve-web",
        "--bind",
        host,
        "--port",
        str(grpc_port),
        "--web-viewer-port",
        str(web_port),
    ]
    if host not in (LOCALHOST, "localhost", "::1"):
        # pages from this machine's other names may read the gRPC server (rerun allows only
        # localhost origins by default)
        arguments += ["--cors-allow-origin", f"http://*:{web_port}"]
    with _rerun_server(arguments, host, [web_port, grpc_port], timeout_s):
        yield WebViewer(host, web_port, grpc_port)


@contextmanager
def recording(
    recording_id: str, sink: Sink, layout: rrb.Blueprint, inputs: list[Path]
) -> Iterator[rr.RecordingStream]:
    """A recording stream sent to ``sink``; a ``.rrd`` (which must not exist, nor overlap
    ``inputs``) is written aside and renamed into place once logging finished without error
    (and removed otherwise)."""
    with output_guard(sink, inputs), _recording(recording_id, sink, layout) as rec:
        yield rec


@contextmanager
def _recording(
    recording_id: str, sink: Sink, layout: rrb.Blueprint
) -> Iterator[rr.RecordingStream]:
    rec = rr.RecordingStream(application_id="demoforge", recording_id=recording_id)
    tmp = None
    if sink.rrd is not None:
        Path(sink.rrd).parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(sink.rrd).with_name(f".{Path(sink.rrd).name}.tmp-{uuid.uuid4().hex[:8]}")
        rec.save(tmp, default_blueprint=layout)
    elif sink.spawn:
        rec.spawn(default_blueprint=layout)
    elif sink.serve_url is not None:
        rec.connect_grpc(sink.serve_url, default_blueprint=layout)
    try:
        yield rec
        rec.flush()
        if tmp is not None:
            rec.disconnect()
            tmp.replace(sink.rrd)
    finally:
        if tmp is not None:
            rec.disconnect()
            tmp.unlink(missing_ok=True)


def view_dataset(root: Path, episode: int = 0, sink: Sink = Sink()) -> dict[str, int]:
    """Show one dataset episode in ``sink``; returns rows logged per entity path."""
    view = open_dataset(root)
    view.episode(episode)  # an episode that does not exist fails before anything is written
    has_handle = all(k in view.features for k in HANDLE_KEYS)
    with recording(
        f"{Path(root).name}/episode_{episode}",
        sink,
        blueprint(view, has_handle, episode=episode),
        [Path(root)],
    ) as rec:
        return log_episode(view, episode, rec)


class EvalRunError(DemoforgeError, ValueError):
    """An eval run folder whose summary or episode table cannot be read."""


def read_eval_run(run: Path) -> tuple[dict, list[dict]]:
    """``summary.json`` and the rows of ``episodes.parquet`` of an eval run; errors name the file."""
    import json

    import pyarrow as pa
    import pyarrow.parquet as pq

    summary_path, table_path = Path(run) / "summary.json", Path(run) / "episodes.parquet"
    try:
        summary = json.loads(summary_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise EvalRunError(f"{summary_path}: cannot read the run summary: {exc}") from exc
    try:
        rows = pq.read_table(table_path).to_pylist()
    except (OSError, pa.ArrowException) as exc:
        raise EvalRunError(f"{table_path}: cannot read the episode table: {exc}") from exc
    if not isinstance(summary, dict) or any("episode" not in r for r in rows):
        raise EvalRunError(f"{Path(run)}: not an eval run (no summary object or episode column)")
    return summary, rows


def view_eval_run(run: Path, sink: Sink = Sink()) -> dict[str, int]:
    """An eval run in Rerun: every per-episode number of ``episodes.parquet`` (success, door
    openness, for offline runs the errors) on the ``episode`` timeline, and the run's
    summary; returns episodes logged per entity path. Per-frame rollouts are in the run's
    ``eval.rrd`` (``eval sim --rrd``); open both files in one viewer to see them together."""
    import json

    run = Path(run)
    summary, rows = read_eval_run(run)
    skip = {"episode", "seed"}
    series = [
        k
        for k, v in (rows[0].items() if rows else ())
        if k not in skip and isinstance(v, (bool, int, float))
    ]
    layout = eval_blueprint(series)
    counts = dict.fromkeys(series, 0)
    with recording(f"eval/{run.name}", sink, layout, [run]) as rec:
        text = rr.TextDocument(json.dumps(summary, indent=2), media_type="text/markdown")
        rec.log("summary", text, static=True)
        for row in rows:
            rec.set_time("episode", sequence=int(row["episode"]))
            for name in series:
                if row.get(name) is not None:
                    rec.log(f"episodes/{name}", rr.Scalars(float(row[name])))
                    counts[name] += 1
    return {f"episodes/{k}": v for k, v in counts.items()}


def view_labeled(
    root: Path, episode: int, ground_truth: Path, sink: Sink = Sink()
) -> dict[str, int]:
    """A labeled episode (``demoforge label``) with its true actions: the camera frames and,
    per action dimension, one plot with the true and the predicted series overlaid
    (``actions/<name>/true``, ``actions/<name>/predicted``) on ``frame_index``; returns rows
    logged per entity path."""
    from demoforge.pipelines.label import ground_truth_paths, read_ground_truth

    view = open_dataset(root)
    if "action" not in view.features:
        raise InputError(f"{root}: no action column: not a labeled dataset")
    names = view.names("action")
    truth, truth_names = read_ground_truth(ground_truth)
    if truth_names != names or episode not in truth:
        raise InputError(
            f"{ground_truth}: no true actions named {names} for episode {episode} of {root}"
        )
    predicted, true = view.column(episode, "action"), truth[episode]
    ep = view.episode(episode)
    layout = labeled_blueprint(list(view.video_keys), names)
    rows: dict[str, int] = {}
    inputs = [Path(root), *ground_truth_paths(ground_truth)]
    with recording(f"{Path(root).name}/labels_{episode}", sink, layout, inputs) as rec:
        for n in names:
            rec.log(
                f"actions/{n}/true",
                rr.SeriesLines(names="true", colors=[30, 144, 255]),
                static=True,
            )
            rec.log(
                f"actions/{n}/predicted",
                rr.SeriesLines(names="predicted", colors=[255, 140, 0]),
                static=True,
            )
        videos = {
            key: read_video_frames(*ep.videos[key], episode=episode) for key in view.video_keys
        }
        for t in range(ep.length):
            rec.set_time("frame_index", sequence=t)
            for key, video in videos.items():
                if t < len(video):
                    rec.log(key, rr.Image(video[t]))
                    rows[key] = rows.get(key, 0) + 1
            for i, n in enumerate(names):
                for kind, values in (("true", true), ("predicted", predicted)):
                    path = f"actions/{n}/{kind}"
                    rec.log(path, rr.Scalars(float(values[t, i])))
                    rows[path] = rows.get(path, 0) + 1
    return rows


TRACK_TAIL = 5  # frames of past positions drawn behind each point
VISIBLE_RGB, OCCLUDED_RGB = (40, 220, 60), (230, 40, 40)


def _clip_frames(track_dir: Path, clip: dict) -> np.ndarray:
    """The clip's frames (T, H, W, 3) uint8, decoded from the source the clips came from."""
    import json

    source = Path(json.loads((track_dir / "summary.json").read_text())["source"])
    if (source / "meta" / "info.json").exists():
        view = open_dataset(source)
        path, start, _ = view.episode(clip["episode"]).videos[
            f"observation.images.{clip['camera']}"
        ]
        frames = read_video_frames(
            path,
            start + clip["start_time"],
            start + clip["end_time"] + 0.5 / clip["fps"],
            episode=clip["episode"],
        )
    else:
        frames = read_video_frames(
            source / clip["source"], clip["start_time"], clip["end_time"] + 0.5 / clip["fps"]
        )
    return frames[: clip["frames"]]


def _log_points(rec, path: str, xy: np.ndarray, visible: np.ndarray, t: int) -> None:
    """Points of frame ``t`` (visible green, occluded red) and their tails; ``xy`` (N, T, 2)
    pixel (x, y) with (0, 0) the top-left corner of the top-left pixel, as Rerun draws."""
    now, seen = xy[:, t], visible[:, t]
    rec.log(f"{path}/visible", rr.Points2D(now[seen], colors=VISIBLE_RGB, radii=0.8))
    rec.log(f"{path}/occluded", rr.Points2D(now[~seen], colors=OCCLUDED_RGB, radii=0.8))
    tails = xy[:, max(t - TRACK_TAIL, 0) : t + 1]
    rec.log(f"{path}/tails", rr.LineStrips2D(list(tails), colors=(250, 220, 40), radii=0.3))


def view_track_clip(
    track_dir: Path, clip_id: str | None = None, backend: str | None = None, sink: Sink = Sink()
) -> dict[str, int]:
    """A clip of a ``demoforge track`` output in Rerun: its frames with the predicted tracks
    of ``backend`` (default: the first) and, beside them, the ground truth when present.
    Returns frames logged per view."""
    import pyarrow.compute as pc
    import pyarrow.dataset as ds
    import pyarrow.parquet as pq

    track_dir = Path(track_dir)
    clips = pq.read_table(track_dir / "clips.parquet").to_pylist()
    clip = next((c for c in clips if clip_id in (None, c["clip_id"])), None)
    if clip is None:
        raise OptionError(
            f"{track_dir}: no clip {clip_id!r}; it has {[c['clip_id'] for c in clips][:10]}"
        )
    rows = ds.dataset(track_dir / "tracks").to_table(filter=pc.field("clip_id") == clip["clip_id"])
    backends = list(dict.fromkeys(rows["backend"].to_pylist()))
    backend = backend or backends[0]
    if backend not in backends:
        raise OptionError(f"{track_dir}: no tracks of backend {backend!r}; it has {backends}")
    table = rows.filter(pc.field("backend") == backend).sort_by(
        [("point_id", "ascending"), ("frame", "ascending")]
    )
    n, t_count = len(set(table["point_id"].to_pylist())), clip["frames"]

    def grid(name: str, dtype) -> np.ndarray:
        return np.asarray(table[name].to_numpy(zero_copy_only=False), dtype=dtype).reshape(
            n, t_count
        )

    pred = np.stack([grid("x", np.float32), grid("y", np.float32)], -1)
    has_gt = table["gt_visible"].null_count < len(table)
    if has_gt:
        gt = np.stack([grid("gt_x", np.float32), grid("gt_y", np.float32)], -1)
        gt_visible = np.nan_to_num(grid("gt_visible", np.float32)).astype(bool)
    pred_visible = grid("visible", bool)
    frames = _clip_frames(track_dir, clip)
    counts: dict[str, int] = {}
    with recording(
        f"{track_dir.name}/{clip['clip_id']}",
        sink,
        track_blueprint(backend, has_gt),
        [track_dir],
    ) as rec:
        for t in range(min(t_count, len(frames))):
            rec.set_time("frame_index", sequence=t)
            for origin in ["prediction"] + (["ground_truth"] if has_gt else []):
                rec.log(f"{origin}/image", rr.Image(frames[t]))
                counts[origin] = counts.get(origin, 0) + 1
            _log_points(rec, "prediction", pred, pred_visible, t)
            if has_gt:
                _log_points(rec, "ground_truth", np.nan_to_num(gt, nan=-1.0), gt_visible, t)
    return counts
