"""Handle features of one whole episode: load its model, find its doors, fix the target door
at frame 0, replay every state. Pure: takes paths and arrays, returns arrays."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from extractors.doors import discover_doors, find_eef, select_target_door
from extractors.replay import check_states, first_frame_positions, replay
from extractors.scene import load_model


@dataclass(frozen=True)
class Overrides:
    door_joint: str | None = None
    handle: str | None = None
    eef: str | None = None


@dataclass
class EpisodeFeatures:
    """Features of one episode of T frames.

    handle: (T, 11) target-door features (``HANDLE_FEATURE_NAMES`` order), float64.
    openness_all: (T, D) openness of every door (``door_names`` order), float64.
    eef_pos: (T, 3) replayed end-effector position, world metres.
    hinge_anchor, hinge_axis: (T, 3) target hinge position (world m) and unit axis.
    eef_error: max |replayed - recorded| eef position in metres, or None when the dataset
        records no eef position.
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


def episode_features(
    episode_index: int,
    model_path: Path,
    states: np.ndarray,
    overrides: Overrides = Overrides(),
    fixture: str | None = None,
    recorded_eef: np.ndarray | None = None,
) -> EpisodeFeatures:
    """Replay ``states`` (T, 1+nq+nv) of one episode and compute its handle features.

    recorded_eef: (T, 3) eef position the dataset recorded (world metres), for the fidelity
        check; None to skip it.
    """
    where = f"{model_path.parent}: episode {episode_index}"
    model = load_model(model_path)
    check_states(states, model, where)
    doors = discover_doors(model, overrides.door_joint, overrides.handle)
    eef = find_eef(model, overrides.eef)
    handles0, eef0 = first_frame_positions(model, states, doors, eef)
    target, rule = select_target_door(doors, handles0, eef0, fixture)
    result = replay(model, states, doors, target, eef)
    error = None
    if recorded_eef is not None:
        error = float(np.abs(result.eef_pos - recorded_eef).max())
    return EpisodeFeatures(
        episode_index=episode_index,
        handle=result.handle,
        openness_all=result.openness_all,
        eef_pos=result.eef_pos,
        hinge_anchor=result.hinge_anchor,
        hinge_axis=result.hinge_axis,
        door_names=[d.joint_name for d in doors],
        target_door=doors[target].joint_name,
        target_rule=rule,
        handle_name=doors[target].handle.name,
        eef_error=error,
    )
