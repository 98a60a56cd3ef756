"""Executing a video with the inverse-dynamics model, as UniPi does (``label score --sim
--follow``): at every step the IDM sees the live simulator frame and a next frame of the video
and its output is executed, so label errors do not accumulate as they do when labels are
replayed open-loop (our actions are OSC deltas: open-loop replay integrates every error).

An IDM trained with motion targets (``idm train --motion-span``) reads how far the end effector
is from where the video shows it, and the arm is steered by that toward the video's pose: a
target relative to where the arm is now, so an error at one step is not carried into the next
(as with UniPi's joint targets). An action-only IDM's delta action is executed as it is.
Steering to the recorded poses themselves (``SteerToRecordedPoses``) is the bound of this:
what a perfect reading would do."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from demoforge.evaluators.sim_env import STATE_NAMES, arm_delta_frame, reset_to_state
from demoforge.pipelines.machinery.dataset_io import DatasetView

# Measured by steering to the true poses of 10 recorded episodes (wide placement): gain 1
# opened 4/10 (OSC moves about a quarter of the way to its goal per step, so the arm lags),
# gain 2 with the frame after next as target 10/10, gain 4 overshoots (8/10).
STEER_GAIN = 2.0
STEER_LOOKAHEAD = 2  # video frames ahead of the live step


def steer_action(
    target: np.ndarray, live: np.ndarray, scale: np.ndarray, base: np.ndarray, gain: float
) -> np.ndarray:
    """The OSC delta arm action (6,) in [-1, 1] that asks for ``gain`` times the motion from
    ``live`` to ``target``.

    target, live: (7,) end-effector poses in the world frame (position m, quaternion x y z w);
    scale: (6,) m and rad per unit action; base: (3, 3) controller frame -> world rotation.
    Returns position then axis-angle rotation, both in the controller's frame.
    """
    position = base.T @ (target[:3] - live[:3])
    turn = Rotation.from_quat(target[3:7]) * Rotation.from_quat(live[3:7]).inv()
    rotation = base.T @ turn.as_rotvec()
    return np.clip(gain * np.concatenate([position, rotation]) / scale, -1.0, 1.0)


def live_pose(observation: dict) -> np.ndarray:
    """The live end-effector pose (7,) float64 (``POSE_NAMES``) of an observation's 16-d
    ``observation.state`` (``STATE_NAMES`` order)."""
    from demoforge.labelers.idm.model import POSE_NAMES

    state = np.asarray(observation["observation.state"], dtype=np.float64)
    return state[[STATE_NAMES.index(n) for n in POSE_NAMES]]


class _FromSavedState:
    """Moves the env to an episode's saved model and first state at reset, counts steps
    and reads the arm controller's scale and frame there."""

    needs_sim = True

    def __init__(self, model_xml: str, state: np.ndarray):
        self.model_xml, self.state = model_xml, state
        self._t = 0
        self._frame: tuple[np.ndarray, np.ndarray] | None = None

    def reset(self, env) -> dict:
        self._t = 0
        obs = reset_to_state(env, self.model_xml, self.state)
        self._frame = arm_delta_frame(env)
        return obs

    def _steer(self, target: np.ndarray, observation: dict, action: np.ndarray) -> np.ndarray:
        """``action`` with its 6 arm dimensions steering toward ``target`` (7,)."""
        action = np.array(action, dtype=np.float64)
        action[:6] = steer_action(target, live_pose(observation), *self._frame, STEER_GAIN)
        return action


class FollowPolicy(_FromSavedState):
    """At step t executes the IDM's output for (live frame, video frame t+k), k its frame
    gap; a motion IDM instead steers by the motion it reads from the live frame to video frame
    t + ``STEER_LOOKAHEAD`` (held at the last frame), with its own gripper command. ``video``:
    (T, H, W, 3) uint8 frames of the episode's camera."""

    def __init__(self, loaded, camera: str, video: np.ndarray, model_xml: str, state: np.ndarray):
        super().__init__(model_xml, state)
        self.loaded, self.camera, self.video = loaded, camera, video
        self.name = "idm-follow"

    def act(self, observation: dict) -> np.ndarray:
        t, self._t = self._t, self._t + 1
        live = observation[f"observation.images.{self.camera}"][None]
        if self.loaded.cfg.motion_dim:
            from demoforge.labelers.idm.infer import predict_motion
            from demoforge.labelers.idm.pose import moved_pose

            target = self.video[min(t + STEER_LOOKAHEAD, len(self.video) - 1)][None]
            motion, actions = predict_motion(self.loaded.models, self.loaded.cfg, live, target)
            pose = moved_pose(live_pose(observation), motion[0])
            return self._steer(pose, observation, actions[0])
        from demoforge.labelers.idm import label_video

        k = self.loaded.cfg.frame_gap
        if t + k >= len(self.video):
            return np.zeros(len(self.loaded.cfg.action_names))
        frames = np.concatenate([live, self.video[t + 1 : t + k + 1]])
        mean, _ = label_video(self.loaded.models, self.loaded.cfg, frames)
        return mean[0].astype(np.float64)


class SteerToRecordedPoses(_FromSavedState):
    """The bound of pose following: steers to the recorded pose of frame t +
    ``STEER_LOOKAHEAD`` (held at the last frame) with the recorded gripper command of frame t.
    poses: (T, 7) ``POSE_NAMES``; actions: (T, A) the episode's true actions."""

    def __init__(self, poses: np.ndarray, actions: np.ndarray, model_xml: str, state: np.ndarray):
        super().__init__(model_xml, state)
        self.poses, self.actions = poses, actions
        self.name = "steer-recorded-poses"

    def act(self, observation: dict) -> np.ndarray:
        t, self._t = self._t, self._t + 1
        target = self.poses[min(t + STEER_LOOKAHEAD, len(self.poses) - 1)]
        return self._steer(target, observation, self.actions[min(t, len(self.actions) - 1)])


def follow_episode(args: tuple) -> dict:
    """Worker: follow one episode's video from its saved initial state (see
    ``pipelines.label.execute_for``). ``args``: (env config, IDM folder, camera, video frames,
    model XML, initial state)."""
    from demoforge.labelers.idm import load_idm
    from demoforge.pipelines.label import execute_for

    env_cfg, idm, camera, video, model_xml, state = args
    policy = FollowPolicy(load_idm(Path(idm)), camera, video, model_xml, state)
    return execute_for(env_cfg, policy, len(video))


def steer_episode(args: tuple) -> dict:
    """Worker: steer one episode to its recorded poses (``SteerToRecordedPoses``).
    ``args``: (env config, poses, true actions, model XML, initial state)."""
    from demoforge.pipelines.label import execute_for

    env_cfg, poses, actions, model_xml, state = args
    return execute_for(env_cfg, SteerToRecordedPoses(poses, actions, model_xml, state), len(poses))


def steer_jobs(view: DatasetView, episodes: list[int], gt: dict, env_cfg) -> list[tuple] | None:
    """One ``steer_episode`` job per episode, or None when the dataset records no
    end-effector poses (``POSE_NAMES`` in ``observation.state``). ``gt``: episode -> (T, A)
    true actions."""
    from demoforge.extractors.scene import read_model_xml
    from demoforge.labelers.idm.model import POSE_NAMES

    names = view.names("observation.state") if "observation.state" in view.features else []
    if not set(POSE_NAMES) <= set(names):
        return None
    columns = [names.index(n) for n in POSE_NAMES]
    jobs = []
    for e in episodes:
        extras = view.extras(e)
        poses = view.column(e, "observation.state")[:, columns].astype(np.float64)
        xml = read_model_xml(extras.model_path)
        jobs.append((env_cfg, poses, np.asarray(gt[e], dtype=np.float64), xml, extras.states[0]))
    return jobs


def follow_jobs(view: DatasetView, episodes: list[int], idm: Path, env_cfg) -> list[tuple]:
    """One ``follow_episode`` job per episode: its video at the dataset's resolution."""
    from demoforge.extractors.scene import read_model_xml
    from demoforge.labelers.idm import load_idm
    from demoforge.pipelines.machinery.dataset_io import read_video_frames

    camera = load_idm(Path(idm)).cfg.camera
    jobs = []
    for e in episodes:
        path, start, stop = view.episode(e).videos[f"observation.images.{camera}"]
        extras = view.extras(e)
        video = read_video_frames(path, start, stop, episode=e)
        jobs.append(
            (env_cfg, str(idm), camera, video, read_model_xml(extras.model_path), extras.states[0])
        )
    return jobs
