"""Running one policy episode in the Door env and recording everything a dataset needs."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from evaluators.sim_env import (
    DoorEnvConfig,
    camera_frames,
    door_placement,
    flat_state,
    proprio_state,
    reset_door_env,
)
from extractors.doors import discover_doors
from extractors.handle_features import door_openness

SUCCESS_OPENNESS = 0.9  # fraction of the hinge range, on top of robosuite's own success


class Policy(Protocol):
    name: str

    def reset(self, env) -> None: ...

    def act(self, observation: dict) -> np.ndarray: ...


@dataclass
class Rollout:
    """One recorded episode of T frames.

    states: (T+1, 1+nq+nv) flattened MjSimState before each action, plus the final state.
    proprio: (T, 16) float32 ``observation.state``; actions: (T, 7) float32.
    images: ``{camera: (T, H, W, 3) uint8}``; rewards, openness: (T,) after each step;
    env_success: (T,) bool, robosuite's own success after each step.
    """

    seed: int
    states: np.ndarray
    proprio: np.ndarray
    actions: np.ndarray
    images: dict[str, np.ndarray]
    rewards: np.ndarray
    openness: np.ndarray
    env_success: np.ndarray
    model_xml: str
    placement: dict
    wall_time_s: float
    meta: dict = field(default_factory=dict)

    @property
    def steps(self) -> int:
        return len(self.actions)

    @property
    def success(self) -> bool:
        """robosuite's success and openness >= ``SUCCESS_OPENNESS`` at the last frame."""
        return bool(self.env_success[-1] and self.openness[-1] >= SUCCESS_OPENNESS)


def observation_dict(env, obs: dict, cfg: DoorEnvConfig) -> dict:
    """The LeRobot-style observation of one step: state and camera images."""
    out = {"observation.state": proprio_state(env)}
    for cam, image in camera_frames(obs, cfg.cameras).items():
        out[f"observation.images.{cam}"] = image
    return out


def run_episode(
    env, cfg: DoorEnvConfig, policy: Policy, seed: int, max_steps: int, settle_steps: int = 10
) -> Rollout:
    """Reset with ``seed``, run ``policy`` until the door has been open (success) for
    ``settle_steps`` frames or ``max_steps`` frames have been taken, and record it all."""
    start = time.perf_counter()
    obs = reset_door_env(env, seed)
    policy.reset(env)
    door = discover_doors(env.sim.model._model)[0]
    states, proprio, actions, rewards, openness, env_success = [], [], [], [], [], []
    images: dict[str, list] = {cam: [] for cam in cfg.cameras}
    model_xml = env.sim.model.get_xml()
    placement = door_placement(env)
    settled = 0
    for _ in range(max_steps):
        observation = observation_dict(env, obs, cfg)
        states.append(flat_state(env))
        proprio.append(observation["observation.state"])
        for cam in cfg.cameras:
            images[cam].append(observation[f"observation.images.{cam}"])
        action = np.asarray(policy.act(observation), dtype=np.float64)
        obs, reward, _, _ = env.step(action)
        actions.append(action.astype(np.float32))
        rewards.append(float(reward))
        openness.append(float(door_openness(env.sim.data.qpos, door)))
        env_success.append(bool(env._check_success()))
        settled = settled + 1 if env_success[-1] and openness[-1] >= SUCCESS_OPENNESS else 0
        if settled >= settle_steps:
            break
    states.append(flat_state(env))
    return Rollout(
        seed=seed,
        states=np.stack(states),
        proprio=np.stack(proprio),
        actions=np.stack(actions),
        images={cam: np.stack(v) for cam, v in images.items()},
        rewards=np.asarray(rewards, dtype=np.float32),
        openness=np.asarray(openness),
        env_success=np.asarray(env_success),
        model_xml=model_xml,
        placement=placement,
        wall_time_s=time.perf_counter() - start,
    )
