"""Handle features of one whole episode: load its model, find its doors, decide which saved
state rows are its frames, pick its target door, replay every state. Pure: takes paths and
arrays, returns arrays."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np

from demoforge.cache import BoundedCache
from demoforge.extractors.alignment import (
    REPRODUCE_LIMIT_M,
    RULE_GIVEN,
    StateAlignment,
    choose_alignment,
    frame_rows,
)
from demoforge.extractors.doors import (
    HANDLE_POINTS,
    Door,
    Frame,
    discover_doors,
    find_eef,
    frame_body,
)
from demoforge.extractors.handle_features import door_openness
from demoforge.extractors.replay import StateError, check_states, replay_data, trace_kinematics
from demoforge.extractors.scene import load_model
from demoforge.extractors.target_door import choose_target_door, finger_bodies, first_grasp_frame
from demoforge.options import option

FIDELITY_LIMIT_M = REPRODUCE_LIMIT_M  # hard limit on the eef replay error (issue 9: 1 cm)


@dataclass(frozen=True)
class Overrides:
    """User overrides of discovery. target_door: a door joint name, ``"opened"``,
    ``"nearest"`` (see ``extractors.target_door``) or None for the default rule.
    handle_point: ``"auto"``, ``"site"``, ``"body"`` or ``"geom"`` (see ``extractors.doors``)."""

    door_joint: str | None = option(None, "Door hinge joint name (overrides discovery).")
    handle: str | None = option(None, "Handle site/body/geom name (overrides discovery).")
    eef: str | None = option(None, "End-effector site/body name.")
    target_door: str | None = option(
        None,
        "Target door: a door joint name, 'opened' (the door the episode opens most) or "
        "'nearest' (the handle nearest the gripper when it first closes, else at frame 0). "
        "Default: ep_meta's fixture_refs.fxtr, then 'opened', then 'nearest'.",
    )
    handle_point: str = option(
        "auto",
        "Which element of the door's handle is handle_pos: auto (the fixture's own naming "
        "first: RoboCasa's bar geom ..._door_handle_handle; else a handle site, then body, then "
        "geom: robosuite's Door site Door_handle), site, body or geom.",
        choices=lambda: HANDLE_POINTS,
    )


@dataclass
class EpisodeFeatures:
    """Features of one episode of T frames.

    handle: (T, 11) target-door features (``HANDLE_FEATURE_NAMES`` order), float64.
    openness_all: (T, D) openness of every door (``door_names`` order), float64.
    eef_pos: (T, 3) replayed end-effector position, world metres.
    hinge_anchor, hinge_axis: (T, 3) target hinge position (world m) and unit axis.
    target_rule: the rule that chose the target door (categorical, ``extractors.target_door``).
    eef_error: max |replayed - recorded| eef distance in metres over the frames, and
        eef_error_frame the frame where it occurs; both None when the dataset records no eef
        position.
    state_alignment: ``"first"`` or ``"last"``: which T of the saved state rows are the
        frames; state_alignment_rule why (``extractors.alignment.RULE_*``) and
        state_alignment_errors the max eef error (m) of each candidate when it was decided
        from the recorded eef.
    grasp_frame: the frame where the gripper first closes, or None.
    handle_kind, handle_rule: the handle point's kind (site/body/geom) and the rule that chose
        it; handle_body the body it moves with; handle_offset its position (3,) in metres in
        that body's frame (zero for a body).
    """

    episode_index: int
    handle: np.ndarray
    openness_all: np.ndarray
    eef_pos: np.ndarray
    hinge_anchor: np.ndarray
    hinge_axis: np.ndarray
    door_names: list[str]
    target_door: str
    target_rule: str
    handle_name: str
    eef_error: float | None
    eef_error_frame: int | None = None
    state_alignment: str = "first"
    state_alignment_rule: str = ""
    state_alignment_errors: dict[str, float] = field(default_factory=dict)
    grasp_frame: int | None = None
    handle_kind: str = ""
    handle_rule: str = ""
    handle_body: str = ""
    handle_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def alignment(self) -> StateAlignment:
        """The state alignment as ``extractors.alignment.dataset_state_alignment`` takes it."""
        return StateAlignment(
            self.state_alignment, self.state_alignment_rule, dict(self.state_alignment_errors)
        )


class ReplayFidelityError(StateError):
    """The replayed end effector is farther from the recorded one than the hard limit."""


def check_replay_fidelity(
    features: EpisodeFeatures, limit_m: float = FIDELITY_LIMIT_M, where: str = ""
) -> None:
    """Raise ``ReplayFidelityError`` naming ``where``, the episode and the frame when the max
    eef replay error of ``features`` exceeds ``limit_m`` metres; no recording: no check."""
    if features.eef_error is None or features.eef_error <= limit_m:
        return
    prefix = f"{where}: " if where else ""
    raise ReplayFidelityError(
        f"{prefix}episode {features.episode_index}: frame {features.eef_error_frame}: the "
        f"replayed eef position is {features.eef_error:.3g} m from the recorded one (limit "
        f"{limit_m:g} m): the saved states do not reproduce the recorded episode"
    )


def _alignment(
    replayed_eef: np.ndarray,
    num_frames: int,
    recorded_eef: np.ndarray | None,
    forced: str | None,
    where: str,
) -> StateAlignment:
    if recorded_eef is not None and len(recorded_eef) != num_frames:
        raise StateError(
            f"{where}: {len(recorded_eef)} recorded eef positions for {num_frames} frames"
        )
    if forced is not None:
        frame_rows(len(replayed_eef), num_frames, forced)  # validates the name
        return StateAlignment(forced, RULE_GIVEN)
    return choose_alignment(replayed_eef, num_frames, recorded_eef, where)


def _fidelity(
    replayed_eef: np.ndarray, recorded_eef: np.ndarray | None
) -> tuple[float | None, int | None]:
    """Max eef distance (m) between replay and recording, (T, 3) world metres each, and its
    frame; (None, None) without a recording."""
    if recorded_eef is None:
        return None, None
    distance = np.linalg.norm(replayed_eef - recorded_eef, axis=1)
    frame = int(np.argmax(distance))
    return float(distance[frame]), frame


_STRUCTURES: BoundedCache[tuple, tuple] = BoundedCache(32)  # as many as MODEL_CACHE holds


def model_structure(
    model: mujoco.MjModel, overrides: Overrides
) -> tuple[list[Door], Frame, list[int]]:
    """The doors (``discover_doors``), end effector (``find_eef``) and finger bodies of
    ``model``, found once per model object: episodes that share a model get the one the
    model cache holds. The entry keeps its model, so that no other model takes its id while
    it is cached."""
    key = (id(model), overrides.door_joint, overrides.handle, overrides.handle_point, overrides.eef)

    def find() -> tuple:
        doors = discover_doors(
            model, overrides.door_joint, overrides.handle, overrides.handle_point
        )
        eef = find_eef(model, overrides.eef)
        return model, doors, eef, finger_bodies(model, frame_body(model, eef))

    _, doors, eef, fingers = _STRUCTURES.get(key, find)
    return list(doors), eef, fingers


def episode_features(
    episode_index: int,
    model_path: Path,
    states: np.ndarray,
    overrides: Overrides = Overrides(),
    fixture: str | None = None,
    recorded_eef: np.ndarray | None = None,
    num_frames: int | None = None,
    state_alignment: str | None = None,
    load: Callable[[Path], mujoco.MjModel] = load_model,
) -> EpisodeFeatures:
    """Replay the saved ``states`` (R, 1+nq+nv) of one episode of T frames and compute its
    handle features (T rows).

    R is T or T + 1; which T rows are the frames is decided from ``recorded_eef`` (see
    ``extractors.alignment``) unless ``state_alignment`` (``"first"``/``"last"``) forces it.
    recorded_eef: (T, 3) eef position the dataset recorded (world metres), for the alignment
        and the fidelity check; None to skip both.
    num_frames: T; defaults to ``len(recorded_eef)``, else to R (every row a frame).
    fixture: RoboCasa's ``ep_meta["fixture_refs"]["fxtr"]``.
    load: how the model at ``model_path`` is loaded (default: the cached kinematic copy).
    """
    where = f"{model_path.parent}: episode {episode_index}"
    model = load(model_path)
    check_states(states, model, where)
    if num_frames is None:
        num_frames = len(recorded_eef) if recorded_eef is not None else len(states)
    doors, eef, fingers = model_structure(model, overrides)
    trace = trace_kinematics(model, states, doors, eef, fingers, replay_data(model))
    alignment = _alignment(trace.eef_pos, num_frames, recorded_eef, state_alignment, where)
    trace = trace.rows(frame_rows(len(states), num_frames, alignment.alignment))
    grasp = first_grasp_frame(trace.finger_pos)
    openness_all = np.stack([door_openness(trace.qpos, d) for d in doors], axis=1)
    target = choose_target_door(
        doors, openness_all, trace.handle_pos, trace.eef_pos, grasp, fixture, overrides.target_door
    )
    result = trace.result(doors, target.index)
    error, error_frame = _fidelity(result.eef_pos, recorded_eef)
    return EpisodeFeatures(
        episode_index=episode_index,
        handle=result.handle,
        openness_all=result.openness_all,
        eef_pos=result.eef_pos,
        hinge_anchor=result.hinge_anchor,
        hinge_axis=result.hinge_axis,
        door_names=[d.joint_name for d in doors],
        target_door=doors[target.index].joint_name,
        target_rule=target.rule,
        handle_name=doors[target.index].handle.name,
        eef_error=error,
        eef_error_frame=error_frame,
        state_alignment=alignment.alignment,
        state_alignment_rule=alignment.rule,
        state_alignment_errors=dict(alignment.errors),
        grasp_frame=grasp,
        **_handle_facts(model, doors[target.index]),
    )


def _handle_facts(model: mujoco.MjModel, door: Door) -> dict:
    """The ``handle_*`` fields of ``EpisodeFeatures`` for the target ``door``."""
    body = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, door.handle_body) or ""
    return {
        "handle_kind": door.handle.kind,
        "handle_rule": door.handle_rule,
        "handle_body": body,
        "handle_offset": door.handle_offset,
    }
