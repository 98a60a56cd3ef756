"""Element names of unnamed state/action vectors, and the recorded end effector in world metres.

RoboCasa's v2.1 datasets store ``observation.state`` (16, float64) and ``action`` (12, float64)
with ``names: null``; their layout is written in ``meta/modality.json`` (GR00T's
``{"state": {part: {"start", "end"}}, "action": {...}}``) and documented by RoboCasa's writer
(``robocasa/utils/lerobot_utils.py``, robot type ``PandaOmron``):

- state: base pos (3), base quat (4), base-to-eef pos (3), base-to-eef quat (4), gripper qpos (2);
- action: base motion (4), control mode (1), eef position (3), eef rotation (3), gripper close (1).

Quaternions are (x, y, z, w): the observables come from robosuite's ``T.mat2quat``, which
returns x, y, z, w (``robosuite/utils/transform_utils.py``, read in robosuite 1.5.1; the
observables ``base_quat`` and ``base_to_eef_pos`` are in ``robosuite/robots/mobile_robot.py``).
``base_to_eef_pos`` is the grip site's position in the base frame:
``eef_world = base_pos + R(base_quat) @ base_to_eef_pos``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

EEF_POS_NAMES = ("eef_pos_x", "eef_pos_y", "eef_pos_z")
BASE_POS_NAMES = ("base_pos_x", "base_pos_y", "base_pos_z")
BASE_QUAT_NAMES = ("base_quat_x", "base_quat_y", "base_quat_z", "base_quat_w")
BASE_TO_EEF_POS_NAMES = ("base_to_eef_pos_x", "base_to_eef_pos_y", "base_to_eef_pos_z")
BASE_TO_EEF_QUAT_NAMES = (
    "base_to_eef_quat_x",
    "base_to_eef_quat_y",
    "base_to_eef_quat_z",
    "base_to_eef_quat_w",
)
GRIPPER_QPOS_NAMES = ("gripper_qpos_0", "gripper_qpos_1")

# modality.json part -> element names, for the parts RoboCasa documents
MODALITY_PART_NAMES: dict[str, tuple[str, ...]] = {
    "base_position": BASE_POS_NAMES,
    "base_rotation": BASE_QUAT_NAMES,
    "end_effector_position_relative": BASE_TO_EEF_POS_NAMES,
    "end_effector_rotation_relative": BASE_TO_EEF_QUAT_NAMES,
    "gripper_qpos": GRIPPER_QPOS_NAMES,
}
ROBOCASA_STATE_NAMES: tuple[str, ...] = (
    *BASE_POS_NAMES,
    *BASE_QUAT_NAMES,
    *BASE_TO_EEF_POS_NAMES,
    *BASE_TO_EEF_QUAT_NAMES,
    *GRIPPER_QPOS_NAMES,
)
ROBOCASA_ACTION_PARTS = (
    ("base_motion", 4),
    ("control_mode", 1),
    ("end_effector_position", 3),
    ("end_effector_rotation", 3),
    ("gripper_close", 1),
)
ROBOCASA_ROBOT_TYPES = ("PandaOmron", "PandaMobile")

RULE_NAMES = "the dataset's names"
RULE_MODALITY = "meta/modality.json"
RULE_ROBOCASA = "RoboCasa's documented layout (robot type and shape)"
RULE_GENERIC = "no known layout: generic names"


@dataclass(frozen=True)
class ElementNames:
    """Names of a vector feature's elements and where they came from (``RULE_*``)."""

    names: list[str]
    rule: str


def part_names(part: str, width: int) -> list[str]:
    """Names of one modality part: RoboCasa's documented ones, else ``part`` (width 1) or
    ``part_0 .. part_{width-1}``."""
    known = MODALITY_PART_NAMES.get(part)
    if known is not None and len(known) == width:
        return list(known)
    return [part] if width == 1 else [f"{part}_{i}" for i in range(width)]


def names_from_modality(modality: dict, group: str, key: str, width: int) -> list[str] | None:
    """Names of the ``width`` elements of feature ``key`` from a GR00T ``modality.json``
    (``modality[group][part] = {"original_key", "start", "end"}``), or None unless its parts
    of ``key`` cover 0..width exactly once."""
    parts = []
    for part, spec in (modality.get(group) or {}).items():
        if not isinstance(spec, dict) or spec.get("original_key", key) != key:
            continue
        if not isinstance(spec.get("start"), int) or not isinstance(spec.get("end"), int):
            return None
        parts.append((spec["start"], spec["end"], part))
    names: list[str] = []
    for start, end, part in sorted(parts):
        if start != len(names) or end <= start:
            return None
        names += part_names(part, end - start)
    return names if len(names) == width else None


def robocasa_names(key: str, width: int, robot_type: str | None) -> list[str] | None:
    """RoboCasa's documented layout of ``observation.state`` (16) or ``action`` (12) for its
    robot types; None for anything else."""
    if robot_type not in ROBOCASA_ROBOT_TYPES:
        return None
    if key == "observation.state" and width == len(ROBOCASA_STATE_NAMES):
        return list(ROBOCASA_STATE_NAMES)
    if key == "action" and width == sum(n for _, n in ROBOCASA_ACTION_PARTS):
        return [name for part, n in ROBOCASA_ACTION_PARTS for name in part_names(part, n)]
    return None


def declared_names(spec: dict | None) -> list[str] | None:
    """The element names a LeRobot feature spec declares: its ``names`` list, or the list in
    lerobot's ``{"axes": [...]}`` form, as strings; None when it declares none."""
    names = (spec or {}).get("names")
    if isinstance(names, dict):
        names = next(iter(names.values()), None)
    return [str(n) for n in names] if isinstance(names, list) else None


def element_names(
    key: str,
    width: int,
    names: object,
    robot_type: str | None = None,
    modality: dict | None = None,
) -> ElementNames:
    """Names for the ``width`` elements of feature ``key``: its own ``names`` when they are a
    list of ``width``, else from ``modality.json``, else RoboCasa's documented layout, else
    ``state_0 ..`` (``observation.state``) or ``<key>_0 ..``."""
    names = declared_names({"names": names})
    if names is not None and len(names) == width:
        return ElementNames(names, RULE_NAMES)
    group = "state" if key.startswith("observation.") else key
    from_modality = names_from_modality(modality or {}, group, key, width)
    if from_modality is not None:
        return ElementNames(from_modality, RULE_MODALITY)
    documented = robocasa_names(key, width, robot_type)
    if documented is not None:
        return ElementNames(documented, RULE_ROBOCASA)
    stem = "state" if key == "observation.state" else key.rsplit(".", 1)[-1]
    return ElementNames([f"{stem}_{i}" for i in range(width)], RULE_GENERIC)


def quat_xyzw_to_mat(quat: np.ndarray) -> np.ndarray:
    """Rotation matrices (T, 3, 3) of quaternions (T, 4) in (x, y, z, w) order (normalised
    here: the recorded ones are float32-rounded)."""
    q = quat / np.linalg.norm(quat, axis=1, keepdims=True)
    x, y, z, w = q.T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=1,
    )


def eef_from_base_frame(
    base_pos: np.ndarray, base_quat_xyzw: np.ndarray, base_to_eef_pos: np.ndarray
) -> np.ndarray:
    """World eef position (T, 3) m: ``base_pos + R(base_quat) @ base_to_eef_pos``.

    base_pos: (T, 3) world metres; base_quat_xyzw: (T, 4) world orientation of the base;
    base_to_eef_pos: (T, 3) metres in the base frame."""
    rotation = quat_xyzw_to_mat(np.asarray(base_quat_xyzw, dtype=np.float64))
    return base_pos + np.einsum("tij,tj->ti", rotation, base_to_eef_pos)


def _columns(state: np.ndarray, names: list[str], wanted: tuple[str, ...]) -> np.ndarray:
    return state[:, [names.index(n) for n in wanted]]


def recorded_eef_from_state(state: np.ndarray, names: list[str]) -> tuple[np.ndarray | None, str]:
    """The recorded world eef position (T, 3) m from a state (T, d) with element ``names``,
    and how it was read; (None, why not) when the names hold neither ``eef_pos_x/y/z`` nor
    RoboCasa's base pos + base quat + base-to-eef pos."""
    if all(n in names for n in EEF_POS_NAMES):
        return _columns(state, names, EEF_POS_NAMES), "eef_pos_x/y/z of observation.state"
    base = (*BASE_POS_NAMES, *BASE_QUAT_NAMES, *BASE_TO_EEF_POS_NAMES)
    if all(n in names for n in base):
        eef = eef_from_base_frame(
            _columns(state, names, BASE_POS_NAMES),
            _columns(state, names, BASE_QUAT_NAMES),
            _columns(state, names, BASE_TO_EEF_POS_NAMES),
        )
        return eef, "base_pos + R(base_quat, xyzw) @ base_to_eef_pos of observation.state"
    return None, (
        "observation.state has neither eef_pos_x/y/z nor base_pos, base_quat (xyzw) and "
        "base_to_eef_pos (RoboCasa's layout) among its element names"
    )
