"""Door and handle discovery in a MuJoCo model.

A *door* is a hinge joint whose name contains ``door`` or ``hinge`` (and not ``latch``,
``handle``, ``knob`` or ``lock``, which name handle mechanisms); its *handle* is a site,
body or geom whose name contains ``handle`` and whose body descends from the door's body in
the kinematic tree (the nearest door wins when doors are nested). Works unchanged for
robosuite's Door (``Door_hinge`` / site ``Door_handle``), RoboCasa's HingeCabinet
(``{fxtr}_leftdoorhinge`` / ``{fxtr}_rightdoorhinge``), SingleCabinet (``{fxtr}_doorhinge``)
and generic models.

The handle *point* (``handle_point``) is the element whose position is ``handle_pos``:

- ``auto`` (default): the fixture's own naming first: RoboCasa names the graspable bar of a
  cabinet door the geom ``{cab}_{left_|right_|}door_handle_handle`` (its ``*_handle_name``),
  on the body ``..._door_handle_main`` whose site ``..._door_handle_default_site`` lies on the
  door surface, 0.050 m behind the bar. Without such a geom, the generic rule: a site, then a
  body, then a geom, lowest id first (robosuite's Door: the site ``Door_handle``);
- ``site`` / ``geom``: the door's handle site / geom (names ending in ``handle`` first, the
  RoboCasa bar first among geoms); ``body``: the body of the ``auto`` element.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import mujoco
import numpy as np

from demoforge.errors import DemoforgeError

EEF_CANDIDATES = ("gripper0_right_grip_site", "gripper0_right_eef", "gripper0_eef", "eef")
_HANDLE_KIND_PREFERENCE = ("site", "body", "geom")
HANDLE_POINTS = ("auto", "site", "body", "geom")
_ROBOCASA_BAR_SUFFIX = "door_handle_handle"  # HingeCabinet/SingleCabinet *_handle_name
RULE_ROBOCASA_BAR = "RoboCasa fixture naming: the bar geom *_door_handle_handle"
RULE_GENERIC = "generic: a handle site, then body, then geom"
# joints named like doors that belong to the handle mechanism (robosuite's "Door_latch_joint")
_NOT_DOOR_WORDS = ("latch", "handle", "knob", "lock")
_OBJ = {
    "site": mujoco.mjtObj.mjOBJ_SITE,
    "body": mujoco.mjtObj.mjOBJ_BODY,
    "geom": mujoco.mjtObj.mjOBJ_GEOM,
    "joint": mujoco.mjtObj.mjOBJ_JOINT,
}


class DiscoveryError(DemoforgeError, ValueError):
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
    handle_rule: str = RULE_GENERIC
    handle_body: int = 0
    handle_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)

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


def _is_robocasa_bar(frame: Frame) -> bool:
    return frame.kind == "geom" and frame.name.lower().endswith(_ROBOCASA_BAR_SUFFIX)


def _first(frames: list[Frame], kind: str) -> Frame | None:
    """The frame of ``kind`` whose name ends in ``handle`` (then any), lowest id first."""
    ranked = sorted(
        (f for f in frames if f.kind == kind),
        key=lambda f: (not f.name.lower().endswith("handle"), f.id),
    )
    return ranked[0] if ranked else None


def choose_handle(
    model: mujoco.MjModel, frames: list[Frame], handle_point: str = "auto"
) -> tuple[Frame, str] | None:
    """The handle point among a door's handle ``frames`` (see the module docstring) and the
    rule that chose it, or None when the door has no element of the asked kind."""
    if handle_point not in HANDLE_POINTS:
        raise DiscoveryError(
            f"unknown handle point {handle_point!r}; expected one of {', '.join(HANDLE_POINTS)}"
        )
    bars = sorted((f for f in frames if _is_robocasa_bar(f)), key=lambda f: f.id)
    if handle_point in ("auto", "body"):
        if bars:
            chosen, rule = bars[0], RULE_ROBOCASA_BAR
        else:
            ranked = sorted(frames, key=lambda f: (_HANDLE_KIND_PREFERENCE.index(f.kind), f.id))
            chosen, rule = ranked[0], RULE_GENERIC
        if handle_point == "auto":
            return chosen, rule
        body = frame_body(model, chosen)
        name = mujoco.mj_id2name(model, _OBJ["body"], body) or f"body {body}"
        return Frame("body", body, name), f"--handle-point body (the body of {chosen.name})"
    chosen = bars[0] if handle_point == "geom" and bars else _first(frames, handle_point)
    return (chosen, f"--handle-point {handle_point}") if chosen else None


def handle_offset(model: mujoco.MjModel, frame: Frame) -> tuple[float, float, float]:
    """Position (3,) in metres of a handle point in its body's frame (zero for a body)."""
    if frame.kind == "site":
        return tuple(float(v) for v in model.site_pos[frame.id])
    if frame.kind == "geom":
        return tuple(float(v) for v in model.geom_pos[frame.id])
    return (0.0, 0.0, 0.0)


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
    model: mujoco.MjModel,
    door_joint: str | None = None,
    handle: str | None = None,
    handle_point: str = "auto",
) -> list[Door]:
    """Every door of ``model`` paired with its handle point, in joint-id order.

    Each handle frame is assigned to the nearest door joint whose body is one of its
    ancestors; each door's point is chosen among its frames by ``choose_handle``
    (``handle_point``: ``auto``, ``site``, ``body`` or ``geom``). Doors without a handle are
    left out. Raises ``DiscoveryError`` when nothing is found or an override names nothing.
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
    owned: dict[int, list[Frame]] = {}
    for frame in handles:
        body = frame_body(model, frame)
        owners = [j for j in joints if is_ancestor(model, int(model.jnt_bodyid[j]), body)]
        if owners:
            owner = max(owners, key=lambda j: _depth(model, int(model.jnt_bodyid[j])))
            owned.setdefault(owner, []).append(frame)
    if not owned:
        raise DiscoveryError(
            "no handle descends from a door: handles "
            + ", ".join(f.name for f in handles)
            + " are not children of the door joints "
            + ", ".join(mujoco.mj_id2name(model, _OBJ["joint"], j) for j in joints)
        )
    doors = [_door(model, j, owned[j], handle_point) for j in joints if j in owned]
    if handle and handle_point == "auto":
        doors = [replace(d, handle_rule=f"--handle {handle}") for d in doors]
    return doors


def _door(model: mujoco.MjModel, joint: int, frames: list[Frame], point: str) -> Door:
    """The door of hinge ``joint`` with its handle point among ``frames``; raises
    ``DiscoveryError`` when the door has no element of the asked ``point`` kind."""
    choice = choose_handle(model, frames, point)
    name = mujoco.mj_id2name(model, _OBJ["joint"], joint)
    if choice is None:
        raise DiscoveryError(
            f"--handle-point {point}: door {name!r} has no handle {point}; its handle "
            "elements are: " + ", ".join(f"{f.kind} {f.name}" for f in frames)
        )
    frame, rule = choice
    return Door(
        joint_name=name,
        joint_id=joint,
        qpos_adr=int(model.jnt_qposadr[joint]),
        range_lo=float(model.jnt_range[joint, 0]),
        range_hi=float(model.jnt_range[joint, 1]),
        body_id=int(model.jnt_bodyid[joint]),
        handle=frame,
        handle_rule=rule,
        handle_body=frame_body(model, frame),
        handle_offset=handle_offset(model, frame),
    )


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
