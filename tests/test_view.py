"""Rerun recordings of datasets, read back with Rerun's own reader."""

from __future__ import annotations

import numpy as np
import pytest
from rerun.experimental import RrdReader

from pipelines.augment import AugmentConfig, augment
from pipelines.dataset_io import open_dataset
from pipelines.view import view_dataset


def read_rrd(path) -> dict[str, list]:
    """Non-static chunks of a recording as ``{entity_path: [record batch, ...]}``."""
    out: dict[str, list] = {}
    for chunk in RrdReader(path).store().stream():
        if not chunk.is_static:
            out.setdefault(chunk.entity_path, []).append(chunk)
    return out


def _column(chunks, name: str) -> np.ndarray:
    batches = [c.to_record_batch() for c in chunks]
    order = np.concatenate([b.column("frame_index").to_numpy() for b in batches])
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
    view_dataset(augmented_small, 0, rrd=rrd)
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


def test_plain_dataset_has_no_world_view(door_dataset, tmp_path):
    rrd = tmp_path / "plain.rrd"
    rows = view_dataset(door_dataset, 2, rrd=rrd)
    chunks = read_rrd(rrd)
    assert not any(p.startswith("/world") for p in chunks)
    assert rows["state"] == open_dataset(door_dataset).episode(2).length
