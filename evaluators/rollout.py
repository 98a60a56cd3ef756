"""Running one policy episode in the Door env and recording everything a dataset needs."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from evaluators.observations import ObservationBuilder, ObservationSpec
from evaluators.sim_env import (
    DoorEnvConfig,
    door_placement,
    flat_state,
    reset_door_env,
)
from extractors.doors import discover_doors
from extractors.handle_features import door_openness

SUCCESS_OPENNESS = 0.9  # fraction of the hinge range, on top of robosuite's own success


class Policy(Protocol):
    name: str

    def reset(self, env) -> dict | None: ...

    def act(self, observation: dict) -> np.ndarray: ...


@dataclass
class Rollout:
    """One recorded episode of T frames.

    states: (T+1, 1+nq+nv) flattened MjSimState before each action, plus the final state.
    proprio: (T, 16) float32 ``observation.state``; actions: (T, 7) float32.
    images: ``{camera: (T, H, W, 3) uint8}``; rewards, openness: (T,) after each step;
    env_success: (T,) bool, robosuite's own success after each step; success_flags: (T,) the
    run's success criterion after each step.
    """

    seed: int
    states: np.ndarray
    proprio: np.ndarray
    actions: np.ndarray
    images: dict[str, np.ndarray]
    rewards: np.ndarray
    openness: np.ndarray
    env_success: np.ndarray
    success_flags: np.ndarray
    model_xml: str
    placement: dict
    wall_time_s: float
    meta: dict = field(default_factory=dict)

    @property
    def steps(self) -> int:
        return len(self.actions)

    @property
    def success(self) -> bool:
        """The success criterion holds at the last frame."""
        return bool(self.success_flags[-1])


def default_success(env, openness: np.ndarray) -> bool:
    """robosuite's success and the first door open to at least ``SUCCESS_OPENNESS``."""
    return bool(env._check_success() and openness[0] >= SUCCESS_OPENNESS)


def run_episode(
    env,
    cfg: DoorEnvConfig,
    policy: Policy,
    seed: int,
    max_steps: int,
    settle_steps: int = 10,
    success: Callable[[object, np.ndarray], bool] = default_success,
    spec: ObservationSpec | None = None,
    keep_images: bool = True,
) -> Rollout:
    """Reset with ``seed``, run ``policy`` until ``success`` has held for ``settle_steps``
    frames or ``max_steps`` frames have been taken, and record it all.

    The policy sees observations built by ``spec`` (default: the 16-d state and ``cfg``'s
    cameras); its ``reset(env)`` may move the env to another initial state and return the
    new robosuite observation.
    """
    start = time.perf_counter()
    obs = reset_door_env(env, seed)
    obs = policy.reset(env) or obs
    build = ObservationBuilder(
        spec or ObservationSpec(cameras=cfg.cameras, image_size=cfg.image_size)
    )
    build.reset(env)
    model = env.sim.model._model
    doors = discover_doors(model)
    target = build.door_index(doors)
    states, proprio, actions, rewards, openness, env_success, flags = [], [], [], [], [], [], []
    images: dict[str, list] = {cam: [] for cam in cfg.cameras} if keep_images else {}
    model_xml = env.sim.model.get_xml()
    placement = door_placement(env)
    settled = 0
    for _ in range(max_steps):
        observation = build(env, obs)
        states.append(flat_state(env))
        proprio.append(build.last_proprio)
        for cam in images:
            images[cam].append(np.ascontiguousarray(obs[f"{cam}_image"][::-1]))
        action = np.asarray(policy.act(observation), dtype=np.float64)
        obs, reward, _, _ = env.step(action)
        actions.append(action.astype(np.float32))
        rewards.append(float(reward))
        door_open = np.array([float(door_openness(env.sim.data.qpos, d)) for d in doors])
        openness.append(door_open[target])
        env_success.append(bool(env._check_success()))
        flags.append(success(env, door_open))
        settled = settled + 1 if flags[-1] else 0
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
        success_flags=np.asarray(flags),
        model_xml=model_xml,
        placement=placement,
        wall_time_s=time.perf_counter() - start,
    )
