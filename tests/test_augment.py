"""``augment`` on the collected Door dataset, checked against robosuite's own observables."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from demoforge.errors import OptionError
from demoforge.evaluators.sim_env import DoorEnvConfig, make_door_env
from demoforge.extractors.episode_features import Overrides
from demoforge.extractors.handle_features import HANDLE_FEATURE_NAMES
from demoforge.extractors.scene import read_model_xml
from demoforge.options import parse_episode_spec, render_episode_spec
from demoforge.pipelines.augment import AugmentConfig, augment
from demoforge.pipelines.machinery.dataset_io import load_lerobot, open_dataset
from demoforge.pipelines.machinery.shards import ShardError
from tests.test_dataset_io import make_v21_copy

NEW_FEATURES = list(HANDLE_FEATURE_NAMES)


@pytest.fixture(scope="module")
def augmented(door_dataset, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("augment") / "door_aug"
    augment(AugmentConfig(source=door_dataset, out=out, concat_state=True))
    return out


def test_features_equal_robosuite_observables(door_dataset, augmented):
    view = open_dataset(augmented)
    env = make_door_env(DoorEnvConfig(cameras=()))
    for ep in view.episodes[:2]:
        extras = open_dataset(door_dataset).extras(ep.index)
        env.reset_from_xml_string(read_model_xml(extras.model_path))
        handle_pos = view.column(ep.index, "observation.handle_pos")
        handle_to_eef = view.column(ep.index, "observation.handle_to_eef_pos")
        for t in (0, ep.length // 2, ep.length - 1):
            env.sim.set_state_from_flattened(extras.states[t])
            env.sim.forward()
            obs = env._get_observations(force_update=True)
            np.testing.assert_allclose(handle_pos[t], obs["handle_pos"], atol=1e-6)
            np.testing.assert_allclose(handle_to_eef[t], obs["handle_to_eef_pos"], atol=1e-6)


def test_openness_is_zero_closed_and_one_open(augmented, door_dataset):
    view = open_dataset(augmented)
    openness = view.column(0, "observation.door_openness").reshape(-1)
    assert openness[0] == pytest.approx(0.0, abs=1e-3)
    assert openness[-1] == pytest.approx(1.0, abs=2e-2)
    hinge = view.column(0, "observation.hinge_direction").reshape(-1)
    assert set(hinge) == {1.0}  # robosuite's Door opens toward positive angles about +z


def test_output_loads_with_lerobot_with_stats_and_names(augmented, door_dataset):
    ds = load_lerobot(augmented)
    assert ds.num_episodes == 3
    info = json.loads((augmented / "meta" / "info.json").read_text())
    for key in NEW_FEATURES:
        assert info["features"][key]["names"] == HANDLE_FEATURE_NAMES[key]
        assert key in ds.meta.stats, key
        assert set(ds.meta.stats[key]) >= {"min", "max", "mean", "std", "count"}
    assert info["features"]["observation.state"]["shape"] == [27]
    assert info["features"]["observation.state"]["names"][16:19] == [
        "handle_pos_x",
        "handle_pos_y",
        "handle_pos_z",
    ]
    item = ds[10]
    assert item["observation.state"].shape == (27,)
    np.testing.assert_allclose(
        item["observation.state"][16:19].numpy(), item["observation.handle_pos"].numpy()
    )
    # per-episode stats columns exist for every new feature (so split/merge keep them)
    import pyarrow.parquet as pq

    columns = pq.read_table(
        augmented / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
    ).column_names
    for key in [*NEW_FEATURES, "observation.state"]:
        assert f"stats/{key}/mean" in columns
    # stats match the data
    values = open_dataset(augmented).column(1, "observation.door_openness")
    assert ds.meta.stats["observation.door_openness"]["max"][0] == pytest.approx(1.0, abs=2e-2)
    assert float(values.min()) >= 0.0
    # source features and videos are unchanged; extras and card are carried over
    src = open_dataset(door_dataset)
    np.testing.assert_array_equal(
        src.column(2, "action"), open_dataset(augmented).column(2, "action")
    )
    src_video = src.episode(0).videos["observation.images.agentview"][0]
    assert (augmented / src_video.relative_to(door_dataset)).read_bytes() == src_video.read_bytes()
    assert (augmented / "extras" / "episode_000002" / "states.npz").exists()
    card = (augmented / "README.md").read_text()
    assert "observation.handle_to_eef_pos" in card and "handle_pos - eef_pos" in card
    assert "augment" in card and "Door_hinge" in card and "sha256" in card


def test_door_handle_point_stays_the_site_and_geom_is_the_bar(door_dataset, augmented, tmp_path):
    """robosuite's Door keeps its site ``Door_handle`` (0.160 m from the origin of its body
    ``Door_latch``); ``--handle-point geom`` gives the bar geom ``Door_handle``, 5 cm along it."""
    import pyarrow.parquet as pq

    records = pq.read_table(augmented / "meta" / "augment_episodes.parquet").to_pylist()
    assert {(r["handle_point"], r["handle"], r["handle_body"]) for r in records} == {
        ("site", "Door_handle", "Door_latch")
    }
    assert records[0]["handle_offset_m"] == pytest.approx(np.hypot(0.125, 0.10), abs=1e-6)
    assert "site Door_handle (generic: a handle site" in (augmented / "README.md").read_text()
    out = tmp_path / "geom"
    report = augment(
        AugmentConfig(
            source=door_dataset,
            out=out,
            episodes=[0],
            overrides=Overrides(handle_point="geom"),
        )
    )
    assert (report.records[0]["handle_point"], report.records[0]["handle"]) == (
        "geom",
        "Door_handle",
    )
    assert report.records[0]["handle_offset_m"] == pytest.approx(np.hypot(0.075, 0.10), abs=1e-6)
    gap = open_dataset(out).column(0, "observation.handle_pos") - open_dataset(augmented).column(
        0, "observation.handle_pos"
    )
    np.testing.assert_allclose(np.linalg.norm(gap, axis=1), 0.05, atol=1e-6)


def test_v21_input_becomes_v30_output(door_dataset, tmp_path):
    v21 = make_v21_copy(door_dataset, tmp_path / "v21")
    before = sorted(p.relative_to(v21) for p in v21.rglob("*"))
    out = tmp_path / "v21_aug"
    report = augment(AugmentConfig(source=v21, out=out, episodes=[0, 2]))
    assert sorted(p.relative_to(v21) for p in v21.rglob("*")) == before  # input untouched
    ds = load_lerobot(out)
    assert ds.meta.info.codebase_version == "v3.0"
    assert ds.num_episodes == 2
    for key in NEW_FEATURES:
        assert key in ds.meta.stats
    assert report.max_eef_error is not None and report.max_eef_error < 1e-4
    # episode 2 of the input is episode 1 of the output; its extras moved with it
    src_states = open_dataset(door_dataset).extras(2).states
    np.testing.assert_array_equal(open_dataset(out).extras(1).states, src_states)
    assert ds[0]["observation.images.agentview"].shape == (3, 48, 48)


def test_parse_episode_spec():
    assert parse_episode_spec("0,3,5-9") == [0, 3, 5, 6, 7, 8, 9]
    assert render_episode_spec([9, 0, 3, 5, 6, 7, 8]) == "0,3,5-9"
    assert parse_episode_spec(render_episode_spec([1, 2, 4, 10, 11, 12])) == [1, 2, 4, 10, 11, 12]
    assert parse_episode_spec(None) is None
    for bad in ("3-1", "abc", "-1", "1-", "1-3-5"):
        with pytest.raises(OptionError, match="bad episode spec"):
            parse_episode_spec(bad)


@pytest.fixture
def scratch(door_dataset, tmp_path) -> Path:
    copy = tmp_path / "src"
    shutil.copytree(door_dataset, copy)
    return copy


def _assert_nothing_written(tmp_path: Path) -> None:
    """No output; at most the partial folder that keeps finished shards for --resume."""
    assert set(p.name for p in tmp_path.iterdir()) <= {"src", "out.partial"}


def test_frame_count_mismatch_is_an_error_naming_the_episode(scratch, tmp_path):
    path = scratch / "extras" / "episode_000001" / "states.npz"
    np.savez(path, states=np.load(path)["states"][:10])
    with pytest.raises(ShardError, match="episode 1: states have 10 rows"):
        augment(AugmentConfig(source=scratch, out=tmp_path / "out"))
    _assert_nothing_written(tmp_path)


def test_nan_state_is_an_error_naming_episode_and_frame(scratch, tmp_path):
    path = scratch / "extras" / "episode_000002" / "states.npz"
    states = np.load(path)["states"]
    states[7, 3] = np.nan
    np.savez(path, states=states)
    with pytest.raises(ShardError, match="episode_000002: episode 2: frame 7: states contain NaN"):
        augment(AugmentConfig(source=scratch, out=tmp_path / "out"))
    _assert_nothing_written(tmp_path)


def test_override_naming_nothing_is_an_error(scratch, tmp_path):
    with pytest.raises(
        ShardError, match=r"shard-00000 \(episodes 0\): no joint named 'nope'.*Door_hinge"
    ):
        augment(
            AugmentConfig(
                source=scratch, out=tmp_path / "out", overrides=Overrides(door_joint="nope")
            )
        )
    _assert_nothing_written(tmp_path)


def test_missing_extras_is_an_error(scratch, tmp_path):
    shutil.rmtree(scratch / "extras")
    with pytest.raises(ValueError, match="no extras/ folder"):
        augment(AugmentConfig(source=scratch, out=tmp_path / "out"))
    _assert_nothing_written(tmp_path)


def test_resume_skips_finished_shards_and_refuses_other_work(door_dataset, tmp_path):
    out = tmp_path / "out"
    shards = {"run": 0}

    def interrupt_after_first(n: int) -> None:
        shards["run"] += 1
        if shards["run"] == 1:
            raise KeyboardInterrupt

    cfg = AugmentConfig(source=door_dataset, out=out, shard_size=1)
    with pytest.raises(KeyboardInterrupt):
        augment(cfg, on_episodes=interrupt_after_first)
    assert not out.exists()
    assert (tmp_path / "out.partial" / "shards" / "shard-00000" / "done.json").exists()
    with pytest.raises(ValueError, match=r"cannot resume.*handle: null -> \"Door_handle\""):
        augment(
            AugmentConfig(
                source=door_dataset,
                out=out,
                shard_size=1,
                resume=True,
                overrides=Overrides(handle="Door_handle"),
            )
        )
    shards["run"] = 0
    report = augment(AugmentConfig(source=door_dataset, out=out, shard_size=1, resume=True))
    assert report.resumed_shards == 1 and report.episodes == 3
    assert load_lerobot(out).num_episodes == 3
    assert not (tmp_path / "out.partial").exists()
    assert augment(AugmentConfig(source=door_dataset, out=out, shard_size=1, resume=True)).skipped
    with pytest.raises(ValueError, match="cannot resume.*concat_state: false -> true"):
        augment(
            AugmentConfig(
                source=door_dataset, out=out, shard_size=1, resume=True, concat_state=True
            )
        )


@pytest.mark.parametrize("where", ["in", "in/sub", "in/extras/aug", "."])
def test_output_overlapping_the_input_is_refused_before_any_work(scratch, tmp_path, where):
    before = {p: p.read_bytes() for p in scratch.rglob("*") if p.is_file()}
    out = (
        scratch
        if where == "in"
        else (scratch / where.removeprefix("in/") if where != "." else tmp_path)
    )
    with pytest.raises(ValueError, match="output (is|lies inside|would contain) the input"):
        augment(AugmentConfig(source=scratch, out=out))
    after = {p: p.read_bytes() for p in scratch.rglob("*") if p.is_file()}
    assert after == before


def test_corrupt_data_beyond_the_fidelity_limit_is_an_error(scratch, tmp_path):
    """A data parquet whose eef column decodes to garbage: the replay no longer reproduces
    it, which must fail naming episode and frame (not warn and write)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = open_dataset(scratch).episode(1).data_path
    table = pq.read_table(path)
    state = np.asarray(table["observation.state"].to_pylist(), dtype=np.float32)
    episode = table["episode_index"].to_numpy()
    frame = table["frame_index"].to_numpy()
    state[(episode == 1) & (frame == 5), 0] += 2.5e3  # as flipped bytes in a page decode
    column = pa.FixedSizeListArray.from_arrays(pa.array(state.reshape(-1)), state.shape[1])
    pq.write_table(
        table.set_column(
            table.column_names.index("observation.state"), "observation.state", column
        ),
        path,
    )
    with pytest.raises(
        ShardError, match=r"episode 1: frame 5: the replayed eef position is 2.5e\+03 m"
    ):
        augment(AugmentConfig(source=scratch, out=tmp_path / "out"))
    report = augment(
        AugmentConfig(source=scratch, out=tmp_path / "out2", allow_fidelity_error=True)
    )
    assert report.max_eef_error > 1e3


@pytest.mark.sim  # builds and replays a two-door MuJoCo model
def test_two_door_cabinet_dataset_gets_per_door_openness(tmp_path):
    """A RoboCasa-style dataset of a two-door HingeCabinet: door_openness_all per door and the
    target door from ep_meta's fixture reference."""
    import mujoco

    from demoforge.pipelines.machinery.dataset_io import write_dataset
    from demoforge.pipelines.machinery.extras import write_episode_extras
    from tests.test_extractors import HINGE_CABINET

    model = mujoco.MjModel.from_xml_string(HINGE_CABINET)
    src = tmp_path / "cabinet"
    frames, states = 12, []
    for t in range(frames + 1):  # left door swings open while the eef waits near the right one
        qpos = np.zeros(model.nq)
        qpos[model.jnt_qposadr[0]] = -1.5708 * t / frames
        qpos[model.jnt_qposadr[2]], qpos[model.jnt_qposadr[3]] = 0.4, -0.2
        states.append(np.concatenate([[t * 0.05], qpos, np.zeros(model.nv)]))
    features = {
        "observation.state": {"dtype": "float32", "shape": (2,), "names": ["a", "b"]},
        "action": {"dtype": "float32", "shape": (2,), "names": ["a", "b"]},
    }
    episode = [
        {"observation.state": np.zeros(2, np.float32), "action": np.zeros(2, np.float32)}
    ] * frames
    write_dataset(
        src,
        fps=20,
        features=features,
        robot_type="test",
        episodes=[(episode, "open the left door")],
    )
    write_episode_extras(
        src / "extras", 0, np.stack(states), HINGE_CABINET, {"fixture_refs": {"fxtr": "cab_1"}}
    )
    report = augment(AugmentConfig(source=src, out=tmp_path / "out"))
    # the door the episode opens, not the one nearest the eef at frame 0
    assert report.records[0]["target_door"] == "cab_1_leftdoorhinge"
    assert report.records[0]["target_rule"] == "fixture_refs.fxtr = 'cab_1', opened most"
    view = open_dataset(tmp_path / "out")
    names = view.features["observation.door_openness_all"]["names"]
    assert names == ["door_openness_cab_1_leftdoorhinge", "door_openness_cab_1_rightdoorhinge"]
    openness_all = view.column(0, "observation.door_openness_all")
    np.testing.assert_allclose(openness_all[:, 0], np.arange(frames) / frames, atol=1e-5)
    np.testing.assert_allclose(openness_all[:, 1], 0.0, atol=1e-6)
    assert set(view.column(0, "observation.hinge_direction").reshape(-1)) == {-1.0}
    assert "observation.door_openness_all" in load_lerobot(tmp_path / "out").meta.stats


def test_blind_source_as_environment_state_without_videos(door_dataset, tmp_path):
    """The ablation's blind arm: environment_state holds the recorded eef position (no door
    information), no videos are copied, and the card names the command that redoes it."""
    out = tmp_path / "blind"
    augment(
        AugmentConfig(
            source=door_dataset,
            out=out,
            feature_source="eef",
            as_environment_state=True,
            videos=False,
        )
    )
    ds = load_lerobot(out)
    spec = ds.meta.features["observation.environment_state"]
    assert spec["names"] == ["eef_pos_x", "eef_pos_y", "eef_pos_z"]
    assert not [k for k, v in ds.meta.features.items() if v["dtype"] == "video"]
    assert not (out / "videos").exists()
    item = ds[5]
    np.testing.assert_allclose(item["observation.environment_state"], item["observation.state"][:3])
    card = (out / "README.md").read_text()
    command = next(line for line in card.splitlines() if "`demoforge augment " in line)
    assert "--features eef" in command and "--no-videos" in command
    assert "--as-environment-state" in card and "duration:" in card


def test_handles_as_environment_state_replace_the_separate_keys(door_dataset, tmp_path):
    out = tmp_path / "env"
    augment(AugmentConfig(source=door_dataset, out=out, as_environment_state=True))
    features = load_lerobot(out).meta.features
    assert features["observation.environment_state"]["names"] == [
        n for names in HANDLE_FEATURE_NAMES.values() for n in names
    ]
    assert not set(NEW_FEATURES) & set(features)


def test_subset_card_restates_the_success_rate_and_checks(door_dataset, tmp_path):
    from demoforge.pipelines.cards import check_card

    out = tmp_path / "subset"
    augment(AugmentConfig(source=door_dataset, out=out, episodes=[0, 2]))
    assert check_card(out) == []
    assert "(2/2)" in (out / "README.md").read_text()
