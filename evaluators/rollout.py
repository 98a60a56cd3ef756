"""Running one policy episode in the Door env and recording everything a dataset needs."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from demoforge.evaluators.criteria import (
    DEFAULT_CRITERION,
    DEFAULT_THRESHOLD,
    DoorStatus,
    all_criteria,
    get_criterion,
)
from demoforge.evaluators.observations import ObservationBuilder, ObservationSpec
from demoforge.evaluators.policies.base import Policy
from demoforge.evaluators.progress import first_close_near_handle, handle_distance, handle_geoms
from demoforge.evaluators.sim_env import (
    DoorEnvConfig,
    door_placement,
    episode_meta,
    flat_state,
    mujoco_of,
    reset_door_env,
    robosuite_success,
)
from demoforge.extractors.doors import discover_doors
from demoforge.extractors.handle_features import door_openness

SUCCESS_OPENNESS = DEFAULT_THRESHOLD  # the task's success: target door >= 0.9 of its range


@dataclass
class Rollout:
    """One recorded episode of T frames.

    states: (T+1, 1+nq+nv) flattened MjSimState before each action, plus the final state.
    proprio: (T, 16) float32 ``observation.state``; actions: (T, 7) float32.
    images: ``{camera: (T, H, W, 3) uint8}``; rewards, openness: (T,) after each step, openness
    of the target door; openness_all: (T, D) every door's openness after each step;
    env_success: (T,) bool, robosuite's own success after each step; success_flags: (T,) the
    scored criterion after each step; handle_distance: (T,) m from the grip site to the
    target handle's geometry before each action; target_door: index into ``discover_doors``.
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
    openness_all: np.ndarray | None = None
    handle_distance: np.ndarray | None = None
    target_door: int = 0
    threshold: float = DEFAULT_THRESHOLD
    meta: dict = field(default_factory=dict)

    @property
    def steps(self) -> int:
        return len(self.actions)

    @property
    def success(self) -> bool:
        """The scored criterion holds at the last frame."""
        return bool(self.success_flags[-1])

    def final_criteria(self) -> dict[str, bool]:
        """Every criterion at the last frame, keyed ``success_<criterion>``."""
        status = DoorStatus(self.openness_all[-1], self.target_door, bool(self.env_success[-1]))
        return all_criteria(status, self.threshold)

    def progress(self) -> dict[str, float | int | None]:
        """Progress measures: closest approach to the handle geometry (m), first frame the
        gripper is commanded closed within 2 cm of it (None if never), max target openness."""
        return {
            "min_handle_distance_m": float(self.handle_distance.min()),
            "first_close_near_handle_frame": first_close_near_handle(
                self.handle_distance, self.actions[:, -1]
            ),
            "max_door_openness": float(self.openness.max()),
        }


class _Recorder:
    """Per-step lists of one episode, stacked into a ``Rollout`` at the end."""

    def __init__(self, cameras: tuple[str, ...]):
        self.states, self.proprio, self.actions, self.rewards = [], [], [], []
        self.openness, self.env_success, self.flags, self.distance = [], [], [], []
        self.images: dict[str, list] = {cam: [] for cam in cameras}

    def before_action(self, env, obs: dict, proprio: np.ndarray, distance: float) -> None:
        self.distance.append(distance)
        self.states.append(flat_state(env))
        self.proprio.append(proprio)
        for cam in self.images:
            self.images[cam].append(np.ascontiguousarray(obs[f"{cam}_image"][::-1]))

    def after_action(self, action, reward: float, status: DoorStatus, success: bool) -> None:
        self.actions.append(np.asarray(action, dtype=np.float32))
        self.rewards.append(float(reward))
        self.openness.append(status.openness)
        self.env_success.append(status.env_success)
        self.flags.append(success)

    def rollout(self, seed, target, model_xml, placement, threshold, start) -> Rollout:
        openness_all = np.stack(self.openness)
        return Rollout(
            seed=seed,
            states=np.stack(self.states),
            proprio=np.stack(self.proprio),
            actions=np.stack(self.actions),
            images={cam: np.stack(v) for cam, v in self.images.items()},
            rewards=np.asarray(self.rewards, dtype=np.float32),
            openness=openness_all[:, target],
            env_success=np.asarray(self.env_success),
            success_flags=np.asarray(self.flags),
            model_xml=model_xml,
            placement=placement,
            wall_time_s=time.perf_counter() - start,
            openness_all=openness_all,
            handle_distance=np.asarray(self.distance),
            target_door=target,
            threshold=threshold,
        )


def run_episode(
    env,
    cfg: DoorEnvConfig,
    policy: Policy,
    seed: int,
    max_steps: int,
    settle_steps: int = 10,
    success: str = DEFAULT_CRITERION,
    threshold: float = DEFAULT_THRESHOLD,
    spec: ObservationSpec | None = None,
    keep_images: bool = True,
) -> Rollout:
    """Reset with ``seed``, run ``policy`` until the ``success`` criterion (a ``CRITERIA``
    name, at ``threshold``) has held for ``settle_steps`` frames or ``max_steps`` frames have
    been taken, and record it all. Only the scored criterion ends an episode early.

    The policy sees observations built by ``spec`` (default: the 16-d state and ``cfg``'s
    cameras); its ``reset(env)`` may move the env to another initial state and return the
    new robosuite observation.
    """
    start = time.perf_counter()
    criterion = get_criterion(success)
    obs = reset_door_env(env, seed)
    obs = policy.reset(env) or obs
    build = ObservationBuilder(
        spec or ObservationSpec(cameras=cfg.cameras, image_size=cfg.image_size)
    )
    build.reset(env)
    model, data = mujoco_of(env)
    doors = discover_doors(model)
    target = build.door_index(doors)
    geoms = handle_geoms(model, doors[target])
    rec = _Recorder(cfg.cameras if keep_images else ())
    model_xml, placement = env.sim.model.get_xml(), door_placement(env)
    settled = 0
    for _ in range(max_steps):
        observation = build(env, obs)  # runs kinematics: the distance below is current
        rec.before_action(
            env, obs, build.last_proprio, handle_distance(model, data, geoms, build.eef)
        )
        action = np.asarray(policy.act(observation), dtype=np.float64)
        obs, reward, _, _ = env.step(action)
        openness = np.array([float(door_openness(data.qpos, d)) for d in doors])
        status = DoorStatus(openness, target, robosuite_success(env))
        rec.after_action(action, reward, status, criterion(status, threshold))
        settled = settled + 1 if rec.flags[-1] else 0
        if settled >= settle_steps:
            break
    rec.states.append(flat_state(env))
    rollout = rec.rollout(seed, target, model_xml, placement, threshold, start)
    rollout.meta = episode_meta(env)
    return rollout
