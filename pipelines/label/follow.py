"""Executing a video with the inverse-dynamics model, as UniPi does (``label score --sim
--follow``): at every step the IDM sees the live simulator frame and the video's next frame
and its action is executed, so label errors do not accumulate as they do when labels are
replayed open-loop (our actions are OSC deltas: open-loop replay integrates every error)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from demoforge.evaluators.sim_env import reset_to_state
from demoforge.pipelines.machinery.dataset_io import DatasetView


class FollowPolicy:
    """Moves the env to an episode's saved model and first state at reset; then at step t
    predicts the action from (live frame, video frames t+1..t+k) with the IDM (k its frame
    gap). ``video``: (T, H, W, 3) uint8 frames of the episode's camera; zeros after the last
    frame."""

    needs_sim = True

    def __init__(self, loaded, camera: str, video: np.ndarray, model_xml: str, state: np.ndarray):
        self.loaded, self.camera, self.video = loaded, camera, video
        self.model_xml, self.state = model_xml, state
        self.name = "idm-follow"
        self._t = 0

    def reset(self, env) -> dict:
        self._t = 0
        return reset_to_state(env, self.model_xml, self.state)

    def act(self, observation: dict) -> np.ndarray:
        from demoforge.labelers.idm import label_video

        t, self._t = self._t, self._t + 1
        k = self.loaded.cfg.frame_gap
        if t + k >= len(self.video):
            return np.zeros(len(self.loaded.cfg.action_names))
        live = observation[f"observation.images.{self.camera}"][None]
        frames = np.concatenate([live, self.video[t + 1 : t + k + 1]])
        mean, _ = label_video(self.loaded.models, self.loaded.cfg, frames)
        return mean[0].astype(np.float64)


def follow_episode(args: tuple) -> dict:
    """Worker: follow one episode's video from its saved initial state (see
    ``pipelines.label.execute_for``). ``args``: (env config, IDM folder, camera, video frames,
    model XML, initial state)."""
    from demoforge.labelers.idm import load_idm
    from demoforge.pipelines.label import execute_for

    env_cfg, idm, camera, video, model_xml, state = args
    policy = FollowPolicy(load_idm(Path(idm)), camera, video, model_xml, state)
    return execute_for(env_cfg, policy, len(video))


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
