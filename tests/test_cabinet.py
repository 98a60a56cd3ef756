"""The two-door cabinet task (evaluators/cabinet_env.py): RoboCasa HingeCabinet names, the
expert opening the drawn target door, collect + augment picking that door with handle
positions equal to MuJoCo's own, and eval sim on it. No cameras: fast on 2 cores."""

from __future__ import annotations

import gzip
import json

import mujoco
import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from demoforge.evaluators.cabinet_env import (
    BAR_STANDOFF_M,
    FIXTURE,
    HINGE_RANGES,
    handle_geom,
    hinge_joint,
)
from demoforge.evaluators.policies.expert import DoorExpert
from demoforge.evaluators.rollout import run_episode
from demoforge.evaluators.sim_env import CabinetEnvConfig, make_door_env, mujoco_of, reset_door_env
from demoforge.extractors.doors import RULE_ROBOCASA_BAR, discover_doors
from demoforge.pipelines.augment import AugmentConfig, augment
from demoforge.pipelines.cabinet import cabinet_stage
from demoforge.pipelines.cli import app
from demoforge.pipelines.collect import CollectConfig, collect
from demoforge.pipelines.machinery.dataset_io import load_lerobot, open_dataset

CFG = CabinetEnvConfig(cameras=())
ROBOCASA_EP_META_KEYS = {
    "layout_id",
    "style_id",
    "object_cfgs",
    "fixtures",
    "gen_textures",
    "lang",
    "fixture_refs",
    "cam_configs",
    "init_robot_base_pos",
    "init_robot_base_ori",
}
runner = CliRunner()


@pytest.fixture(scope="module")
def env():
    env = make_door_env(CFG)
    env.hard_reset = False
    yield env
    env.close()


@pytest.fixture(scope="module")
def cabinet_dataset(tmp_path_factory):
    """Two expert episodes (seeds 0 and 1: one left, one right target door), augmented."""
    root = tmp_path_factory.mktemp("cabinet")
    collected = collect(
        CollectConfig(out=root / "cabinet", episodes=2, seed=0, max_steps=200, env=CFG)
    )
    report = augment(
        AugmentConfig(source=collected.out, out=root / "cabinet_aug", concat_state=True)
    )
    return collected, report


def test_cabinet_has_robocasa_names_ranges_and_bar_handles(env):
    reset_door_env(env, 0)
    model, data = mujoco_of(env)
    doors = discover_doors(model)
    assert [d.joint_name for d in doors] == [hinge_joint("left"), hinge_joint("right")]
    assert hinge_joint("left") == "cab_1_main_group_leftdoorhinge"
    for door, side in zip(doors, ("left", "right"), strict=True):
        assert (door.range_lo, door.range_hi) == pytest.approx(HINGE_RANGES[side])
        assert door.handle.kind == "geom" and door.handle.name == handle_geom(side)
        assert door.handle.name == f"{FIXTURE}_main_group_{side}_door_handle_handle"
        assert door.handle_rule == RULE_ROBOCASA_BAR
        # the bar stands off the door surface (the handle body's site) by the connector length,
        # 0.050 m as RoboCasa's BarHandle
        site = mujoco.mj_name2id(
            model, mujoco.mjtObj.mjOBJ_SITE, f"{FIXTURE}_main_group_{side}_door_handle_default_site"
        )
        offset = data.geom_xpos[door.handle.id] - data.site_xpos[site]
        assert np.linalg.norm(offset) == pytest.approx(BAR_STANDOFF_M, abs=1e-9)
        assert BAR_STANDOFF_M == 0.05
    assert HINGE_RANGES == {"left": (-1.57, 0.0), "right": (0.0, 1.57)}


def test_target_door_and_placement_are_drawn_per_seed_and_reproducible(env):
    model = mujoco_of(env)[0]
    body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, env.placement_body)
    drawn = {}
    for seed in range(6):
        reset_door_env(env, seed)
        drawn[seed] = (env.target_side, model.body_pos[body].copy())
    assert {side for side, _ in drawn.values()} == {"left", "right"}
    assert len({tuple(pos.round(6)) for _, pos in drawn.values()}) == 6
    reset_door_env(env, 3)
    assert env.target_side == drawn[3][0]
    np.testing.assert_array_equal(model.body_pos[body], drawn[3][1])
    meta = env.episode_meta()
    assert ROBOCASA_EP_META_KEYS <= set(meta)
    assert meta["fixture_refs"] == {"fxtr": FIXTURE}
    assert meta["lang"] == f"open the {env.target_side} door"
    assert meta["target_door_joint"] == hinge_joint(env.target_side)


def test_expert_opens_the_target_door_and_leaves_the_other(env):
    sides = []
    for seed in (0, 1):
        rollout = run_episode(env, CFG, DoorExpert(), seed, max_steps=200)
        sides.append(rollout.meta["target_door"])
        assert rollout.success, (seed, rollout.openness.max())
        assert rollout.openness[-1] >= 0.9
        assert rollout.openness_all[:, 1 - rollout.target_door].max() < 0.05
        assert rollout.env_success[-1]
    assert sorted(sides) == ["left", "right"]


def test_collect_writes_robocasa_ep_meta_and_language_tasks(cabinet_dataset):
    collected, _ = cabinet_dataset
    assert collected.successes == 2
    view = open_dataset(collected.out)
    ds = load_lerobot(collected.out)
    assert ds.num_episodes == 2
    start, langs = 0, []
    for ep in view.episodes:
        meta = view.extras(ep.index).ep_meta
        assert ROBOCASA_EP_META_KEYS <= set(meta) and meta["success"]
        assert ep.tasks == [meta["lang"]] and ds[start]["task"] == meta["lang"]
        start += ep.length
        langs.append(meta["lang"])
    assert sorted(langs) == ["open the left door", "open the right door"]
    dataset_meta = json.loads((collected.out / "extras" / "dataset_meta.json").read_text())
    assert dataset_meta["env_name"] == "TwoDoorCabinet"
    assert "--env cabinet" in (collected.out / "README.md").read_text()


def test_augment_picks_the_target_door_and_the_bar_position_is_mujocos(cabinet_dataset):
    collected, report = cabinet_dataset
    view, aug = open_dataset(collected.out), open_dataset(report.out)
    for record in report.records:
        ep = record["episode_index"]
        extras = view.extras(ep)
        assert record["target_door"] == extras.ep_meta["target_door_joint"], record
        assert record["handle"] == handle_geom(extras.ep_meta["target_door"])
        # MuJoCo itself, from the saved model and states: the bar geom's world position
        model = mujoco.MjModel.from_xml_string(gzip.decompress(extras.model_path.read_bytes()))
        data = mujoco.MjData(model)
        bar = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, record["handle"])
        handle_pos = aug.column(ep, "observation.handle_pos")
        states = extras.states
        for t in (0, len(states) // 2, len(states) - 1):
            data.qpos[:] = states[t, 1 : 1 + model.nq]
            mujoco.mj_kinematics(model, data)
            np.testing.assert_allclose(handle_pos[t], data.geom_xpos[bar], atol=1e-6)
        openness = aug.column(ep, "observation.door_openness")
        assert openness[-1] >= 0.9 and openness[0] < 0.01
    ds = load_lerobot(report.out)
    assert ds[0]["observation.state"].shape == (27,)
    assert runner.invoke(app, ["card", "--check", str(report.out)]).exit_code == 0


def test_eval_sim_runs_on_the_cabinet(tmp_path):
    out = tmp_path / "eval"
    args = ["eval", "sim", "--policy", "expert", "--out", str(out), "--env", "cabinet"]
    result = runner.invoke(app, [*args, "--episodes", "2", "--seed", "4", "--max-steps", "200"])
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["env"]["name"] == "cabinet"
    assert (summary["episodes"], summary["successes"]) == (2, 2)
    rows = pq.read_table(out / "episodes.parquet").to_pylist()
    # the expert opens its target door only: any-door holds, all-doors does not
    assert [
        (r["success_target_door"], r["success_any_door"], r["success_all_doors"]) for r in rows
    ] == [(True, True, False)] * 2
    assert all(r["success_env"] for r in rows)
    zero = runner.invoke(
        app,
        ["eval", "sim", "--policy", "zero", "--out", str(tmp_path / "zero"), "--env", "cabinet"]
        + ["--episodes", "1", "--max-steps", "20"],
    )
    assert zero.exit_code == 0, zero.output
    assert json.loads((tmp_path / "zero" / "summary.json").read_text())["success_rate"] == 0.0


def test_cabinet_stage_reports_expert_and_target_door(tmp_path):
    result = cabinet_stage(tmp_path, episodes=1, seed=1)
    assert (result.successes, result.seeds) == (1, 1)
    assert (result.target_matches, result.episodes) == (1, 1)
    assert result.figure() == (
        "expert 1/1 target doors opened; augment picked the target door in 1/1"
    )
