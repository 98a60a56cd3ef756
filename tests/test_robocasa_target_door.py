"""The target door of a two-door RoboCasa-named cabinet whose handles are 10 cm apart, when the
arm starts nearer the door that the episode does NOT open (issue 9, item 6)."""

from __future__ import annotations

import gzip
from pathlib import Path

import mujoco
import numpy as np
import pytest
from typer.testing import CliRunner

from demoforge.extractors.doors import DiscoveryError
from demoforge.extractors.episode_features import Overrides, episode_features
from demoforge.extractors.target_door import (
    RULE_FRAME0,
    RULE_GRASP,
    RULE_OPENED,
    RULE_OVERRIDE,
    finger_bodies,
    first_grasp_frame,
)
from tests.test_extractors import HINGE_CABINET

# The cabinet of tests/test_extractors.py without its drawer (left handle at world (0.47, 0.05, 1), right
# handle at (0.47, -0.05, 1)), plus a two-finger gripper on the eef body as robosuite names
# its joints (gripper0_right_finger_joint1/2: each finger slides 0..4 cm away from the
# centre; the spread is 2 * (0.01 + q)).
_DRAWER = '      <geom name="drawer_handle" type="box" size="0.01 0.05 0.01" pos="0 0 -0.4"/>\n'
_EEF_GEOM = '      <geom type="sphere" size="0.02"/>\n'
_FINGERS = """      <body name="gripper0_right_leftfinger" pos="0 0.01 0">
        <joint name="gripper0_right_finger_joint1" type="slide" axis="0 1 0" range="0 0.04"/>
        <geom type="box" size="0.005 0.005 0.02"/>
      </body>
      <body name="gripper0_right_rightfinger" pos="0 -0.01 0">
        <joint name="gripper0_right_finger_joint2" type="slide" axis="0 1 0" range="-0.04 0"/>
        <geom type="box" size="0.005 0.005 0.02"/>
      </body>
"""
assert _DRAWER in HINGE_CABINET and _EEF_GEOM in HINGE_CABINET
TWO_DOOR_CABINET = HINGE_CABINET.replace(_DRAWER, "").replace(_EEF_GEOM, _EEF_GEOM + _FINGERS)
LEFT, RIGHT = "cab_1_leftdoorhinge", "cab_1_rightdoorhinge"
FRAMES = 30
START = (0.40, -0.08)  # 7.6 cm from the right handle, 14.8 cm from the left one
LEFT_GRASP = (0.45, 0.05)  # in front of the left handle
CLOSE_AT = 12


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(TWO_DOOR_CABINET)


@pytest.fixture(scope="module")
def model_path(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("cabinet") / "episode_000000" / "model.xml.gz"
    path.parent.mkdir()
    with gzip.open(path, "wt", encoding="utf-8") as f:
        f.write(TWO_DOOR_CABINET)
    return path


def episode_states(
    model: mujoco.MjModel, open_left: float = 0.0, close: bool = True, frames: int = FRAMES
) -> np.ndarray:
    """(frames, 1+nq+nv) states: the eef travels from START to LEFT_GRASP in 10 frames, the
    gripper closes at frame CLOSE_AT when ``close``, then the left door swings to
    ``open_left`` of its range. The right door never moves."""
    rows = []
    for t in range(frames):
        qpos = np.zeros(model.nq)
        travel = min(t / 10, 1.0)
        qpos[2:4] = np.array(START) + travel * (np.array(LEFT_GRASP) - np.array(START))
        fingers = 0.04 if not close or t < CLOSE_AT else 0.005
        qpos[4], qpos[5] = fingers, -fingers
        swing = max(0.0, (t - CLOSE_AT) / (frames - 1 - CLOSE_AT))
        qpos[0] = -1.5708 * open_left * swing
        rows.append(np.concatenate([[t * 0.05], qpos, np.zeros(model.nv)]))
    return np.stack(rows)


def features(model_path, states, **kwargs):
    return episode_features(0, model_path, states, **kwargs)


def test_the_opened_door_wins_over_the_nearer_one(model, model_path):
    result = features(model_path, episode_states(model, open_left=0.8))
    assert (result.target_door, result.target_rule) == (LEFT, RULE_OPENED)
    np.testing.assert_allclose(result.handle[0, 0:3], [0.47, 0.05, 1.0], atol=1e-9)
    assert result.handle[-1, 6] == pytest.approx(0.8)  # door_openness of the target
    # the fixture reference still names the cabinet, the rule then picks among its doors
    result = features(model_path, episode_states(model, open_left=0.8), fixture="cab_1")
    assert (result.target_door, result.target_rule) == (
        LEFT,
        f"fixture_refs.fxtr = 'cab_1', {RULE_OPENED}",
    )


def test_no_door_moving_takes_the_handle_nearest_the_first_grasp(model, model_path):
    result = features(model_path, episode_states(model, open_left=0.0))
    assert (result.target_door, result.target_rule) == (LEFT, RULE_GRASP)
    assert result.grasp_frame == CLOSE_AT
    result = features(model_path, episode_states(model, open_left=0.0, close=False))
    assert (result.target_door, result.target_rule) == (RIGHT, RULE_FRAME0)
    assert result.grasp_frame is None


def test_a_door_barely_moving_does_not_count_as_opened(model, model_path):
    # a 1% wobble of the left door (under MOVING_OPENNESS) with a grasp at the right handle
    states = episode_states(model, open_left=0.01)
    states[:, 3:5] = START  # the eef stays by the right handle and grasps there
    result = features(model_path, states)
    assert (result.target_door, result.target_rule) == (RIGHT, RULE_GRASP)


def test_target_door_override(model, model_path):
    states = episode_states(model, open_left=0.8)
    by_name = features(model_path, states, overrides=Overrides(target_door=RIGHT))
    assert (by_name.target_door, by_name.target_rule) == (RIGHT, f"{RULE_OVERRIDE} {RIGHT}")
    np.testing.assert_allclose(by_name.handle[:, 6], 0.0)  # the right door never opens
    nearest = features(model_path, states, overrides=Overrides(target_door="nearest"))
    assert (nearest.target_door, nearest.target_rule) == (LEFT, RULE_GRASP)
    no_grasp = episode_states(model, open_left=0.8, close=False)
    nearest = features(model_path, no_grasp, overrides=Overrides(target_door="nearest"))
    assert (nearest.target_door, nearest.target_rule) == (RIGHT, RULE_FRAME0)
    # a fixture reference naming only the right door picks it, unless the user overrides it
    fixture = "cab_1_rightdoor"
    assert features(model_path, states, fixture=fixture).target_door == RIGHT
    opened = features(
        model_path, states, fixture=fixture, overrides=Overrides(target_door="opened")
    )
    assert (opened.target_door, opened.target_rule) == (LEFT, RULE_OPENED)
    with pytest.raises(DiscoveryError, match=rf"'cab_9'.*{LEFT}, {RIGHT}"):
        features(model_path, states, overrides=Overrides(target_door="cab_9"))


def test_first_grasp_frame_ignores_opening_and_needs_two_fingers():
    spread = np.array([0.02, 0.06, 0.09, 0.09, 0.085, 0.07, 0.03])  # opens, then closes
    fingers = np.zeros((len(spread), 2, 3))
    fingers[:, 1, 1] = spread
    assert first_grasp_frame(fingers) == 5  # 0.09 - 0.07 >= 1 cm; 0.09 - 0.085 is not
    assert first_grasp_frame(fingers[:, :1]) is None


def test_only_the_eef_gripper_fingers_count():
    arm = """
    <body name="gripper{g}_right_gripper" pos="0 {y} 1">
      <body name="gripper{g}_right_eef"><site name="gripper{g}_right_grip_site"/></body>
      <body name="gripper{g}_finger_a"><joint name="gripper{g}_finger_joint1" type="slide"/>
        <geom size="0.01"/></body>
      <body name="gripper{g}_finger_b"><joint name="gripper{g}_finger_joint2" type="slide"/>
        <geom size="0.01"/></body>
    </body>"""
    xml = (
        "<mujoco><worldbody>"
        + arm.format(g=0, y=0)
        + arm.format(g=1, y=1)
        + "</worldbody></mujoco>"
    )
    two_arms = mujoco.MjModel.from_xml_string(xml)
    eef = mujoco.mj_name2id(two_arms, mujoco.mjtObj.mjOBJ_BODY, "gripper0_right_eef")
    names = [
        mujoco.mj_id2name(two_arms, mujoco.mjtObj.mjOBJ_BODY, b)
        for b in finger_bodies(two_arms, eef)
    ]
    assert names == ["gripper0_finger_a", "gripper0_finger_b"]
    assert len(finger_bodies(two_arms)) == 4


def _two_door_dataset(root: Path, model: mujoco.MjModel) -> Path:
    """The episode as RoboCasa's writer saves it (tests/robocasa_layout.py): one state row per
    action, the 16-d state of a base fixed at the origin, so that the replay is checked."""
    from tests.robocasa_layout import fixed_base_state, write_v21

    states = episode_states(model, open_left=0.8)
    data = mujoco.MjData(model)
    eef = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "gripper0_right_eef")
    eef_pos = []
    for row in states:
        data.qpos[:] = row[1 : 1 + model.nq]
        mujoco.mj_kinematics(model, data)
        eef_pos.append(data.xpos[eef].copy())
    observed = fixed_base_state(np.array(eef_pos), states[:, 5:7])
    episode = (states, observed, np.zeros((FRAMES, 12)))
    return write_v21(
        root, TWO_DOOR_CABINET, [episode], [{"fixture_refs": {"fxtr": "cab_1"}}], "open the door"
    )


def test_augment_cli_target_door(model, tmp_path):
    """``demoforge augment --target-door``: the default writes the opened door's handle; an
    override by name writes the other one."""
    from demoforge.pipelines.cli import app
    from demoforge.pipelines.machinery.dataset_io import open_dataset

    src = _two_door_dataset(tmp_path / "cabinet", model)
    runner = CliRunner()
    for option, handle_y in (([], 0.05), (["--target-door", RIGHT], -0.05)):
        out = tmp_path / f"out{len(option)}"
        result = runner.invoke(app, ["augment", str(src), str(out), *option])
        assert result.exit_code == 0, result.output
        assert "max eef replay error" in result.output
        handle_pos = open_dataset(out).column(0, "observation.handle_pos")
        np.testing.assert_allclose(handle_pos[0], [0.47, handle_y, 1.0], atol=1e-6)
    result = runner.invoke(app, ["augment", str(src), str(tmp_path / "bad"), "--target-door", "x"])
    assert result.exit_code == 2
    assert "--target-door 'x' names no door" in result.output
    assert not (tmp_path / "bad").exists()
