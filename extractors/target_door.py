"""Which door an episode is about: the one it opens most, else the one the gripper grasps.

"The handle nearest the end effector at frame 0" picks the wrong door of a two-door cabinet
whenever the arm starts nearer the door it does not open, so the default rule, per episode:

1. ``ep_meta["fixture_refs"]["fxtr"]`` (RoboCasa) restricts the candidates to that fixture's
   doors when any door's joint name starts with it;
2. among the candidates, the door whose openness changes most over the episode (max - min),
   when that change reaches ``MOVING_OPENNESS``;
3. else the handle nearest the end effector at the frame where the gripper first closes;
4. else (the gripper never closes) the handle nearest the end effector at frame 0.

``--target-door`` overrides it: a door joint name, ``opened`` (rules 2-4 over all doors,
ignoring the fixture reference) or ``nearest`` (rules 3-4 over all doors).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from demoforge.extractors.doors import DiscoveryError, Door, is_ancestor

TARGET_OPENED = "opened"
TARGET_NEAREST = "nearest"
MOVING_OPENNESS = 0.02  # fraction of the hinge range; below it a door counts as not moved
GRASP_CLOSING_M = 0.01  # finger spread drop (below its running max) that counts as closing

RULE_OVERRIDE = "--target-door"
RULE_FIXTURE = "fixture_refs.fxtr"
RULE_ONLY = "the only door"
RULE_OPENED = "opened most"
RULE_GRASP = "nearest handle when the gripper first closes"
RULE_FRAME0 = "nearest handle at frame 0"


@dataclass(frozen=True)
class TargetChoice:
    """The target door (index into ``doors``) and the rule that chose it (a short categorical
    string, countable over episodes)."""

    index: int
    rule: str


def finger_bodies(model: mujoco.MjModel, eef_body: int | None = None) -> list[int]:
    """Bodies moved by joints named with ``finger`` (robosuite's grippers), in joint order;
    with ``eef_body``, only those of its gripper (descendants of the eef body's parent), so
    that a second arm's fingers do not count."""
    mount = int(model.body_parentid[eef_body]) if eef_body is not None else 0
    bodies: list[int] = []
    for j in range(model.njnt):
        name = (mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) or "").lower()
        body = int(model.jnt_bodyid[j])
        if "finger" in name and body not in bodies and is_ancestor(model, mount, body):
            bodies.append(body)
    return bodies


def first_grasp_frame(finger_pos: np.ndarray) -> int | None:
    """First frame at which the gripper closes, or None when it never does.

    finger_pos: (T, F, 3) world positions (m) of the finger bodies. The spread of the fingers
    (largest distance between two of them, (T,) m) closes when it falls ``GRASP_CLOSING_M``
    below its running maximum. Fewer than two fingers: None.
    """
    if finger_pos.ndim != 3 or finger_pos.shape[1] < 2 or len(finger_pos) == 0:
        return None
    pairwise = finger_pos[:, :, None, :] - finger_pos[:, None, :, :]
    spread = np.linalg.norm(pairwise, axis=-1).max(axis=(1, 2))
    closing = np.maximum.accumulate(spread) - spread >= GRASP_CLOSING_M
    return int(np.argmax(closing)) if closing.any() else None


def _named_door(doors: list[Door], name: str) -> int:
    for i, door in enumerate(doors):
        if door.joint_name == name:
            return i
    raise DiscoveryError(
        f"--target-door {name!r} names no door; the doors are: "
        + ", ".join(d.joint_name for d in doors)
        + f" (or {TARGET_OPENED!r}, {TARGET_NEAREST!r})"
    )


def _nearest(candidates: list[int], handle_pos: np.ndarray, eef_pos: np.ndarray, frame: int) -> int:
    dist = np.linalg.norm(handle_pos[frame, candidates] - eef_pos[frame][None, :], axis=1)
    return candidates[int(np.argmin(dist))]


def choose_target_door(
    doors: list[Door],
    openness_all: np.ndarray,
    handle_pos: np.ndarray,
    eef_pos: np.ndarray,
    grasp_frame: int | None = None,
    fixture: str | None = None,
    request: str | None = None,
) -> TargetChoice:
    """The episode's target door by the rule in this module's docstring.

    openness_all: (T, D) openness in [0, 1] of every door (``doors`` order) per frame.
    handle_pos: (T, D, 3) world metres of every door's handle per frame.
    eef_pos: (T, 3) world metres of the end effector per frame.
    grasp_frame: the frame where the gripper first closes (``first_grasp_frame``), or None.
    fixture: RoboCasa's ``ep_meta["fixture_refs"]["fxtr"]``, ignored when ``request`` is set.
    request: ``--target-door``: a door joint name, ``"opened"``, ``"nearest"`` or None.
    Raises ``DiscoveryError`` when ``request`` names no door.
    """
    if request not in (None, TARGET_OPENED, TARGET_NEAREST):
        return TargetChoice(_named_door(doors, request), f"{RULE_OVERRIDE} {request}")
    candidates, prefix = list(range(len(doors))), ""
    if request is None and fixture:
        named = [i for i, d in enumerate(doors) if d.joint_name.startswith(fixture)]
        if named:
            candidates, prefix = named, f"{RULE_FIXTURE} = {fixture!r}"
    if len(candidates) == 1:
        return TargetChoice(candidates[0], prefix or RULE_ONLY)
    prefix = prefix + ", " if prefix else ""
    if request != TARGET_NEAREST:
        change = np.ptp(openness_all[:, candidates], axis=0)
        if change.max() >= MOVING_OPENNESS:
            return TargetChoice(candidates[int(np.argmax(change))], prefix + RULE_OPENED)
    if grasp_frame is not None:
        index = _nearest(candidates, handle_pos, eef_pos, grasp_frame)
        return TargetChoice(index, prefix + RULE_GRASP)
    return TargetChoice(_nearest(candidates, handle_pos, eef_pos, 0), prefix + RULE_FRAME0)
