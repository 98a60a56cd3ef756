"""The one robosuite wrapper: its renderer keeps its own GL context."""

from __future__ import annotations

import gc

import numpy as np

from demoforge.evaluators.policies.expert import DoorExpert
from demoforge.evaluators.rollout import run_episode
from demoforge.evaluators.sim_env import DoorEnvConfig, make_door_env

CAMERA_ENV = DoorEnvConfig(cameras=("agentview",), image_size=32)


class _ExpertThatDisturbsGL(DoorExpert):
    """The scripted expert, plus something that frees other GL contexts at step ``at``:
    a garbage collection (robosuite's hard resets leave old render contexts to it) or
    another env closed."""

    def __init__(self, at: int, disturb) -> None:
        super().__init__()
        self.at, self.disturb, self.steps = at, disturb, 0

    def act(self, observation):
        self.steps += 1
        if self.steps == self.at:
            self.disturb()
        return super().act(observation)


def test_frames_survive_other_gl_contexts_being_freed_mid_episode():
    """Without the fix the frames after the disturbance are uninitialised memory (errors of
    ~100 levels); with it they equal an undisturbed episode's frames exactly."""
    env = make_door_env(CAMERA_ENV)
    clean = run_episode(env, CAMERA_ENV, DoorExpert(), 2, 16).images["agentview"]

    def close_another_env() -> None:
        other = make_door_env(CAMERA_ENV)
        other.reset()
        other.close()

    for disturb in (gc.collect, close_another_env):
        policy = _ExpertThatDisturbsGL(at=6, disturb=disturb)
        frames = run_episode(env, CAMERA_ENV, policy, 2, 16).images["agentview"]
        assert policy.steps > 6 and frames.shape == clean.shape
        assert frames[8:].std() > 10  # a rendered scene, not a blank buffer
        np.testing.assert_array_equal(frames, clean, err_msg=disturb.__name__)
    env.close()
