"""Simulator ground-truth tracks: real MuJoCo rendering of a collected Door episode."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from demoforge.extractors.gt_tracks import (
    GroundTruthError,
    SceneRenderer,
    focal_length,
    ground_truth_tracks,
    project,
)
from demoforge.extractors.scene import load_model
from demoforge.labelers.tracking.clips import query_grid
from demoforge.pipelines.machinery.dataset_io import open_dataset, read_video_frames

SIZE = 48  # the fixture's video size


@pytest.fixture(scope="module")
def episode(door_dataset):
    """Episode 0: full model, joint positions (T, nq), the decoded video, a renderer."""
    view = open_dataset(door_dataset)
    extras = view.extras(0)
    model = load_model(extras.model_path, kinematic=False)
    path, start, stop = view.episode(0).videos["observation.images.agentview"]
    renderer = SceneRenderer(model, "agentview", SIZE, SIZE)
    yield (
        model,
        extras.states[:, 1 : 1 + model.nq].copy(),
        read_video_frames(path, start, stop),
        renderer,
    )
    renderer.close()


def _id(model, kind, name: str) -> int:
    index = mujoco.mj_name2id(model, kind, name)
    assert index >= 0, name
    return index


def test_renders_match_the_recorded_video_and_queries_reproject(episode):
    model, qpos, video, renderer = episode
    data = mujoco.MjData(model)
    data.qpos[:] = qpos[0]
    mujoco.mj_forward(model, data)
    renderer.renderer.update_scene(data, camera=renderer.camera, scene_option=renderer.option)
    rgb = renderer.renderer.render()
    # same camera, same flip as the dataset's video (only compression differs)
    assert np.abs(rgb.astype(float) - video[0]).mean() < 8
    assert np.abs(rgb[::-1].astype(float) - video[0]).mean() > 20
    frames = renderer.render(qpos[:5])
    queries = query_grid(SIZE, SIZE, 10)
    gt = ground_truth_tracks(frames, queries, focal_length(model, renderer.camera, SIZE))
    assert gt.query_valid.all() and gt.visible[:, 0].all()
    assert np.abs(gt.tracks[:, 0] - queries).max() < 1e-4


def test_point_on_a_static_body_does_not_move(episode):
    model, qpos, _, renderer = episode
    frames = renderer.render(qpos[::6])
    static = {_id(model, mujoco.mjtObj.mjOBJ_BODY, "table"), 0}
    rows, cols = np.nonzero(np.isin(frames.body[0], list(static)))
    queries = np.stack([cols + 0.5, rows + 0.5], axis=1).astype(np.float32)[::7]
    gt = ground_truth_tracks(frames, queries, focal_length(model, renderer.camera, SIZE))
    assert len(queries) > 20 and set(gt.body.tolist()) <= static
    assert np.abs(gt.tracks - gt.tracks[:, :1]).max() < 1e-4


def test_handle_site_projects_onto_the_handle_pixels(episode):
    model, qpos, _, renderer = episode
    frames = renderer.render(qpos)
    site = _id(model, mujoco.mjtObj.mjOBJ_SITE, "Door_handle")
    latch = _id(model, mujoco.mjtObj.mjOBJ_BODY, "Door_latch")  # the handle geom's body
    data = mujoco.MjData(model)
    focal = focal_length(model, renderer.camera, SIZE)
    moved = []
    for t in range(len(qpos)):
        data.qpos[:] = qpos[t]
        mujoco.mj_kinematics(model, data)
        mujoco.mj_camlight(model, data)
        cam = renderer.camera
        xy, depth = project(
            data.site_xpos[site],
            data.cam_xpos[cam],
            data.cam_xmat[cam].reshape(3, 3),
            focal,
            (SIZE, SIZE),
        )
        col, row = int(xy[0]), int(xy[1])
        window = frames.body[t, max(row - 1, 0) : row + 2, max(col - 1, 0) : col + 2]
        assert depth > 0 and (window == latch).any(), f"frame {t}: handle site at {xy}"
        moved.append(xy)
    assert np.ptp(np.array(moved), axis=0).max() > 3  # the door opened: the handle moved


def test_closing_door_occludes_points_behind_it_then_reveals_them(episode):
    model, qpos, _, renderer = episode
    hinge = model.jnt_qposadr[_id(model, mujoco.mjtObj.mjOBJ_JOINT, "Door_hinge")]
    door = [_id(model, mujoco.mjtObj.mjOBJ_BODY, n) for n in ("Door_door", "Door_latch")]
    states = np.repeat(qpos[:1], 9, axis=0)
    states[:, hinge] = [0.4] * 3 + [0.0] * 3 + [0.4] * 3  # open, closed, open again
    frames = renderer.render(states)
    # background pixels that the closed door covers, with the closed door all around them
    covered = np.isin(frames.body[3], door)
    inner = covered[:-2, 1:-1] & covered[2:, 1:-1] & covered[1:-1, :-2] & covered[1:-1, 2:]
    behind = np.zeros_like(covered)
    behind[1:-1, 1:-1] = inner
    behind &= ~np.isin(frames.body[0], door) & (frames.body[0] >= 0)
    rows, cols = np.nonzero(behind)
    assert len(rows) >= 5
    queries = np.stack([cols + 0.5, rows + 0.5], axis=1).astype(np.float32)
    gt = ground_truth_tracks(frames, queries, focal_length(model, renderer.camera, SIZE))
    assert gt.visible[:, :3].all() and gt.visible[:, 6:].all()
    assert not gt.visible[:, 3:6].any()
    # the points did not move: occlusion, not motion, hid them
    assert np.abs(gt.tracks - gt.tracks[:, :1]).max() < 1e-4


def test_arm_passing_in_front_is_an_occlusion(episode):
    model, qpos, _, renderer = episode
    frames = renderer.render(qpos)
    focal = focal_length(model, renderer.camera, SIZE)
    gt = ground_truth_tracks(frames, query_grid(SIZE, SIZE, 16), focal)
    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) for b in range(model.nbody)]
    robot = [b for b, name in enumerate(names) if name.startswith(("robot0", "gripper0"))]
    hidden_then_seen = 0
    for n in np.flatnonzero(gt.query_valid & ~np.isin(gt.body, robot)):
        arm_in_front = np.zeros(len(qpos), bool)
        for t in range(len(qpos)):
            col, row = np.floor(gt.tracks[n, t]).astype(int)
            if not (1 <= col < SIZE - 1 and 1 <= row < SIZE - 1):
                continue
            window = np.s_[t, row - 1 : row + 2, col - 1 : col + 2]
            arm_in_front[t] = np.isin(frames.body[window], robot).all() and (
                frames.depth[window].max() < 0.99 * gt.point_depth[n, t]
            )
        assert not gt.visible[n, arm_in_front].any(), f"point {n} seen through the arm"
        if arm_in_front.any():
            hidden_then_seen += gt.visible[n, np.flatnonzero(arm_in_front)[-1] + 1 :].any()
    assert hidden_then_seen > 0  # the arm passed in front of some points and moved on


def test_unknown_camera_is_named():
    model = mujoco.MjModel.from_xml_string(
        "<mujoco><worldbody><camera name='a'/></worldbody></mujoco>"
    )
    with pytest.raises(GroundTruthError, match="camera 'nope' is not in the model"):
        SceneRenderer(model, "nope", 16, 16)
