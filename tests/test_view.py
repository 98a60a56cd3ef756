"""Rerun recordings of datasets, read back with Rerun's own reader."""

from __future__ import annotations

import numpy as np
import pytest
from rerun.experimental import RrdReader

from demoforge.pipelines.augment import AugmentConfig, augment
from demoforge.pipelines.machinery.dataset_io import open_dataset
from demoforge.pipelines.view import Sink, view_dataset


def read_rrd(path) -> dict[str, list]:
    """Non-static chunks of a recording as ``{entity_path: [record batch, ...]}``."""
    out: dict[str, list] = {}
    for chunk in RrdReader(path).store().stream():
        if not chunk.is_static:
            out.setdefault(chunk.entity_path, []).append(chunk)
    return out


def read_blueprint(path) -> dict:
    """The blueprint a recording carries, read back with Rerun's reader: ``views`` (one
    ``(class, name, origin, contents)`` per view, sorted), ``eyes`` (position and look target
    of each 3-D view's eye), ``timeline`` (the time panel's) and
    ``panels`` (state per panel)."""
    reader = RrdReader(path)
    (store,) = reader.blueprints()
    fields: dict[str, dict] = {}
    for chunk in reader.stream(store=store).collect().stream():
        batch = chunk.to_record_batch()
        values = {
            n.split(":", 1)[1]: batch.column(n).to_pylist()[-1]
            for n in batch.schema.names
            if ":" in n
        }
        fields.setdefault(chunk.entity_path, {}).update(values)
    views = [
        (
            v["class_identifier"][0],
            v["display_name"][0],
            v["space_origin"][0],
            tuple(fields.get(f"{p}/ViewContents", {}).get("query", [])),
        )
        for p, v in fields.items()
        if p.startswith("/view/") and "class_identifier" in v
    ]
    eyes = [v for p, v in fields.items() if p.endswith("/EyeControls3D")]
    return {
        "views": sorted(views),
        "eyes": [(v["position"][0], v["look_target"][0]) for v in eyes],
        "timeline": fields["/time_panel"]["timeline"][0],
        "panels": {p.strip("/"): fields[p]["state"][0] for p in fields if p.endswith("_panel")},
    }


def _column(chunks, name: str, timeline: str = "frame_index") -> np.ndarray:
    """Values of component column ``name`` over ``chunks``, ordered by ``timeline``."""
    batches = [c.to_record_batch() for c in chunks]
    order = np.concatenate([b.column(timeline).to_numpy() for b in batches])
    values = np.concatenate(
        [np.asarray(b.column(name).to_pylist(), dtype=np.float64) for b in batches]
    )
    return values[np.argsort(order)]


@pytest.fixture(scope="module")
def augmented_small(door_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("view") / "aug"
    augment(AugmentConfig(source=door_dataset, out=out, episodes=[1]))
    return out


def test_dataset_recording_round_trips(augmented_small, tmp_path):
    rrd = tmp_path / "ep.rrd"
    view_dataset(augmented_small, 0, Sink(rrd=rrd))
    chunks = read_rrd(rrd)
    view = open_dataset(augmented_small)
    length = view.episode(0).length
    expected_paths = {
        "/state",
        "/action",
        "/observation.images.agentview",
        "/door",
        "/world/handle",
        "/world/eef",
        "/world/eef_to_handle",
        "/world/hinge_axis",
    }
    assert expected_paths <= set(chunks)
    for path in expected_paths:
        assert sum(c.num_rows for c in chunks[path]) == length, path
        for chunk in chunks[path]:
            assert {"frame_index", "timestamp"} <= set(chunk.timeline_names)
    np.testing.assert_allclose(
        _column(chunks["/state"], "Scalars:scalars"), view.column(0, "observation.state"), atol=1e-6
    )
    np.testing.assert_allclose(
        _column(chunks["/action"], "Scalars:scalars"), view.column(0, "action"), atol=1e-6
    )
    np.testing.assert_allclose(
        _column(chunks["/world/handle"], "Points3D:positions")[:, 0],
        view.column(0, "observation.handle_pos"),
        atol=1e-6,
    )
    openness = _column(chunks["/door"], "Scalars:scalars").reshape(-1)
    np.testing.assert_allclose(
        openness, view.column(0, "observation.door_openness").reshape(-1), atol=1e-6
    )
    axis = _column(chunks["/world/hinge_axis"], "Arrows3D:vectors")[:, 0]
    np.testing.assert_allclose(axis[:, 2], 0.3, atol=1e-6)  # robosuite's hinge axis is world +z
    # the layout it carries: every logged entity in a view named for it, the stream tree open
    layout = read_blueprint(rrd)
    assert layout["views"] == [
        ("2D", "agentview", "observation.images.agentview", ("observation.images.agentview",)),
        (
            "3D",
            "world (m)",
            "world",
            ("world/handle", "world/eef", "world/eef_to_handle", "world/hinge_axis"),
        ),
        ("TimeSeries", "action", "action", ("action",)),
        ("TimeSeries", "door openness", "door", ("door",)),
        ("TimeSeries", "observation.state", "state", ("state",)),
    ]
    shown = {path for view in layout["views"] for path in view[3]}
    assert {f"/{p}" for p in shown} == set(chunks)
    # the 3-D view first looks at the middle of the handle's and end effector's paths
    ((position, target),) = layout["eyes"]
    handle = view.column(0, "observation.handle_pos")
    eef = handle - view.column(0, "observation.handle_to_eef_pos")
    points = np.concatenate([handle, eef])
    middle = (points.min(axis=0) + points.max(axis=0)) / 2
    np.testing.assert_allclose(target, middle, atol=1e-5)
    assert np.linalg.norm(np.subtract(position, target)) > 0.5
    assert layout["timeline"] == "frame_index"
    assert layout["panels"] == {"time_panel": 3, "blueprint_panel": 2, "selection_panel": 2}


def test_plain_dataset_has_no_world_view(door_dataset, tmp_path):
    rrd = tmp_path / "plain.rrd"
    rows = view_dataset(door_dataset, 2, Sink(rrd=rrd))
    chunks = read_rrd(rrd)
    assert not any(p.startswith("/world") for p in chunks)
    assert [v[2] for v in read_blueprint(rrd)["views"]] == [
        "observation.images.agentview",
        "action",
        "state",
    ]
    assert rows["state"] == open_dataset(door_dataset).episode(2).length


def test_eval_run_recording_and_evals_view(tmp_path):
    from demoforge.pipelines.evaluate import SimEvalConfig, eval_sim
    from demoforge.pipelines.query import query
    from demoforge.pipelines.view import view_eval_run

    run = tmp_path / "run"
    eval_sim(SimEvalConfig(policy="expert", out=run, episodes=3, max_steps=150, rrd=True))
    rrd = tmp_path / "run.rrd"
    view_eval_run(run, Sink(rrd=rrd))
    chunks = read_rrd(rrd)
    success = _column(chunks["/episodes/success"], "Scalars:scalars", "episode")
    assert success.reshape(-1).tolist() == [1.0, 1.0, 1.0]
    layout = read_blueprint(rrd)
    assert layout["timeline"] == "episode"
    assert ("TextDocument", "summary", "summary", ("summary",)) in layout["views"]
    plotted = {v[3] for v in layout["views"] if v[0] == "TimeSeries"}
    assert plotted == {(p.lstrip("/"),) for p in chunks}
    # the rollouts themselves, as eval sim --rrd wrote them
    rollouts = read_rrd(run / "eval.rrd")
    assert {"/episodes/000/door_openness", "/episodes/002/door_openness"} <= set(rollouts)
    evals = query(
        [run], "SELECT policy, count(*) AS n, sum(success::INT) AS wins FROM evals GROUP BY 1"
    ).to_pylist()
    assert evals == [{"policy": "expert", "n": 3, "wins": 3}]


def test_serving_on_a_port_another_process_holds_is_refused():
    import socket

    from demoforge.pipelines.view import ServeError, grpc_server

    with socket.socket() as other:  # e.g. python -m http.server on that port
        other.bind(("127.0.0.1", 0))
        other.listen()
        port = other.getsockname()[1]
        with pytest.raises(ServeError, match=f"127.0.0.1:{port} is in use by another process"):
            with grpc_server(port):
                pass
