"""Following a video by steering to end-effector poses (``pipelines.label.follow``): the
steering law against hand-computed actions, and in simulation, steering to the recorded poses
opens the door (the bound a pose IDM's following is judged against)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from demoforge.evaluators.rollout import run_episode
from demoforge.evaluators.sim_env import make_door_env
from demoforge.labelers.idm import TrainSettings, load_idm
from demoforge.labelers.idm.pose import moved_pose
from demoforge.pipelines.idm import IDMTrainConfig, train_on_dataset
from demoforge.pipelines.label import (
    LabelConfig,
    ScoreConfig,
    _follow_env_config,
    label,
    make_action_free,
    score_labels,
)
from demoforge.pipelines.label.follow import (
    STEER_GAIN,
    FollowPolicy,
    follow_jobs,
    live_pose,
    steer_action,
    steer_episode,
    steer_jobs,
)
from demoforge.pipelines.label.score import _sim_env_config
from demoforge.pipelines.machinery.dataset_io import open_dataset

SCALE = np.array([0.05, 0.05, 0.05, 0.5, 0.5, 0.5])  # robosuite's OSC_POSE output_max


def _pose(position, rotation: Rotation) -> np.ndarray:
    return np.concatenate([position, rotation.as_quat()])


def test_steering_asks_for_gain_times_the_way_to_the_target():
    live = _pose([0.1, 0.2, 0.9], Rotation.from_euler("x", 180, degrees=True))
    turn = Rotation.from_euler("z", 0.05)
    target = _pose([0.11, 0.2, 0.895], turn * Rotation.from_quat(live[3:]))
    action = steer_action(target, live, SCALE, np.eye(3), 2.0)
    np.testing.assert_allclose(action, [0.4, 0, -0.2, 0, 0, 0.2], atol=1e-9)
    far = _pose([0.5, 0.2, 0.9], Rotation.from_quat(live[3:]))
    assert steer_action(far, live, SCALE, np.eye(3), 2.0)[0] == 1.0  # clipped


def test_steering_is_expressed_in_the_controllers_frame():
    live = _pose([0.0, 0.0, 1.0], Rotation.identity())
    target = _pose([0.01, 0.0, 1.0], Rotation.from_euler("x", 0.1))
    base = Rotation.from_euler("z", 90, degrees=True).as_matrix()  # base x = world y
    action = steer_action(target, live, SCALE, base, 1.0)
    np.testing.assert_allclose(action, [0, -0.2, 0, 0, -0.2, 0], atol=1e-9)


@pytest.mark.parametrize("episode", [0, 1])
def test_steering_to_the_recorded_poses_opens_the_door(door_dataset, episode):
    """With the recorded poses and gripper commands, the steering law alone reproduces the
    demonstration: what a perfect pose reading of the video would do."""
    view = open_dataset(door_dataset)
    gt = {episode: view.column(episode, "action")}
    ((env_cfg, poses, actions, xml, state),) = steer_jobs(
        view, [episode], gt, _sim_env_config(view)
    )
    result = steer_episode((env_cfg, poses, actions, xml, state))
    assert result["success"]
    lag = np.linalg.norm(result["eef"] - poses[: len(result["eef"]), :3], axis=1)
    assert np.median(lag) < 0.03  # seen: about 1 cm behind the recording
    assert STEER_GAIN > 1  # OSC covers a fraction of its goal per step: gain 1 lags


def test_a_motion_idm_follows_by_steering_and_is_scored_beside_its_bound(door_dataset, tmp_path):
    """``label score --follow`` with a motion IDM: each step's action is the steering law
    applied to the motion it reads (arm within [-1, 1], its own gripper command), and the
    summary carries the recorded-pose steering bound beside it."""

    idm = tmp_path / "idm"
    settings = TrainSettings(steps=40, batch=16, warmup_steps=5, val_every=40, device="cpu")
    train_on_dataset(
        IDMTrainConfig(
            door_dataset, idm, image_size=16, channels=8, motion_span=4, pooling="keypoints",
            val_episodes=[2], settings=settings,
        )
    )  # fmt: skip
    loaded = load_idm(idm)
    assert loaded.cfg.motion_span == 4 and "gap_4" in loaded.metrics["ensemble"]["motion"]
    action_free = make_action_free(door_dataset, tmp_path / "af")
    labeled = tmp_path / "labeled"
    label(LabelConfig(source=action_free, out=labeled, idm=idm))

    view = open_dataset(labeled)
    env_cfg = _follow_env_config(view, _sim_env_config(view), idm)
    ((_, _, camera, video, xml, state),) = follow_jobs(view, [0], idm, env_cfg)
    steps = []

    class Recording(FollowPolicy):
        def act(self, observation):
            action = super().act(observation)
            steps.append((live_pose(observation), action))
            return action

    env = make_door_env(env_cfg)
    run_episode(env, env_cfg, Recording(loaded, camera, video, xml, state), 0, 3, keep_images=False)
    env.close()
    assert len(steps) == 3
    for pose, action in steps:
        assert action.shape == (7,) and np.abs(action[:6]).max() <= 1.0
        assert action[6] in loaded.cfg.discrete_actions["gripper"]
        assert np.isfinite(moved_pose(pose, np.zeros(6))).all()

    summary = score_labels(
        ScoreConfig(labeled, action_free, tmp_path / "s", sim=True, episodes=[0], follow_idm=idm)
    )
    assert {"follow", "steer", "steer_over_true"} <= set(summary["sim"])
    assert summary["sim"]["steer"]["successes"] == summary["sim"]["true"]["successes"] == 1
