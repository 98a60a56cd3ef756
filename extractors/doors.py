"""Door and handle discovery in a MuJoCo model.

A *door* is a hinge joint whose name contains ``door`` or ``hinge`` (and not ``latch``,
``handle``, ``knob`` or ``lock``, which name handle mechanisms); its *handle* is a site,
body or geom whose name contains ``handle`` and whose body descends from the door's body in
the kinematic tree (the nearest door wins when doors are nested). Works unchanged for
robosuite's Door (``Door_hinge`` / site ``Door_handle``), RoboCasa's HingeCabinet
(``{fxtr}_leftdoorhinge`` / ``{fxtr}_rightdoorhinge``), SingleCabinet (``{fxtr}_doorhinge``)
and generic models.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

EEF_CANDIDATES = ("gripper0_right_grip_site", "gripper0_right_eef", "gripper0_eef", "eef")
_HANDLE_KIND_PREFERENCE = ("site", "body", "geom")
# joints named like doors that belong to the handle mechanism (robosuite's "Door_latch_joint")
_NOT_DOOR_WORDS = ("latch", "handle", "knob", "lock")
_OBJ = {
    "site": mujoco.mjtObj.mjOBJ_SITE,
    "body": mujoco.mjtObj.mjOBJ_BODY,
    "geom": mujoco.mjtObj.mjOBJ_GEOM,
    "joint": mujoco.mjtObj.mjOBJ_JOINT,
}


class DiscoveryError(ValueError):
    """A door, handle or end effector could not be found, or an override names nothing."""


@dataclass(frozen=True)
class Frame:
    """A named site, body or geom whose world position and orientation we read per frame."""

    kind: str  # "site" | "body" | "geom"
    id: int
    name: str


@dataclass(frozen=True)
class Door:
    """A hinged door: its joint, the body it moves, and the handle that sits on it."""

    joint_name: str
    joint_id: int
    qpos_adr: int
    range_lo: float
    range_hi: float
    body_id: int
    handle: Frame

    @property
    def opens_negative(self) -> bool:
        """True when opening decreases the joint angle (range below zero, RoboCasa left doors)."""
        return self.range_lo < 0


def names(model: mujoco.MjModel, kind: str) -> list[str]:
    """All non-empty names of one object kind (``site``, ``body``, ``geom``, ``joint``)."""
    count = {"site": model.nsite, "body": model.nbody, "geom": model.ngeom, "joint": model.njnt}
    out = []
    for i in range(count[kind]):
        name = mujoco.mj_id2name(model, _OBJ[kind], i)
        if name:
            out.append(name)
    return out


def frame_body(model: mujoco.MjModel, frame: Frame) -> int:
    """The body a frame moves with."""
    if frame.kind == "body":
        return frame.id
    if frame.kind == "site":
        return int(model.site_bodyid[frame.id])
    return int(model.geom_bodyid[frame.id])


def find_frame(
    model: mujoco.MjModel, name: str, kinds: tuple[str, ...] = ("site", "body", "geom")
) -> Frame:
    """Look a frame up by exact name, trying ``kinds`` in order; the error lists what exists."""
    for kind in kinds:
        idx = mujoco.mj_name2id(model, _OBJ[kind], name)
        if idx >= 0:
            return Frame(kind, idx, name)
    existing = sorted({n for k in kinds for n in names(model, k)})
    raise DiscoveryError(
        f"no site, body or geom named {name!r}; the model has: {', '.join(existing)}"
    )


def find_eef(model: mujoco.MjModel, override: str | None = None) -> Frame:
    """The end-effector frame: ``override`` when given, else the first of ``EEF_CANDIDATES``."""
    if override:
        return find_frame(model, override)
    for name in EEF_CANDIDATES:
        for kind in ("site", "body"):
            idx = mujoco.mj_name2id(model, _OBJ[kind], name)
            if idx >= 0:
                return Frame(kind, idx, name)
    raise DiscoveryError(
        f"no end effector found (tried {', '.join(EEF_CANDIDATES)}); pass --eef with one of: "
        + ", ".join(names(model, "site") + names(model, "body"))
    )


def is_ancestor(model: mujoco.MjModel, ancestor: int, body: int) -> bool:
    """True when ``body`` is ``ancestor`` or descends from it (every body descends from 0)."""
    while body > 0:
        if body == ancestor:
            return True
        body = int(model.body_parentid[body])
    return ancestor == 0


def _depth(model: mujoco.MjModel, body: int) -> int:
    depth = 0
    while body > 0:
        body = int(model.body_parentid[body])
        depth += 1
    return depth


def _door_joints(model: mujoco.MjModel, override: str | None) -> list[int]:
    if override:
        idx = mujoco.mj_name2id(model, _OBJ["joint"], override)
        if idx < 0:
            raise DiscoveryError(
                f"no joint named {override!r}; the model has: {', '.join(names(model, 'joint'))}"
            )
        return [idx]
    found = []
    for j in range(model.njnt):
        name = (mujoco.mj_id2name(model, _OBJ["joint"], j) or "").lower()
        is_hinge = model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE
        if (
            is_hinge
            and ("door" in name or "hinge" in name)
            and not any(w in name for w in _NOT_DOOR_WORDS)
        ):
            found.append(j)
    return found


def _handle_frames(model: mujoco.MjModel, override: str | None) -> list[Frame]:
    if override:
        return [find_frame(model, override)]
    frames = []
    for kind in _HANDLE_KIND_PREFERENCE:
        for name in names(model, kind):
            if "handle" in name.lower():
                frames.append(Frame(kind, mujoco.mj_name2id(model, _OBJ[kind], name), name))
    return frames


def discover_doors(
    model: mujoco.MjModel, door_joint: str | None = None, handle: str | None = None
) -> list[Door]:
    """Every door of ``model`` paired with its handle, in joint-id order.

    Each handle frame is assigned to the nearest door joint whose body is one of its
    ancestors; a door keeps the handle of the preferred kind (site, then body, then geom),
    then the lowest id. Doors without a handle are left out. Raises ``DiscoveryError`` when
    nothing is found or an override names nothing.
    """
    joints = _door_joints(model, door_joint)
    if not joints:
        raise DiscoveryError(
            "no door found: no hinge joint is named with 'door' or 'hinge'; pass --door-joint "
            f"with one of: {', '.join(names(model, 'joint'))}"
        )
    handles = _handle_frames(model, handle)
    if not handles:
        raise DiscoveryError(
            "no handle found: no site, body or geom is named with 'handle'; pass --handle"
        )
    best: dict[int, Frame] = {}
    for frame in handles:
        body = frame_body(model, frame)
        owners = [j for j in joints if is_ancestor(model, int(model.jnt_bodyid[j]), body)]
        if not owners:
            continue
        owner = max(owners, key=lambda j: _depth(model, int(model.jnt_bodyid[j])))
        current = best.get(owner)
        rank = _HANDLE_KIND_PREFERENCE.index(frame.kind)
        if current is None or rank < _HANDLE_KIND_PREFERENCE.index(current.kind):
            best[owner] = frame
    doors = [
        Door(
            joint_name=mujoco.mj_id2name(model, _OBJ["joint"], j),
            joint_id=j,
            qpos_adr=int(model.jnt_qposadr[j]),
            range_lo=float(model.jnt_range[j, 0]),
            range_hi=float(model.jnt_range[j, 1]),
            body_id=int(model.jnt_bodyid[j]),
            handle=best[j],
        )
        for j in joints
        if j in best
    ]
    if not doors:
        raise DiscoveryError(
            "no handle descends from a door: handles "
            + ", ".join(f.name for f in handles)
            + " are not children of the door joints "
            + ", ".join(mujoco.mj_id2name(model, _OBJ["joint"], j) for j in joints)
        )
    return doors


def select_target_door(
    doors: list[Door], handle_positions: np.ndarray, eef_pos: np.ndarray, fixture: str | None = None
) -> tuple[int, str]:
    """Index of the target door at one frame, for a live env at reset (no later frames to
    look at), and the rule that chose it. A recorded episode's target is chosen from all its
    frames by ``extractors.target_door.choose_target_door``.

    handle_positions: (D, 3) world-frame metres, one row per door at the first frame.
    eef_pos: (3,) world-frame metres at the first frame.
    fixture: RoboCasa's ``ep_meta["fixture_refs"]["fxtr"]``; doors whose joint name starts
        with it are preferred (nearest handle among them).
    """
    candidates = list(range(len(doors)))
    rule = "nearest handle to the end effector at frame 0"
    if fixture:
        named = [i for i, d in enumerate(doors) if d.joint_name.startswith(fixture)]
        if named:
            candidates = named
            rule = f"fixture_refs.fxtr = {fixture!r}" + (
                ", nearest of its doors at frame 0" if len(named) > 1 else ""
            )
    dist = np.linalg.norm(handle_positions[candidates] - eef_pos[None, :], axis=1)
    return candidates[int(np.argmin(dist))], rule
