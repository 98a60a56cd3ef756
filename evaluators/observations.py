"""Live observations built exactly as in the dataset a policy was trained on: state names and
order, cameras, image size, and augmented handle features computed with the same extractor
code as ``augment``."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from demoforge.errors import DemoforgeError
from demoforge.evaluators.sim_env import (
    STATE_NAMES,
    camera_frames,
    env_target_door,
    mujoco_of,
    proprio_state,
)
from demoforge.extractors.doors import Door, Frame, discover_doors, find_eef, select_target_door
from demoforge.extractors.handle_features import HANDLE_FEATURE_NAMES, frame_pos, handle_features
from demoforge.extractors.state_layout import declared_names

IMAGE_PREFIX = "observation.images."
ENVIRONMENT_STATE = "observation.environment_state"  # LeRobot's slot for privileged object state
HANDLE_NAMES = [n for names in HANDLE_FEATURE_NAMES.values() for n in names]


class ObservationError(DemoforgeError, ValueError):
    """A policy or dataset asks for observations this env cannot provide."""


@dataclass(frozen=True)
class ObservationSpec:
    """What a policy sees. ``state_names``: ``observation.state`` in order; ``cameras`` and
    ``image_size``: rendered frames; ``handle_keys``: separate handle features to provide;
    ``environment_state``: names, in order, of ``observation.environment_state`` (empty:
    none), each a handle feature or state name."""

    state_names: tuple[str, ...] = tuple(STATE_NAMES)
    cameras: tuple[str, ...] = ("agentview",)
    image_size: int = 128
    handle_keys: tuple[str, ...] = ()
    fps: int = 20
    environment_state: tuple[str, ...] = ()

    @classmethod
    def from_features(cls, features: dict[str, dict], fps: int = 20) -> ObservationSpec:
        """The spec of a dataset's ``info.json`` features; errors name what the env lacks."""
        state = features.get("observation.state", {})
        names = tuple(declared_names(state) or STATE_NAMES)
        known = set(STATE_NAMES) | set(HANDLE_NAMES)
        unknown = [n for n in names if n not in known]
        env_names, env_problem = _environment_state_names(features.get(ENVIRONMENT_STATE))
        cameras, sizes, missing = [], set(), [env_problem] if env_problem else []
        for key, spec in features.items():
            if key == ENVIRONMENT_STATE:
                continue
            if key.startswith(IMAGE_PREFIX):
                cameras.append(key[len(IMAGE_PREFIX) :])
                sizes.add(int(spec["shape"][0]))
            elif (
                key.startswith("observation.")
                and key != "observation.state"
                and key not in HANDLE_FEATURE_NAMES
            ):
                if key != "observation.door_openness_all":
                    missing.append(key)
        if unknown or missing:
            raise ObservationError(
                "the Door env cannot provide "
                + ", ".join([f"observation.state names {unknown}"] * bool(unknown) + missing)
                + f"; it provides observation.state names from {STATE_NAMES + HANDLE_NAMES}, "
                + "observation.images.<camera> and "
                + ", ".join(HANDLE_FEATURE_NAMES)
            )
        if len(sizes) > 1:
            raise ObservationError(f"cameras of different sizes {sorted(sizes)} are not supported")
        handle_keys = tuple(k for k in features if k in HANDLE_FEATURE_NAMES)
        size = sizes.pop() if sizes else 128
        return cls(names, tuple(cameras), size, handle_keys, fps, env_names)

    @property
    def needs_handle(self) -> bool:
        return (
            bool(self.handle_keys)
            or bool(self.environment_state)
            or any(n in HANDLE_NAMES for n in self.state_names)
        )


def _environment_state_names(spec: dict | None) -> tuple[tuple[str, ...], str | None]:
    """Names of a declared ``observation.environment_state`` and a problem, if any.

    Without names (a LeRobot policy config has none), an 11-d vector is the handle features
    in ``HANDLE_FEATURE_NAMES`` order, as ``augment --as-environment-state`` writes them.
    """
    if spec is None:
        return (), None
    shape = tuple(spec.get("shape") or ())
    names = declared_names(spec)
    if not names:
        if shape == (len(HANDLE_NAMES),):
            return tuple(HANDLE_NAMES), None
        return (), (
            f"{ENVIRONMENT_STATE} of shape {list(shape)} without names (it provides the "
            f"{len(HANDLE_NAMES)} handle features {HANDLE_NAMES})"
        )
    unknown = [n for n in names if n not in HANDLE_NAMES and n not in STATE_NAMES]
    if unknown:
        return (), f"{ENVIRONMENT_STATE} names {unknown}"
    return tuple(names), None


class ObservationBuilder:
    """Builds ``spec``'s observation from a live env; the target door is fixed at reset: the
    env's own target (the cabinet draws one per episode), else the handle nearest the eef."""

    def __init__(self, spec: ObservationSpec):
        self.spec = spec
        self.door: Door | None = None
        self.eef: Frame | None = None
        self.last_proprio: np.ndarray | None = None

    def reset(self, env) -> None:
        model, data = mujoco_of(env)
        doors = discover_doors(model)
        self.eef = find_eef(model)
        target = env_target_door(env, doors)
        if target is None:
            handles = np.stack([frame_pos(data, d.handle).copy() for d in doors])
            target, _ = select_target_door(doors, handles, frame_pos(data, self.eef))
        self.door = doors[target]

    def door_index(self, doors: list[Door]) -> int:
        """Index of the target door in ``doors`` (as ``discover_doors`` lists them)."""
        return next(i for i, d in enumerate(doors) if d.joint_id == self.door.joint_id)

    def __call__(self, env, obs: dict) -> dict:
        proprio = proprio_state(env)  # refreshes kinematics for the features below
        self.last_proprio = proprio
        values = dict(zip(STATE_NAMES, proprio, strict=True))
        out: dict = {}
        if self.spec.needs_handle:
            features = handle_features(mujoco_of(env)[1], self.door, self.eef).astype(np.float32)
            values.update(zip(HANDLE_NAMES, features, strict=True))
            start = 0
            for key, names in HANDLE_FEATURE_NAMES.items():
                if key in self.spec.handle_keys:
                    out[key] = features[start : start + len(names)]
                start += len(names)
        out["observation.state"] = np.array(
            [values[n] for n in self.spec.state_names], dtype=np.float32
        )
        if self.spec.environment_state:
            out[ENVIRONMENT_STATE] = np.array(
                [values[n] for n in self.spec.environment_state], dtype=np.float32
            )
        for cam, image in camera_frames(obs, self.spec.cameras).items():
            out[f"{IMAGE_PREFIX}{cam}"] = image
        return out
