"""The handle feature source: replay an episode's saved MuJoCo states and give the target
door's handle features per frame (see ``extractors.handle_features`` for the conventions)."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa

from demoforge.data_cards.card import FeatureDoc
from demoforge.extractors.alignment import StateAlignment, dataset_state_alignment
from demoforge.extractors.episode_features import (
    FIDELITY_LIMIT_M,
    EpisodeFeatures,
    Overrides,
    check_replay_fidelity,
    episode_features,
)
from demoforge.extractors.handle_features import (
    HANDLE_FEATURE_NAMES,
    HANDLE_FEATURE_UNITS,
    split_handle_features,
)
from demoforge.extractors.state_layout import RULE_NAMES, recorded_eef_from_state
from demoforge.pipelines.machinery.dataset_io import DatasetError, DatasetView, column_values
from demoforge.pipelines.sources.base import CardSection, EpisodeColumns, FeatureColumn

OPENNESS_ALL = "observation.door_openness_all"
HANDLE_DEFINITIONS = {
    "observation.handle_pos": "world position of the target door's handle",
    "observation.handle_to_eef_pos": "handle_pos - eef_pos: the vector from the end effector to the handle",
    "observation.door_openness": "(q - lo) / (hi - lo) of the target door's hinge, flipped when lo < 0",
    "observation.handle_xaxis": "x axis of the handle frame in world coordinates",
    "observation.hinge_direction": "+1 if the target door opens counter-clockwise about world +z, else -1",
}


def recorded_eef_source(view: DatasetView, frames: pa.Table) -> tuple[np.ndarray | None, str]:
    """(T, 3) recorded world eef position (m) from ``observation.state`` and how it was read
    (its ``eef_pos_x/y/z``, or RoboCasa's base-frame layout, by name or by the recognised
    layout of an unnamed state); (None, why not) otherwise."""
    names = view.feature_names("observation.state")
    if names is None or "observation.state" not in frames.column_names:
        return None, "the dataset has no vector observation.state"
    state = column_values(frames["observation.state"]).astype(np.float64, copy=False)
    eef, how = recorded_eef_from_state(state, names.names)
    if eef is None and names.rule != RULE_NAMES:
        how += f" (its names: {names.rule})"
    return eef, how


def recorded_eef(view: DatasetView, frames: pa.Table) -> np.ndarray | None:
    """(T, 3) recorded world eef position (m) from ``observation.state``, or None."""
    return recorded_eef_source(view, frames)[0]


def _handle_record(result: EpisodeFeatures) -> dict:
    """The handle point of an episode's record: kind, rule, body and offset from the body."""
    offset = np.asarray(result.handle_offset, dtype=np.float64)
    return {
        "handle_point": result.handle_kind,
        "handle_point_rule": result.handle_rule,
        "handle_body": result.handle_body,
        "handle_offset_m": float(np.linalg.norm(offset)),
        "handle_offset_in_body": offset.tolist(),
    }


def _handle_point_text(record: dict) -> str:
    """One line of the card: the handle point of a record, its rule and offset."""
    return (
        f"{record['handle_point']} {record['handle']} ({record['handle_point_rule']}), "
        f"{record['handle_offset_m']:.3f} m from the origin of body {record['handle_body']}"
    )


def _alignment_of(record: dict) -> StateAlignment:
    errors = {a: record[f"state_alignment_error_{a}_m"] for a in ("first", "last")}
    return StateAlignment(
        record["state_alignment"],
        record["state_alignment_rule"],
        {a: e for a, e in errors.items() if e is not None},
    )


@dataclass
class HandleFeatureSource:
    overrides: Overrides = field(default_factory=Overrides)
    allow_fidelity_error: bool = False
    name: str = "handles"
    state_keys: tuple[str, ...] = tuple(HANDLE_FEATURE_NAMES)
    needs_extras: bool = True

    def parameters(self) -> dict:
        return {
            "door_joint": self.overrides.door_joint,
            "handle": self.overrides.handle,
            "eef": self.overrides.eef,
            "target_door": self.overrides.target_door,
            "handle_point": self.overrides.handle_point,
            "allow_fidelity_error": self.allow_fidelity_error,
            "fidelity_limit_m": FIDELITY_LIMIT_M,
        }

    def episode(self, view: DatasetView, episode: int, frames: pa.Table) -> EpisodeColumns:
        extras = view.extras(episode)
        fixture = (extras.ep_meta.get("fixture_refs") or {}).get("fxtr")
        eef, how = recorded_eef_source(view, frames)
        result = episode_features(
            episode,
            extras.model_path,
            extras.saved_states,
            self.overrides,
            fixture,
            eef,
            num_frames=extras.num_frames,
        )
        if not self.allow_fidelity_error:
            check_replay_fidelity(result, where=str(extras.model_path.parent))
        columns = {
            key: FeatureColumn(
                values.astype(np.float32),
                HANDLE_FEATURE_NAMES[key],
                FeatureDoc(HANDLE_FEATURE_UNITS[key], HANDLE_DEFINITIONS[key]),
            )
            for key, values in split_handle_features(result.handle).items()
        }
        if len(result.door_names) > 1:
            columns[OPENNESS_ALL] = FeatureColumn(
                result.openness_all.astype(np.float32),
                [f"door_openness_{n}" for n in result.door_names],
                FeatureDoc(
                    "fraction of hinge range", "openness of every door, one named entry per door"
                ),
            )
        record = {
            "target_door": result.target_door,
            "target_rule": result.target_rule,
            "handle": result.handle_name,
            **_handle_record(result),
            "door_names": list(result.door_names),
            "recorded_eef": how if eef is not None else None,
            "fidelity_not_checked": None if eef is not None else how,
            "eef_replay_error_m": result.eef_error,
            "eef_replay_error_frame": result.eef_error_frame,
            "state_alignment": result.state_alignment,
            "state_alignment_rule": result.state_alignment_rule,
            **{
                f"state_alignment_error_{a}_m": result.state_alignment_errors.get(a)
                for a in ("first", "last")
            },
        }
        return EpisodeColumns(columns, record)

    def check(self, records: list[dict]) -> None:
        """One door set and one state alignment for the whole dataset."""
        dataset_state_alignment({r["episode_index"]: _alignment_of(r) for r in records})
        first = records[0]
        for r in records[1:]:
            if r["door_names"] != first["door_names"]:
                raise DatasetError(
                    f"episode {r['episode_index']} has doors {r['door_names']}, episode "
                    f"{first['episode_index']} has {first['door_names']}: door_openness_all "
                    "needs the same doors in every episode"
                )

    def card(self, records: list[dict]) -> CardSection:
        errors = [r["eef_replay_error_m"] for r in records if r["eef_replay_error_m"] is not None]
        rules = Counter(r["target_rule"] for r in records)
        targets = Counter(f"{r['target_door']} ({r['handle']})" for r in records)
        summary = {"target doors": ", ".join(f"{t}: {n}" for t, n in sorted(targets.items()))}
        figures: dict = {"episodes augmented": len(records)}
        points = Counter(_handle_point_text(r) for r in records)
        summary["handle point"] = "; ".join(f"{t}: {n} episodes" for t, n in sorted(points.items()))
        offsets = [r["handle_offset_m"] for r in records]
        figures["handle point offset from its body (m)"] = {
            "min": round(min(offsets), 4),
            "max": round(max(offsets), 4),
        }
        unchecked = sorted(
            {r["fidelity_not_checked"] for r in records if r["fidelity_not_checked"]}
        )
        if unchecked:
            summary["replay fidelity"] = "fidelity not checked: " + "; ".join(unchecked)
        if errors:
            errors_arr = np.asarray(errors)
            summary["replay fidelity (max eef error)"] = f"{errors_arr.max():.2e} m"
            figures["eef replay error (m)"] = {
                "max": float(f"{errors_arr.max():.3e}"),
                "median": float(f"{np.median(errors_arr):.3e}"),
                "p99": float(f"{np.quantile(errors_arr, 0.99):.3e}"),
                "episodes above 1e-4 m": int((errors_arr > 1e-4).sum()),
            }
        figures["episodes per target rule"] = dict(sorted(rules.items()))
        alignment = dataset_state_alignment({r["episode_index"]: _alignment_of(r) for r in records})
        figures["state alignment"] = alignment
        summary["saved state rows used"] = f"{alignment} T of each episode's saved states"
        return CardSection(
            description=(
                "each episode's saved MuJoCo states were replayed (positions only, "
                "`mj_kinematics`) to add per-frame handle features of the episode's target door"
            ),
            conventions=[
                "Handle features: world-frame metres; handle_to_eef_pos = handle_pos - eef_pos; "
                "door_openness in [0, 1] (0 closed, 1 at the hinge limit away from closed); "
                "hinge_direction +1 when the door opens counter-clockwise about world +z.",
                "Target door per episode: "
                + "; ".join(f"{rule} ({n} episodes)" for rule, n in sorted(rules.items()))
                + ". It stays fixed for the whole episode; per-episode choices and replay errors "
                "are in meta/augment_episodes.parquet.",
            ],
            summary=summary,
            figures=figures,
        )
