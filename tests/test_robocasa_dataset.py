"""``augment`` on a dataset written as RoboCasa's own writer writes one (tests/robocasa_layout.py):
v2.1, unnamed float64 state (16) and action (12), GR00T metadata, one saved state per action,
model XML with another machine's asset paths."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import mujoco
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from demoforge.extractors.handle_features import HANDLE_FEATURE_NAMES
from demoforge.extractors.state_layout import (
    ROBOCASA_STATE_NAMES,
    RULE_GENERIC,
    RULE_MODALITY,
    RULE_ROBOCASA,
    eef_from_base_frame,
    element_names,
    quat_xyzw_to_mat,
)
from demoforge.pipelines.augment import AugmentConfig, augment
from demoforge.pipelines.cards import check_card
from demoforge.pipelines.cli import app
from demoforge.pipelines.machinery.dataset_io import load_lerobot, open_dataset
from demoforge.pipelines.machinery.shards import ShardError
from tests.robocasa_layout import (
    BAR_OFFSET_M,
    FRAMES,
    LEFT_BAR,
    LEFT_HANDLE_BODY,
    LEFT_HINGE,
    LEFT_SITE,
    MODALITY,
    scene_model,
    write_robocasa_dataset,
)

HANDLE_NAMES = [n for names in HANDLE_FEATURE_NAMES.values() for n in names]
runner = CliRunner()


@pytest.fixture(scope="module")
def robocasa(tmp_path_factory) -> Path:
    return write_robocasa_dataset(tmp_path_factory.mktemp("robocasa") / "OpenCabinet")


@pytest.fixture(scope="module")
def concatenated(robocasa, tmp_path_factory):
    out = tmp_path_factory.mktemp("robocasa_aug") / "OpenCabinet_aug"
    return augment(AugmentConfig(source=robocasa, out=out, concat_state=True))


def _copy(src: Path, tmp_path: Path) -> Path:
    copy = tmp_path / "src"
    shutil.copytree(src, copy)
    return copy


def test_the_fixture_is_what_robocasa_writes(robocasa):
    info = json.loads((robocasa / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v2.1" and info["robot_type"] == "PandaOmron"
    for key, width in (("observation.state", 16), ("action", 12)):
        assert info["features"][key] == {"dtype": "float64", "shape": [width], "names": None}
    stats = json.loads((robocasa / "meta" / "stats.json").read_text())
    assert set(stats["action"]) == {"mean", "std", "min", "max", "q01", "q99"}
    view = open_dataset(robocasa)
    for ep in view.episodes:
        assert len(view.extras(ep.index).saved_states) == ep.length == FRAMES
    xml = (robocasa / "extras" / "episode_000000" / "model.xml.gz").read_bytes()
    import gzip

    text = gzip.decompress(xml).decode()
    assert text.startswith("<?xml") and 'file="/home/recorder/' in text


def test_concat_state_loads_in_lerobot_with_names_and_one_dtype(robocasa, concatenated):
    out = concatenated.out
    info = json.loads((out / "meta" / "info.json").read_text())
    state, action = info["features"]["observation.state"], info["features"]["action"]
    assert state["dtype"] == "float64" and state["shape"] == [27]
    assert state["names"] == [*ROBOCASA_STATE_NAMES, *HANDLE_NAMES]
    assert action["dtype"] == "float64" and action["shape"] == [12]
    assert action["names"][4] == "control_mode" and action["names"][-1] == "gripper_close"
    schema = pq.read_schema(next((out / "data").rglob("*.parquet")))
    assert schema.field("observation.state").type == pa.list_(pa.float64(), 27)
    assert schema.field("action").type == pa.list_(pa.float64(), 12)
    ds = load_lerobot(out)
    assert ds.num_episodes == 2 and ds[3]["observation.state"].shape == (27,)
    assert ds[3]["action"].shape == (12,)
    assert {"q01", "q99", "mean", "count"} <= set(ds.meta.stats["observation.state"])
    # the source's 16 values and its actions are bit-identical; the appended ones are the
    # float32 handle features widened to float64
    src, aug = open_dataset(robocasa), open_dataset(out)
    for ep in (0, 1):
        np.testing.assert_array_equal(
            aug.column(ep, "observation.state")[:, :16], src.column(ep, "observation.state")
        )
        np.testing.assert_array_equal(aug.column(ep, "action"), src.column(ep, "action"))
        np.testing.assert_array_equal(
            aug.column(ep, "observation.state")[:, 16:19], aug.column(ep, "observation.handle_pos")
        )
    assert check_card(out) == []
    assert runner.invoke(app, ["card", "--check", str(out)]).exit_code == 0
    card = (out / "README.md").read_text()
    assert "keeps the input's dtype (float64)" in card
    assert "observation.state from meta/modality.json" in card


def test_meta_files_it_does_not_read_are_kept(robocasa, concatenated, tmp_path):
    out = concatenated.out
    for name in ("modality.json", "embodiment.json"):
        assert (out / "meta" / name).read_bytes() == (robocasa / "meta" / name).read_bytes()
    source_stats = (robocasa / "meta" / "stats.json").read_bytes()
    assert (out / "meta" / "source_stats.json").read_bytes() == source_stats
    card = (out / "README.md").read_text()
    assert "meta/embodiment.json, meta/modality.json, meta/source_stats.json" in card
    assert "GR00T-style stats, mean/std/min/max/q01/q99" in card
    # and they survive the next step, which reads the first one's output
    again = augment(AugmentConfig(source=out, out=tmp_path / "again", feature_source="eef"))
    for name in ("modality.json", "embodiment.json", "source_stats.json"):
        assert (again.out / "meta" / name).read_bytes() == (out / "meta" / name).read_bytes()
    assert check_card(again.out) == []


def test_handle_point_is_the_bar_with_its_offset_recorded(concatenated):
    model = scene_model()
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    bar = data.geom_xpos[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, LEFT_BAR)]
    site = data.site_xpos[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, LEFT_SITE)]
    assert np.linalg.norm(bar - site) == pytest.approx(BAR_OFFSET_M, abs=1e-9)
    view = open_dataset(concatenated.out)
    handle_pos = view.column(0, "observation.handle_pos")
    np.testing.assert_allclose(handle_pos[0], bar, atol=1e-6)  # the doors are shut at frame 0
    for record in concatenated.records:
        assert record["target_door"] == LEFT_HINGE and record["handle"] == LEFT_BAR
        assert record["handle_point"] == "geom" and record["handle_body"] == LEFT_HANDLE_BODY
        assert record["handle_offset_m"] == pytest.approx(BAR_OFFSET_M)
        assert "RoboCasa fixture naming" in record["handle_point_rule"]
    # the gripper closes on the bar: handle_to_eef is zero while it holds it
    np.testing.assert_allclose(view.column(0, "observation.handle_to_eef_pos")[8:], 0, atol=1e-6)
    card = (concatenated.out / "README.md").read_text()
    assert f"geom {LEFT_BAR} (RoboCasa fixture naming" in card
    assert f"0.050 m from the origin of body {LEFT_HANDLE_BODY}" in card


def test_handle_point_option_picks_the_site_or_the_body(robocasa, concatenated, tmp_path):
    bar = open_dataset(concatenated.out).column(0, "observation.handle_pos")
    for point, name in (("site", LEFT_SITE), ("body", LEFT_HANDLE_BODY)):
        out = tmp_path / point
        result = runner.invoke(app, ["augment", str(robocasa), str(out), "--handle-point", point])
        assert result.exit_code == 0, result.output
        records = pq.read_table(out / "meta" / "augment_episodes.parquet").to_pylist()
        assert {(r["handle_point"], r["handle"]) for r in records} == {(point, name)}
        handle_pos = open_dataset(out).column(0, "observation.handle_pos")
        gap = np.linalg.norm(handle_pos - bar, axis=1)
        np.testing.assert_allclose(gap, BAR_OFFSET_M, atol=1e-6)  # behind the bar, every frame
        assert f"--handle-point {point}" in (out / "README.md").read_text()
    bad = runner.invoke(app, ["augment", str(robocasa), str(tmp_path / "x"), "--handle-point", "y"])
    assert bad.exit_code == 2 and "'y' is not one of 'auto'" in " ".join(bad.output.split())


def test_fidelity_is_checked_on_the_robocasa_state_layout(concatenated):
    assert concatenated.max_eef_error is not None and concatenated.max_eef_error < 1e-6
    assert concatenated.fidelity_not_checked is None
    for record in concatenated.records:
        assert record["recorded_eef"].startswith("base_pos + R(base_quat, xyzw)")
        assert record["state_alignment_rule"] == "one state row per frame"
    card = (concatenated.out / "README.md").read_text()
    assert "replay fidelity (max eef error)" in card and "fidelity not checked" not in card


def test_a_corrupted_state_fails_the_check_naming_episode_and_frame(robocasa, tmp_path):
    copy = _copy(robocasa, tmp_path)
    path = copy / "data" / "chunk-000" / "episode_000001.parquet"
    table = pq.read_table(path)
    state = np.asarray(table["observation.state"].to_pylist())
    state[5, ROBOCASA_STATE_NAMES.index("base_to_eef_pos_y")] += 0.05
    column = pa.FixedSizeListArray.from_arrays(pa.array(state.reshape(-1)), 16)
    index = table.column_names.index("observation.state")
    pq.write_table(table.set_column(index, "observation.state", column), path)
    with pytest.raises(ShardError, match=r"episode 1: frame 5: the replayed eef position is 0.05"):
        augment(AugmentConfig(source=copy, out=tmp_path / "out"))
    assert not (tmp_path / "out").exists()


def test_without_a_known_layout_the_card_says_fidelity_not_checked(robocasa, tmp_path):
    copy = _copy(robocasa, tmp_path)
    (copy / "meta" / "modality.json").unlink()
    info = json.loads((copy / "meta" / "info.json").read_text())
    info["robot_type"] = "SomeOtherRobot"
    (copy / "meta" / "info.json").write_text(json.dumps(info))
    out = tmp_path / "out"
    result = runner.invoke(app, ["augment", str(copy), str(out), "--concat-state"])
    assert result.exit_code == 0, result.output
    said = " ".join(result.output.split())
    assert "fidelity not checked: observation.state has neither eef_pos_x/y/z" in said
    names = json.loads((out / "meta" / "info.json").read_text())["features"]
    assert names["observation.state"]["names"][:16] == [f"state_{i}" for i in range(16)]
    card = (out / "README.md").read_text()
    assert "| replay fidelity | fidelity not checked: observation.state has neither" in card
    assert f"its names: {RULE_GENERIC}" in card
    assert check_card(out) == []


def test_element_names_rules():
    assert element_names("observation.state", 16, None, modality=MODALITY).rule == RULE_MODALITY
    documented = element_names("observation.state", 16, None, robot_type="PandaOmron")
    assert documented.rule == RULE_ROBOCASA and documented.names == list(ROBOCASA_STATE_NAMES)
    assert element_names("action", 12, None, "PandaOmron").names == (
        element_names("action", 12, None, modality=MODALITY).names
    )
    assert element_names("observation.state", 15, None, "PandaOmron").rule == RULE_GENERIC
    broken = {"state": {"a": {"start": 0, "end": 3}, "b": {"start": 4, "end": 16}}}
    assert element_names("observation.state", 16, None, modality=broken).rule == RULE_GENERIC
    assert element_names("action", 2, ["x", "y"], "PandaOmron").names == ["x", "y"]


def test_base_frame_eef_matches_mujoco_and_needs_xyzw():
    rng = np.random.default_rng(3)
    wxyz = rng.normal(size=(5, 4))
    wxyz /= np.linalg.norm(wxyz, axis=1, keepdims=True)
    xyzw = np.c_[wxyz[:, 1:], wxyz[:, :1]]
    for q, expected in zip(xyzw, wxyz, strict=True):
        matrix = np.empty(9)
        mujoco.mju_quat2Mat(matrix, expected)
        np.testing.assert_allclose(quat_xyzw_to_mat(q[None])[0], matrix.reshape(3, 3), atol=1e-12)
    base, local = rng.normal(size=(5, 3)), rng.normal(size=(5, 3))
    world = eef_from_base_frame(base, xyzw, local)
    misread = eef_from_base_frame(base, wxyz, local)  # the other order gives another point
    assert np.linalg.norm(world - misread, axis=1).min() > 1e-3


def test_card_check_compares_dtypes_and_reads_openness_as_a_value(concatenated, tmp_path):
    out = _copy(concatenated.out, tmp_path)
    card = (out / "README.md").read_text()
    assert "`observation.door_openness` >= 0.9 at the last frame: 0/2" in card  # 60 % open
    info = json.loads((out / "meta" / "info.json").read_text())
    info["features"]["action"]["dtype"] = "float32"
    (out / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    problems = check_card(out)
    assert "feature action: the card states dtype float32, the data has float64" in problems
