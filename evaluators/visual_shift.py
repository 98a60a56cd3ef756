"""Visual shifts of a robosuite scene, to measure how labels degrade away from the training
distribution. Each one edits the env's live MuJoCo model after a reset (robosuite rebuilds the
model on every hard reset, so shifts never accumulate), drawn from its own seed:

- ``light``: the scene lights dimmed or brightened (diffuse x 0.35-0.55 or x 1.6-2.0), their
  positions moved by up to 1 m, the headlight ambient changed;
- ``camera``: every camera moved by up to 3 cm per axis and turned by up to 4 degrees about
  a random axis;
- ``texture``: the table's and the door's materials swap textures and get a random tint.

Physics is untouched: only rendering changes.
"""

from __future__ import annotations

import mujoco
import numpy as np

from demoforge.errors import InputError, OptionError
from demoforge.evaluators.sim_env import mujoco_of

VISUAL_SHIFTS = ("none", "light", "camera", "texture")
CAMERA_SHIFT_M = 0.03
CAMERA_TURN_DEG = 4.0
TABLE_MATERIALS = ("table_ceramic", "table_mat", "table_legs_metal")
DOOR_MATERIALS = ("Door_MatDarkWood", "Door_MatLightWood", "Door_MatMetal")


def _shift_light(model: mujoco.MjModel, rng: np.random.Generator) -> None:
    factor = rng.uniform(0.35, 0.55) if rng.random() < 0.5 else rng.uniform(1.6, 2.0)
    model.light_diffuse[:] = np.clip(model.light_diffuse * factor, 0.0, 1.0)
    model.light_pos[:] += rng.uniform(-1.0, 1.0, size=model.light_pos.shape)
    model.vis.headlight.ambient[:] = rng.uniform(0.0, 0.35, size=3)


def _turn(quat_wxyz: np.ndarray, axis: np.ndarray, angle_rad: float) -> np.ndarray:
    delta = np.zeros(4)
    mujoco.mju_axisAngle2Quat(delta, axis / np.linalg.norm(axis), angle_rad)
    out = np.zeros(4)
    mujoco.mju_mulQuat(out, quat_wxyz, delta)
    return out


def _shift_camera(model: mujoco.MjModel, rng: np.random.Generator) -> None:
    for cam in range(model.ncam):
        model.cam_pos[cam] += rng.uniform(-CAMERA_SHIFT_M, CAMERA_SHIFT_M, size=3)
        angle = np.deg2rad(rng.uniform(-CAMERA_TURN_DEG, CAMERA_TURN_DEG))
        model.cam_quat[cam] = _turn(model.cam_quat[cam], rng.normal(size=3), angle)


def _material_ids(model: mujoco.MjModel, names: tuple[str, ...]) -> list[int]:
    ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MATERIAL, n) for n in names]
    return [i for i in ids if i >= 0]


def _shift_texture(model: mujoco.MjModel, rng: np.random.Generator) -> None:
    table, door = _material_ids(model, TABLE_MATERIALS), _material_ids(model, DOOR_MATERIALS)
    if not table or not door:
        raise InputError("texture shift: the model has no table or door materials to swap")
    for t, d in zip(table, rng.permutation(door), strict=False):
        model.mat_texid[[t, d]] = model.mat_texid[[d, t]]
    for mat in table + door:
        model.mat_rgba[mat, :3] = rng.uniform(0.5, 1.0, size=3)


_SHIFTS = {"light": _shift_light, "camera": _shift_camera, "texture": _shift_texture}


def apply_visual_shift(env, kind: str, seed: int) -> None:
    """Apply shift ``kind`` (one of ``VISUAL_SHIFTS``) to ``env``'s live MuJoCo model, drawn
    from ``seed``; ``none`` does nothing. Call it after ``env.reset()`` and re-render."""
    if kind not in VISUAL_SHIFTS:
        raise OptionError(f"unknown visual shift {kind!r}; choose {', '.join(VISUAL_SHIFTS)}")
    if kind == "none":
        return
    _SHIFTS[kind](mujoco_of(env)[0], np.random.default_rng([seed, VISUAL_SHIFTS.index(kind)]))
