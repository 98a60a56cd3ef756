"""Door discovery, openness, hinge direction and target selection on a RoboCasa-named
HingeCabinet model, checked against the simulator."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from demoforge.extractors.doors import DiscoveryError, discover_doors, find_eef, select_target_door
from demoforge.extractors.handle_features import (
    door_openness,
    frame_pos,
    handle_features,
    hinge_direction,
)
from demoforge.extractors.replay import first_frame_positions, replay

# Seen from the robot at -x looking toward +x: the left door is hinged at y = +0.3 and opens
# toward the robot by turning clockwise about +z (negative range); the right door is hinged
# at y = -0.3 and opens counter-clockwise (positive range). The eef is a body on slide joints.
HINGE_CABINET = """
<mujoco>
  <compiler angle="radian"/>
  <worldbody>
    <body name="cab_1_main" pos="0.5 0 1">
      <geom type="box" size="0.2 0.3 0.3" pos="0.2 0 0"/>
      <body name="cab_1_leftdoor" pos="0 0.3 0">
        <joint name="cab_1_leftdoorhinge" type="hinge" axis="0 0 1" range="-1.5708 0"/>
        <geom type="box" size="0.01 0.15 0.3" pos="0 -0.15 0"/>
        <body name="cab_1_leftdoor_handle_body" pos="-0.03 -0.25 0">
          <geom name="cab_1_leftdoor_handle" type="capsule" size="0.01 0.05"/>
        </body>
      </body>
      <body name="cab_1_rightdoor" pos="0 -0.3 0">
        <joint name="cab_1_rightdoorhinge" type="hinge" axis="0 0 1" range="0 1.5708"/>
        <geom type="box" size="0.01 0.15 0.3" pos="0 0.15 0"/>
        <body name="cab_1_rightdoor_handle_body" pos="-0.03 0.25 0">
          <geom name="cab_1_rightdoor_handle" type="capsule" size="0.01 0.05"/>
        </body>
      </body>
      <geom name="drawer_handle" type="box" size="0.01 0.05 0.01" pos="0 0 -0.4"/>
    </body>
    <body name="gripper0_right_eef" pos="0 0 1">
      <joint name="eef_x" type="slide" axis="1 0 0"/>
      <joint name="eef_y" type="slide" axis="0 1 0"/>
      <geom type="sphere" size="0.02"/>
    </body>
  </worldbody>
</mujoco>
"""


@pytest.fixture(scope="module")
def cabinet() -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(HINGE_CABINET)


def test_discovery_pairs_handles_with_their_doors(cabinet):
    doors = discover_doors(cabinet)
    assert [d.joint_name for d in doors] == ["cab_1_leftdoorhinge", "cab_1_rightdoorhinge"]
    # bodies are preferred to geoms; the drawer handle on the static body is not a door handle
    assert [d.handle.name for d in doors] == [
        "cab_1_leftdoor_handle_body",
        "cab_1_rightdoor_handle_body",
    ]
    only_geom = discover_doors(cabinet, handle="cab_1_rightdoor_handle")
    assert [(d.joint_name, d.handle.kind) for d in only_geom] == [("cab_1_rightdoorhinge", "geom")]


def _qpos(model, left: float, right: float, eef=(0.0, 0.0)) -> np.ndarray:
    qpos = np.zeros(model.nq)
    qpos[model.jnt_qposadr[0]] = left
    qpos[model.jnt_qposadr[1]] = right
    qpos[model.jnt_qposadr[2]], qpos[model.jnt_qposadr[3]] = eef
    return qpos


@pytest.mark.parametrize("fraction", [0.0, 0.25, 0.5, 1.0])
def test_openness_per_door_follows_swept_angles(cabinet, fraction):
    left, right = discover_doors(cabinet)
    qpos = _qpos(cabinet, -1.5708 * fraction, 1.5708 * fraction)
    assert door_openness(qpos, left) == pytest.approx(fraction, abs=1e-4)
    assert door_openness(qpos, right) == pytest.approx(fraction, abs=1e-4)


def test_hinge_direction_matches_the_simulated_swing(cabinet):
    data = mujoco.MjData(cabinet)
    for door, expected in zip(discover_doors(cabinet), (-1.0, 1.0), strict=True):
        data.qpos[:] = _qpos(cabinet, 0.0, 0.0)
        mujoco.mj_kinematics(cabinet, data)
        anchor = data.xanchor[door.joint_id].copy()
        before = frame_pos(data, door.handle) - anchor
        assert hinge_direction(data, door) == expected
        # open the door a little and look at which way the handle turned about world +z
        opened = 0.3 * (door.range_lo if door.opens_negative else door.range_hi)
        data.qpos[door.qpos_adr] = opened
        mujoco.mj_kinematics(cabinet, data)
        after = frame_pos(data, door.handle) - anchor
        assert np.sign(np.cross(before, after)[2]) == expected
        # and both doors swing toward the robot (-x)
        assert after[0] < before[0]


def test_handle_to_eef_is_handle_minus_eef(cabinet):
    data = mujoco.MjData(cabinet)
    door = discover_doors(cabinet)[1]
    eef = find_eef(cabinet)
    data.qpos[:] = _qpos(cabinet, 0.0, 0.4, eef=(0.1, -0.2))
    mujoco.mj_kinematics(cabinet, data)
    features = handle_features(data, door, eef)
    np.testing.assert_allclose(features[3:6], frame_pos(data, door.handle) - data.xpos[eef.id])
    np.testing.assert_allclose(np.linalg.norm(features[7:10]), 1.0)


def test_target_is_fixed_from_the_first_frame(cabinet):
    doors = discover_doors(cabinet)
    eef = find_eef(cabinet)
    # the eef starts near the right handle, then travels to the left one
    path = np.linspace([0.4, -0.2], [0.4, 0.2], 20)
    states = np.stack(
        [np.concatenate([[0.0], _qpos(cabinet, 0.0, 0.0, p), np.zeros(cabinet.nv)]) for p in path]
    )
    handles0, eef0 = first_frame_positions(cabinet, states, doors, eef)
    target, rule = select_target_door(doors, handles0, eef0)
    assert doors[target].joint_name == "cab_1_rightdoorhinge"
    assert "nearest" in rule
    result = replay(cabinet, states, doors, target, eef)
    np.testing.assert_allclose(result.handle[:, 0:3], np.repeat(result.handle[:1, 0:3], 20, axis=0))
    assert result.openness_all.shape == (20, 2)
    # the RoboCasa fixture reference restricts the choice to that fixture's doors
    target, rule = select_target_door(doors, handles0, eef0, fixture="cab_1")
    assert "fixture_refs.fxtr = 'cab_1'" in rule


def test_one_pass_trace_gives_every_door_the_single_frame_features(cabinet):
    from demoforge.extractors.replay import trace_kinematics

    doors, eef = discover_doors(cabinet), find_eef(cabinet)
    angles = np.linspace(0.0, 1.0, 7)
    states = np.stack(
        [
            np.concatenate([[0.0], _qpos(cabinet, -1.2 * a, 0.9 * a, (0.3 * a, -0.1)), [0] * 4])
            for a in angles
        ]
    )
    trace = trace_kinematics(cabinet, states, doors, eef)
    data = mujoco.MjData(cabinet)
    for i, door in enumerate(doors):
        result = trace.result(doors, i)
        for t in range(len(states)):
            data.qpos[:] = states[t, 1 : 1 + cabinet.nq]
            mujoco.mj_kinematics(cabinet, data)
            np.testing.assert_allclose(result.handle[t], handle_features(data, door, eef))
            np.testing.assert_allclose(result.hinge_anchor[t], data.xanchor[door.joint_id])
    last = trace.rows(slice(1, None))
    np.testing.assert_array_equal(last.result(doors, 1).handle, trace.result(doors, 1).handle[1:])


def test_override_naming_nothing_lists_existing_names(cabinet):
    with pytest.raises(DiscoveryError, match=r"no joint named 'nope'.*cab_1_leftdoorhinge"):
        discover_doors(cabinet, door_joint="nope")
    with pytest.raises(DiscoveryError, match=r"no site, body or geom named 'nope'.*cab_1_main"):
        discover_doors(cabinet, handle="nope")
    with pytest.raises(DiscoveryError, match=r"no site, body or geom named 'nope'"):
        find_eef(cabinet, "nope")


def test_asset_paths_are_rewritten_to_this_machine(tmp_path):
    import gzip

    from demoforge.extractors.scene import (
        SceneError,
        load_model,
        local_asset_roots,
        rewrite_asset_paths,
    )

    local = local_asset_roots()["robosuite/models/assets/"]
    foreign = '<mujoco><asset><mesh name="m" file="/home/someone/robosuite/robosuite/models/assets/robots/panda/meshes/link0.stl"/></asset><worldbody><geom type="mesh" mesh="m"/></worldbody></mujoco>'
    rewritten, missing = rewrite_asset_paths(foreign)
    assert missing == []
    assert f'file="{local}/robots/panda/meshes/link0.stl"' in rewritten
    path = tmp_path / "model.xml.gz"
    with gzip.open(path, "wt") as f:
        f.write(foreign.replace("link0.stl", "no_such_mesh.stl"))
    with pytest.raises(
        SceneError, match=r"(?s)model.xml.gz: 1 asset file\(s\) not found.*no_such_mesh.stl"
    ):
        load_model(path, kinematic=False)
    # replay needs no mesh that only a non-handle geom uses, so the kinematic load succeeds
    assert load_model(path).nq == 0


def test_kinematic_model_keeps_frames_of_the_full_model(door_dataset):
    from demoforge.pipelines.machinery.dataset_io import open_dataset

    extras = open_dataset(door_dataset).extras(0)
    from demoforge.extractors.scene import load_model

    full, kinematic = load_model(extras.model_path, kinematic=False), load_model(extras.model_path)
    assert (full.nq, full.nbody, full.nsite, full.njnt) == (
        kinematic.nq,
        kinematic.nbody,
        kinematic.nsite,
        kinematic.njnt,
    )
    assert kinematic.ngeom < full.ngeom
    results = []
    for model in (full, kinematic):
        doors = discover_doors(model)
        results.append(replay(model, extras.states, doors, 0, find_eef(model)))
    np.testing.assert_array_equal(results[0].handle, results[1].handle)
    np.testing.assert_array_equal(results[0].eef_pos, results[1].eef_pos)


def test_latch_joint_is_not_a_door():
    from demoforge.evaluators.sim_env import DoorEnvConfig, make_door_env

    env = make_door_env(DoorEnvConfig(cameras=(), use_latch=True))
    model = env.sim.model._model
    doors = discover_doors(model)
    assert [d.joint_name for d in doors] == ["Door_hinge"]  # not "Door_latch_joint"
    assert doors[0].handle.name == "Door_handle"
