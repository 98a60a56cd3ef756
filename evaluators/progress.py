"""Progress measures of an episode, which separate a purposeful failure (reached the handle,
closed on it, moved the door) from flailing.

The distance is to the handle's geometry, not its site: robosuite's ``Door_handle`` site sits
at the end of the bar and the expert grasps the bar about 3.5 cm in from it.
"""

from __future__ import annotations

import mujoco
import numpy as np

from demoforge.extractors.doors import Door, Frame, frame_body
from demoforge.extractors.handle_features import frame_pos

CLOSE_NEAR_HANDLE_M = 0.02  # a gripper closing within this distance of the handle counts


def handle_geoms(model: mujoco.MjModel, door: Door) -> list[int]:
    """Geom ids of the door's handle: the handle itself when it is a geom, else the geoms of
    the handle's body named with ``handle``, else every geom of that body."""
    if door.handle.kind == "geom":
        return [door.handle.id]
    body = frame_body(model, door.handle)
    geoms = [g for g in range(model.ngeom) if model.geom_bodyid[g] == body]
    named = [
        g
        for g in geoms
        if "handle" in (mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or "").lower()
    ]
    return named or geoms


def _point_to_geom(model: mujoco.MjModel, data: mujoco.MjData, geom: int, point: np.ndarray):
    """Distance (m, >= 0) from a world point (3,) to the surface of one geom (0 inside).

    Spheres, capsules, cylinders and boxes exactly; other shapes by their local bounding box
    (``geom_aabb``)."""
    local = data.geom_xmat[geom].reshape(3, 3).T @ (point - data.geom_xpos[geom])
    size = model.geom_size[geom]
    kind = model.geom_type[geom]
    if kind == mujoco.mjtGeom.mjGEOM_SPHERE:
        return max(float(np.linalg.norm(local)) - size[0], 0.0)
    if kind == mujoco.mjtGeom.mjGEOM_CAPSULE:
        axial = np.clip(local[2], -size[1], size[1])
        return max(float(np.linalg.norm(local - [0.0, 0.0, axial])) - size[0], 0.0)
    if kind == mujoco.mjtGeom.mjGEOM_CYLINDER:
        radial = max(float(np.hypot(local[0], local[1])) - size[0], 0.0)
        axial = max(abs(float(local[2])) - size[1], 0.0)
        return float(np.hypot(radial, axial))
    if kind == mujoco.mjtGeom.mjGEOM_BOX:
        centre, half = np.zeros(3), size
    else:
        centre, half = model.geom_aabb[geom, :3], model.geom_aabb[geom, 3:]
    outside = np.maximum(np.abs(local - centre) - half, 0.0)
    return float(np.linalg.norm(outside))


def handle_distance(
    model: mujoco.MjModel, data: mujoco.MjData, geoms: list[int], grip: Frame
) -> float:
    """Distance (m) from the grip site to the nearest handle geom surface, after kinematics."""
    return distance_to_geoms(model, data, geoms, np.asarray(frame_pos(data, grip)))


def distance_to_geoms(
    model: mujoco.MjModel, data: mujoco.MjData, geoms: list[int], point: np.ndarray
) -> float:
    """Distance (m) from a world point (3,) to the nearest surface of ``geoms`` (0 inside)."""
    point = np.asarray(point, dtype=np.float64)
    return min(_point_to_geom(model, data, g, point) for g in geoms)


def first_close_near_handle(
    distances: np.ndarray, gripper_command: np.ndarray, radius: float = CLOSE_NEAR_HANDLE_M
) -> int | None:
    """First frame index at which the gripper is commanded closed within ``radius`` of the
    handle, or None.

    distances: (T,) float, metres from the grip site to the handle geometry at each frame
    (before that frame's action); gripper_command: (T,) float, the action's gripper value,
    > 0 closing (robosuite: -1 open, +1 close).
    """
    hits = np.flatnonzero((np.asarray(gripper_command) > 0) & (np.asarray(distances) <= radius))
    return int(hits[0]) if len(hits) else None
