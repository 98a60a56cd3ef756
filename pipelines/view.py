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

from pipelines.machinery.dataset_io import DatasetView, open_dataset, read_video_frames
from pipelines.machinery.guard import output_guard, output_path

HANDLE_KEYS = (
    "observation.handle_pos",
    "observation.handle_to_eef_pos",
    "observation.door_openness",
)
HINGE_ARROW_M = 0.3  # drawn length of the hinge axis


def _names(view: DatasetView, key: str) -> list[str]:
    names = view.features[key].get("names")
    return (
        list(names)
        if isinstance(names, list)
        else [f"{key}_{i}" for i in range(view.features[key]["shape"][0])]
    )


def blueprint(view: DatasetView, has_handle: bool) -> rrb.Blueprint:
    cameras = [
        rrb.Spatial2DView(origin=key, name=key.rsplit(".", 1)[-1]) for key in view.video_keys
    ]
    series = [
        rrb.TimeSeriesView(origin="state", name="observation.state"),
        rrb.TimeSeriesView(origin="action", name="action"),
    ]
    columns: list = []
    if cameras:
        columns.append(rrb.Vertical(*cameras))
    if has_handle:
        columns.append(rrb.Spatial3DView(origin="world", name="world (m)"))
        series.append(rrb.TimeSeriesView(origin="door", name="door openness"))
    columns.append(rrb.Vertical(*series))
    return rrb.Blueprint(rrb.Horizontal(*columns), collapse_panels=True)


def _hinge(view: DatasetView, episode: int) -> tuple[np.ndarray, np.ndarray] | None:
    """Hinge anchor and axis (T, 3) of the episode's target door, from its saved states."""
    if not view.extras_dir.is_dir():
        return None
    from extractors.episode_features import episode_features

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
            rec.log(path, rr.SeriesLines(names=_names(view, key)), static=True)
    has_handle = all(k in view.features for k in HANDLE_KEYS)
    handle = (
        {k: view.column(episode, k).reshape(ep.length, -1) for k in HANDLE_KEYS}
        if has_handle
        else {}
    )
    hinge = _hinge(view, episode) if has_handle else None
    if has_handle:
        rec.log("door", rr.SeriesLines(names=["door_openness"]), static=True)
    videos = {key: read_video_frames(*ep.videos[key]) for key in view.video_keys}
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


class ServeError(RuntimeError):
    """The ``rerun`` gRPC server could not be started."""


def rerun_executable() -> Path:
    """The ``rerun`` binary shipped with rerun-sdk (not its Python wrapper, so that stopping
    it stops the server)."""
    import rerun_cli

    return Path(rerun_cli.__file__).parent / "rerun"


def _wait_listening(host: str, port: int, server: subprocess.Popen, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if server.poll() is not None:
            err = server.stderr.read().decode(errors="replace") if server.stderr else ""
            raise ServeError(f"rerun --serve-grpc on {host}:{port} exited: {err.strip()[-400:]}")
        try:
            socket.create_connection((host, port), timeout=0.2).close()
            return
        except OSError:
            time.sleep(0.1)
    raise ServeError(f"rerun --serve-grpc did not listen on {host}:{port} within {timeout_s:.0f} s")


@contextmanager
def grpc_server(port: int, host: str = LOCALHOST, timeout_s: float = 20.0) -> Iterator[str]:
    """A ``rerun --serve-grpc`` server listening on ``host:port`` only (loopback unless told
    otherwise: rerun-sdk's own ``serve_grpc`` binds every interface); yields the URL a
    recording connects to. The server keeps the data for viewers connecting later
    (``rerun rerun+http://HOST:PORT/proxy``) and is stopped on exit."""
    command = [str(rerun_executable()), "--serve-grpc", "--bind", host, "--port", str(port)]
    server = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        _wait_listening(host, port, server, timeout_s)
        yield f"rerun+http://{host}:{port}/proxy"
    finally:
        server.terminate()
        try:
            server.wait(timeout=10)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait()
        if server.stderr:
            server.stderr.close()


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
        f"{Path(root).name}/episode_{episode}", sink, blueprint(view, has_handle), [Path(root)]
    ) as rec:
        return log_episode(view, episode, rec)


class EvalRunError(ValueError):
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
    layout = rrb.Blueprint(
        rrb.Horizontal(
            rrb.TimeSeriesView(origin="episodes", name="per episode"),
            rrb.TextDocumentView(origin="summary", name="summary"),
        )
    )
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
    from pipelines.label import ground_truth_paths, read_ground_truth

    view = open_dataset(root)
    if "action" not in view.features:
        raise ValueError(f"{root}: no action column: not a labeled dataset")
    names = _names(view, "action")
    truth, truth_names = read_ground_truth(ground_truth)
    if truth_names != names or episode not in truth:
        raise ValueError(
            f"{ground_truth}: no true actions named {names} for episode {episode} of {root}"
        )
    predicted, true = view.column(episode, "action"), truth[episode]
    ep = view.episode(episode)
    layout = rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                *[rrb.Spatial2DView(origin=k, name=k.rsplit(".", 1)[-1]) for k in view.video_keys]
            ),
            rrb.Grid(*[rrb.TimeSeriesView(origin=f"actions/{n}", name=n) for n in names]),
        ),
        collapse_panels=True,
    )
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
        videos = {key: read_video_frames(*ep.videos[key]) for key in view.video_keys}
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
            path, start + clip["start_time"], start + clip["end_time"] + 0.5 / clip["fps"]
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
        raise ValueError(
            f"{track_dir}: no clip {clip_id!r}; it has {[c['clip_id'] for c in clips][:10]}"
        )
    rows = ds.dataset(track_dir / "tracks").to_table(filter=pc.field("clip_id") == clip["clip_id"])
    backends = list(dict.fromkeys(rows["backend"].to_pylist()))
    backend = backend or backends[0]
    if backend not in backends:
        raise ValueError(f"{track_dir}: no tracks of backend {backend!r}; it has {backends}")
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
    views = [rrb.Spatial2DView(origin="prediction", name=f"{backend}")]
    if has_gt:
        gt = np.stack([grid("gt_x", np.float32), grid("gt_y", np.float32)], -1)
        gt_visible = np.nan_to_num(grid("gt_visible", np.float32)).astype(bool)
        views.append(rrb.Spatial2DView(origin="ground_truth", name="simulator ground truth"))
    pred_visible = grid("visible", bool)
    frames = _clip_frames(track_dir, clip)
    counts: dict[str, int] = {}
    with recording(
        f"{track_dir.name}/{clip['clip_id']}",
        sink,
        rrb.Blueprint(rrb.Horizontal(*views)),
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
