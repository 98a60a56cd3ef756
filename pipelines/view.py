"""``demoforge view``: a dataset episode in Rerun, laid out like lerobot-dataset-viz (camera
frames, ``state`` and ``action`` as named time series on ``frame_index`` and ``timestamp``)
plus, for augmented datasets, the handle and end effector in 3D with the eef-to-handle arrow,
the door's hinge axis and its openness."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from pipelines.dataset_io import DatasetView, open_dataset, read_video_frames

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
    """Where a recording goes: exactly one of a ``.rrd`` file, a spawned viewer, a gRPC port."""

    rrd: Path | None = None
    spawn: bool = False
    serve_port: int | None = None


@contextmanager
def recording(recording_id: str, sink: Sink, layout: rrb.Blueprint) -> Iterator[rr.RecordingStream]:
    """A recording stream sent to ``sink``; a ``.rrd`` is written aside and renamed into
    place once logging finished without error."""
    rec = rr.RecordingStream(application_id="demoforge", recording_id=recording_id)
    tmp = None
    if sink.rrd is not None:
        Path(sink.rrd).parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(sink.rrd).with_name(f".{Path(sink.rrd).name}.tmp")
        rec.save(tmp, default_blueprint=layout)
    elif sink.spawn:
        rec.spawn(default_blueprint=layout)
    elif sink.serve_port is not None:
        rec.serve_grpc(grpc_port=sink.serve_port, default_blueprint=layout)
    try:
        yield rec
        rec.flush()
    finally:
        if tmp is not None:
            rec.disconnect()
    if tmp is not None:
        tmp.replace(sink.rrd)


def view_dataset(root: Path, episode: int = 0, sink: Sink = Sink()) -> dict[str, int]:
    """Show one dataset episode in ``sink``; returns rows logged per entity path."""
    view = open_dataset(root)
    has_handle = all(k in view.features for k in HANDLE_KEYS)
    with recording(
        f"{Path(root).name}/episode_{episode}", sink, blueprint(view, has_handle)
    ) as rec:
        return log_episode(view, episode, rec)


def view_eval_run(run: Path, sink: Sink = Sink()) -> dict[str, int]:
    """An eval run in Rerun: per-episode success and door openness on the ``episode``
    timeline, and the run's summary. Per-frame rollouts are in the run's ``eval.rrd``
    (``eval sim --rrd``); open both files in one viewer to see them together."""
    import json

    import pyarrow.parquet as pq

    run = Path(run)
    summary = json.loads((run / "summary.json").read_text())
    rows = pq.read_table(run / "episodes.parquet").to_pylist()
    layout = rrb.Blueprint(
        rrb.Horizontal(
            rrb.TimeSeriesView(origin="episodes", name="per episode"),
            rrb.TextDocumentView(origin="summary", name="summary"),
        )
    )
    series = ("success", "max_door_openness", "final_door_openness")
    counts = dict.fromkeys(series, 0)
    with recording(f"eval/{run.name}", sink, layout) as rec:
        text = rr.TextDocument(json.dumps(summary, indent=2), media_type="text/markdown")
        rec.log("summary", text, static=True)
        for row in rows:
            rec.set_time("episode", sequence=int(row["episode"]))
            for name in series:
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
    from pipelines.label import read_ground_truth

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
    with recording(f"{Path(root).name}/labels_{episode}", sink, layout) as rec:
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
