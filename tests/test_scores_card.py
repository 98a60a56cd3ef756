"""``card --check`` recomputes the figures a card states from the data (real datasets written
by lerobot's writer, read back with pyarrow)."""

from __future__ import annotations

import json
import shutil

import pyarrow.compute as pc
import pyarrow.parquet as pq
from typer.testing import CliRunner

from demoforge.pipelines.cards import read_data_facts
from demoforge.pipelines.cli import app

runner = CliRunner()


def _copy(door_dataset, tmp_path):
    copy = tmp_path / "ds"
    shutil.copytree(door_dataset, copy)
    assert runner.invoke(app, ["card", "--check", str(copy)]).exit_code == 0
    return copy


def _set_column_false(path, column):
    table = pq.read_table(path)
    index = table.column_names.index(column)
    false = pc.equal(table[column], table[column])  # same type/shape: all true
    table = table.set_column(index, column, pc.invert(false).cast(table[column].type))
    pq.write_table(table, path)


def test_flipped_success_flags_in_ep_meta_fail_the_check(door_dataset, tmp_path):
    copy = _copy(door_dataset, tmp_path)
    for meta_path in sorted((copy / "extras").glob("episode_*/ep_meta.json")):
        meta = json.loads(meta_path.read_text())
        meta["success"] = False
        meta_path.write_text(json.dumps(meta))
    result = runner.invoke(app, ["card", "--check", str(copy)])
    assert result.exit_code == 1, result.output
    assert "expert success rate: the card states 100.0% (3/3), the data has 0/3" in result.output
    # regenerating the card cannot make a stated 100% true
    assert runner.invoke(app, ["card", str(copy)]).exit_code == 0
    assert runner.invoke(app, ["card", "--check", str(copy)]).exit_code == 1


def test_flipped_next_success_in_the_data_fails_the_check(door_dataset, tmp_path):
    copy = _copy(door_dataset, tmp_path)
    for path in sorted((copy / "data").rglob("*.parquet")):
        _set_column_false(path, "next.success")
    assert read_data_facts(copy).successes["next.success"] == (0, 3)
    result = runner.invoke(app, ["card", "--check", str(copy)])
    assert result.exit_code == 1, result.output
    assert "`next.success` at the last frame: 0/3" in result.output


def test_removed_frames_and_wrong_shapes_fail_the_check(door_dataset, tmp_path):
    copy = _copy(door_dataset, tmp_path)
    path = sorted((copy / "data").rglob("*.parquet"))[0]
    table = pq.read_table(path)
    pq.write_table(table.slice(0, table.num_rows - 1), path)
    info_path = copy / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    info["features"]["action"]["shape"] = [8]
    info_path.write_text(json.dumps(info, indent=4))
    result = runner.invoke(app, ["card", "--check", str(copy)])
    assert result.exit_code == 1
    assert f"frames: the card states {info['total_frames']}, the data has" in result.output
    assert "feature action: the card states shape [8], the data has [7]" in result.output


def test_facts_match_a_fresh_dataset(door_dataset):
    facts = read_data_facts(door_dataset)
    info = json.loads((door_dataset / "meta" / "info.json").read_text())
    assert facts.episodes == info["total_episodes"] == 3
    assert facts.frames == info["total_frames"]
    assert facts.feature_shapes["observation.state"] == (16,)
    assert facts.feature_shapes["observation.images.agentview"] == (48, 48, 3)
    assert facts.successes["ep_meta"] == (3, 3)


def test_a_folder_that_is_not_a_dataset_says_so(tmp_path):
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "README.md").write_text("# hello\n")
    for args in (["card", "--check", str(tmp_path / "notes")], ["card", str(tmp_path / "notes")]):
        result = runner.invoke(app, args)
        assert result.exit_code == 2, result.output
        assert "not a LeRobot dataset" in result.output and "Traceback" not in result.output
