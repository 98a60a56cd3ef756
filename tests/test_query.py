"""DuckDB views over datasets, checked against pyarrow/numpy on the same files."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from demoforge.pipelines.cli import app
from demoforge.pipelines.machinery.dataset_io import open_dataset
from demoforge.pipelines.query import QueryError, query
from tests.test_dataset_io import make_v21_copy


@pytest.fixture(scope="module")
def v21(door_dataset, tmp_path_factory):
    return make_v21_copy(door_dataset, tmp_path_factory.mktemp("q") / "v21")


@pytest.mark.parametrize("layout", ["v3", "v21"])
def test_frames_and_episodes_match_pyarrow(layout, door_dataset, v21):
    root = door_dataset if layout == "v3" else v21
    view = open_dataset(root)
    result = query(
        [root],
        'SELECT episode_index, count(*) AS n, avg("observation.state.eef_pos_z") AS z, '
        'max("action"[7]) AS grip FROM frames GROUP BY 1 ORDER BY 1',
    ).to_pydict()
    for i, ep in enumerate(view.episodes):
        state = view.column(ep.index, "observation.state")
        action = view.column(ep.index, "action")
        assert result["n"][i] == ep.length
        assert result["z"][i] == pytest.approx(float(state[:, 2].mean()), rel=1e-6)
        assert result["grip"][i] == pytest.approx(float(action[:, 6].max()))
    episodes = query(
        [root], "SELECT episode_index, length, success, seed FROM episodes ORDER BY 1"
    ).to_pydict()
    assert episodes["length"] == [ep.length for ep in view.episodes]
    assert episodes["success"] == [view.extras(ep.index).ep_meta["success"] for ep in view.episodes]
    assert episodes["seed"] == [0, 1, 2]
    assert query([root], "SELECT task FROM tasks").to_pydict()["task"] == ["open the door"]


def test_two_datasets_in_one_query(door_dataset, v21):
    counts = query(
        [door_dataset, v21], "SELECT dataset, count(*) AS n FROM frames GROUP BY 1 ORDER BY 1"
    ).to_pydict()
    total = sum(pq.read_table(p).num_rows for p in (door_dataset / "data").glob("*/*.parquet"))
    assert counts["n"] == [total, total]


def test_mean_length_by_success(door_dataset):
    rows = query(
        [door_dataset], "SELECT success, avg(length) AS mean_length FROM episodes GROUP BY 1"
    ).to_pylist()
    lengths = [ep.length for ep in open_dataset(door_dataset).episodes]
    assert rows == [{"success": True, "mean_length": pytest.approx(np.mean(lengths))}]


def test_bad_sql_and_missing_path_are_clear_errors(door_dataset, tmp_path):
    with pytest.raises(QueryError, match="SQL error: .*syntax error"):
        query([door_dataset], "SELEC 1")
    with pytest.raises(QueryError, match="no_such: neither a LeRobot dataset"):
        query([tmp_path / "no_such"], "SELECT 1")


def test_cli_formats(door_dataset, tmp_path):
    runner = CliRunner()
    sql = "SELECT episode_index, length FROM episodes ORDER BY 1"
    as_json = runner.invoke(app, ["query", str(door_dataset), "-q", sql, "--format", "json"])
    assert as_json.exit_code == 0, as_json.output
    lengths = [ep.length for ep in open_dataset(door_dataset).episodes]
    assert [r["length"] for r in json.loads(as_json.stdout)] == lengths
    out = tmp_path / "r.parquet"
    assert (
        runner.invoke(
            app, ["query", str(door_dataset), "-q", sql, "--format", "parquet", "--out", str(out)]
        ).exit_code
        == 0
    )
    assert pq.read_table(out).column("length").to_pylist() == lengths
    bad = runner.invoke(app, ["query", str(door_dataset), "-q", "SELEC"])
    assert bad.exit_code == 2 and "SQL error" in bad.output


def test_empty_ep_meta_objects_are_null(tmp_path):
    """RoboCasa's ep_meta.json has empty objects (``gen_textures``, ``cam_configs``): NULL in
    the episodes view, not the string "{}"; nested empty objects are NULL too."""
    from tests.robocasa_layout import write_robocasa_dataset

    root = write_robocasa_dataset(tmp_path / "robocasa")
    path = root / "extras" / "episode_000001" / "ep_meta.json"
    meta = json.loads(path.read_text())
    meta["cam_configs"] = {"robot0_agentview_left": {}, "fov": 60}
    path.write_text(json.dumps(meta))
    rows = query(
        [root],
        "SELECT episode_index, gen_textures IS NULL AS no_textures, cam_configs, "
        "fixture_refs.fxtr AS fxtr, typeof(gen_textures) AS kind FROM episodes ORDER BY 1",
    ).to_pylist()
    assert [r["no_textures"] for r in rows] == [True, True]
    assert rows[0]["cam_configs"] is None
    assert rows[1]["cam_configs"] == {"robot0_agentview_left": None, "fov": 60}
    assert [r["fxtr"] for r in rows] == ["cab_1", "cab_1"]
    assert "{}" not in json.dumps(rows)
    # the unnamed state's elements by RoboCasa's layout (meta/modality.json)
    frames = query(
        [root],
        'SELECT "observation.state"[4] AS q, "observation.state.base_quat_x" AS x FROM frames',
    ).to_pydict()
    assert frames["x"] == frames["q"] and len(frames["x"]) == 40


def test_duckdb_reads_frames_itself_and_the_arrow_route_agrees(door_dataset, tmp_path):
    """The frames view reads the data files with DuckDB's own parquet reader; a path with glob
    characters goes through the Arrow route instead, with the same rows."""
    from demoforge.pipelines.machinery.dataset_io import DatasetView
    from demoforge.pipelines.query import frames_relation

    globbed = tmp_path / "ds[1]*"
    shutil.copytree(door_dataset, globbed)
    assert frames_relation(DatasetView(door_dataset)).files
    assert not frames_relation(DatasetView(globbed)).files
    sql = (
        'SELECT episode_index, frame_index, "observation.state", "action.gripper", "action" '
        "FROM frames ORDER BY 1, 2"
    )
    # the same values; DuckDB's reader gives FLOAT[] where the Arrow route keeps FLOAT[16]
    assert query([door_dataset], sql).to_pylist() == query([globbed], sql).to_pylist()


def test_memory_limit_is_set_and_checked(door_dataset):
    sql = "SELECT current_setting('memory_limit') AS m, current_setting('enable_progress_bar') AS p"
    row = query([door_dataset], sql, memory_limit=256 * 2**20).to_pylist()[0]
    assert row == {"m": "256.0 MiB", "p": False}
    runner = CliRunner()
    ok = runner.invoke(app, ["query", str(door_dataset), "-q", sql, "--max-memory", "300M"])
    assert ok.exit_code == 0 and "300.0 MiB" in ok.output, ok.output
    bad = runner.invoke(app, ["query", str(door_dataset), "-q", sql, "--max-memory", "lots"])
    assert bad.exit_code == 2 and "--max-memory" in bad.output, bad.output


def test_only_the_views_a_query_names_are_built(door_dataset, tmp_path):
    """A frames-only query reads no ep_meta.json (a 10M-frame dataset has ~100k of them)."""
    from demoforge.pipelines.query import referenced_views

    copy = tmp_path / "ds"
    shutil.copytree(door_dataset, copy)
    (copy / "extras" / "episode_000001" / "ep_meta.json").write_text("{not json")
    rows = query([copy], "SELECT count(*) AS n FROM frames").to_pylist()
    assert rows == [{"n": open_dataset(copy).info["total_frames"]}]
    with pytest.raises(QueryError, match="episode 1: invalid JSON"):
        query([copy], "SELECT * FROM episodes")
    sql = 'SELECT * FROM "Episodes" e JOIN frames USING (episode_index) -- track_metrics'
    assert referenced_views(sql) == {"episodes", "frames", "track_metrics"}
    shown = query([door_dataset], "SHOW TABLES").column("name").to_pylist()  # names none: all
    assert {"frames", "episodes", "tasks"} <= set(shown)
