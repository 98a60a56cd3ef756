"""``demoforge query`` treats datasets as untrusted input (issue 9, items 4, 5 and 6):
crafted feature names cannot inject SQL, the SQL cannot read or write other files, ``--out``
never overwrites a queried file, RoboCasa ep_meta.json (no episode_index) queries, and CSV
holds list columns as JSON text. All with a real DuckDB over a real collected dataset."""

from __future__ import annotations

import csv
import io
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from demoforge.pipelines.cli import app
from demoforge.pipelines.machinery.dataset_io import open_dataset
from demoforge.pipelines.query import QueryError, query

SECRET = "top-secret-contents-7f3a"


@pytest.fixture()
def copy(door_dataset, tmp_path) -> Path:
    """A private copy of the session's Door dataset, free to tamper with."""
    out = tmp_path / "ds"
    shutil.copytree(door_dataset, out)
    return out


@pytest.fixture()
def secret(tmp_path) -> Path:
    path = tmp_path / "secret.txt"
    path.write_text(f"line\n{SECRET}\n")
    return path


def _rewrite_info(root: Path, edit) -> None:
    info_path = root / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    edit(info)
    info_path.write_text(json.dumps(info, indent=2))


def test_crafted_feature_name_does_not_inject_sql(copy, secret):
    crafted = (
        f"x\" , (SELECT string_agg(column0, '|') FROM read_csv('{secret}', header=false)) AS \"leak"
    )

    def edit(info):
        info["features"]["observation.state"]["names"][0] = crafted

    _rewrite_info(copy, edit)
    row = query([copy], "SELECT * FROM frames LIMIT 1").to_pylist()[0]
    assert f"observation.state.{crafted}" in row  # the name is one quoted column...
    assert "leak" not in row and not any(SECRET in str(v) for v in row.values())
    state0 = open_dataset(copy).column(0, "observation.state")[0, 0]
    assert row[f"observation.state.{crafted}"] == pytest.approx(state0)  # ...holding element 1
    with pytest.raises(QueryError, match="leak"):
        query([copy], "SELECT leak FROM frames")


def test_dataset_folder_names_with_quotes_and_braces(door_dataset, tmp_path):
    odd = tmp_path / 'it\'s {rel} "odd"'
    shutil.copytree(door_dataset, odd)
    rows = query([odd], "SELECT dataset, count(*) AS n FROM episodes GROUP BY 1").to_pylist()
    assert rows == [{"dataset": odd.name, "n": 3}]


def test_sql_cannot_read_or_write_other_files(copy, secret):
    info_before = (copy / "meta" / "info.json").read_bytes()
    with pytest.raises(QueryError, match="--allow-external-access"):
        query([copy], f"SELECT * FROM read_csv('{secret}', header=false)")
    with pytest.raises(QueryError, match="--allow-external-access"):
        query([copy], f"SELECT * FROM read_text('{secret}')")
    with pytest.raises(QueryError, match="--allow-external-access"):
        query([copy], f"COPY (SELECT 1 AS x) TO '{copy / 'meta' / 'info.json'}' (FORMAT csv)")
    data_file = next((copy / "data").glob("*/*.parquet"))
    with pytest.raises(QueryError, match="--allow-external-access"):
        query([copy], f"COPY (SELECT 1 AS x) TO '{data_file}' (FORMAT parquet)")
    with pytest.raises(QueryError, match="locked"):
        query([copy], "SET enable_external_access = true")
    assert (copy / "meta" / "info.json").read_bytes() == info_before
    assert open_dataset(copy).column(0, "action").shape[1] == 7  # the data file still reads
    # the user lifts the limit explicitly
    text = query(
        [copy], f"SELECT * FROM read_csv('{secret}', header=false)", allow_external_access=True
    ).to_pydict()
    assert SECRET in text["column0"]


def test_out_never_overwrites_a_queried_file(copy, tmp_path):
    runner = CliRunner()
    info = copy / "meta" / "info.json"
    before = info.read_bytes()
    sql = "SELECT episode_index, length FROM episodes"
    for target in (info, copy / "meta" / "new.json", copy):
        result = runner.invoke(
            app, ["query", str(copy), "-q", sql, "--format", "json", "--out", str(target)]
        )
        assert result.exit_code == 2, result.output
        assert "inside the queried" in result.output
    assert info.read_bytes() == before and not (copy / "meta" / "new.json").exists()
    elsewhere = tmp_path / "result.json"
    ok = runner.invoke(
        app, ["query", str(copy), "-q", sql, "--format", "json", "--out", str(elsewhere)]
    )
    assert ok.exit_code == 0, ok.output
    assert len(json.loads(elsewhere.read_text())) == 3
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".result")] == []


def _robocasa_ep_meta(copy: Path, episode: int) -> dict:
    return {
        "layout_id": 3 + episode,
        "style_id": 7,
        "fixture_refs": {"fxtr": "hingecabinet_main_group"},
        "lang": "open the cabinet door",
        "cam_configs": {},
    }


@pytest.fixture(scope="module")
def v21(door_dataset, tmp_path_factory) -> Path:
    from tests.test_dataset_io import make_v21_copy

    return make_v21_copy(door_dataset, tmp_path_factory.mktemp("trust_v21") / "v21")


@pytest.mark.parametrize("layout", ["v3", "v21"])
def test_robocasa_ep_meta_without_episode_index_queries(layout, door_dataset, v21, tmp_path):
    copy = tmp_path / "robocasa"
    shutil.copytree(door_dataset if layout == "v3" else v21, copy)
    for episode in range(3):
        path = copy / "extras" / f"episode_{episode:06d}" / "ep_meta.json"
        path.write_text(json.dumps(_robocasa_ep_meta(copy, episode)))
    frames = open_dataset(copy)
    total = sum(ep.length for ep in frames.episodes)
    assert query([copy], "SELECT count(*) AS n FROM frames").to_pydict()["n"] == [total]
    rows = query(
        [copy],
        'SELECT episode_index, length, layout_id, "fixture_refs".fxtr AS fxtr, lang '
        "FROM episodes ORDER BY 1",
    ).to_pylist()
    assert [r["episode_index"] for r in rows] == [0, 1, 2]
    assert [r["layout_id"] for r in rows] == [3, 4, 5]
    assert [r["length"] for r in rows] == [ep.length for ep in frames.episodes]
    assert {r["fxtr"] for r in rows} == {"hingecabinet_main_group"}


def test_ep_meta_episode_is_its_folder_not_its_field(copy):
    path = copy / "extras" / "episode_000000" / "ep_meta.json"
    meta = json.loads(path.read_text())
    meta["episode_index"] = 1  # disagrees with its folder
    meta["seed"] = 99
    path.write_text(json.dumps(meta))
    rows = query([copy], "SELECT episode_index, seed FROM episodes ORDER BY 1").to_pylist()
    assert rows == [
        {"episode_index": 0, "seed": 99},
        {"episode_index": 1, "seed": 1},
        {"episode_index": 2, "seed": 2},
    ]


def test_bad_ep_meta_json_names_the_file(copy):
    path = copy / "extras" / "episode_000002" / "ep_meta.json"
    path.write_text("{not json")
    with pytest.raises(QueryError, match=r"episode_000002/ep_meta.json: episode 2: invalid JSON"):
        query([copy], "SELECT count(*) FROM episodes")


def test_csv_of_every_frame_column_writes_lists_as_json(door_dataset):
    runner = CliRunner()
    result = runner.invoke(
        app, ["query", str(door_dataset), "-q", "SELECT * FROM frames", "--format", "csv"]
    )
    assert result.exit_code == 0, result.output
    rows = list(csv.DictReader(io.StringIO(result.stdout)))
    view = open_dataset(door_dataset)
    assert len(rows) == sum(ep.length for ep in view.episodes)
    first = next(r for r in rows if r["episode_index"] == "1" and r["frame_index"] == "0")
    np.testing.assert_allclose(
        json.loads(first["observation.state"]), view.column(1, "observation.state")[0], rtol=1e-6
    )
    assert float(first["action.gripper"]) == pytest.approx(view.column(1, "action")[0, 6])


def test_unreadable_info_json_names_the_file(copy):
    info = copy / "meta" / "info.json"
    info.write_text("{broken")
    with pytest.raises(QueryError, match=r"meta/info.json: invalid JSON"):
        query([copy], "SELECT count(*) FROM frames")
    info.write_text(json.dumps({"fps": 20}))
    with pytest.raises(QueryError, match=r"meta/info.json: unsupported codebase_version"):
        query([copy], "SELECT count(*) FROM frames")
