"""A feature source without door information: the end-effector position, copied from the
recorded ``observation.state``. Its one use is the blind arm of an ablation: written with
``--as-environment-state`` it fills LeRobot's environment-state slot with what the policy
already knows, so that a policy that needs that slot (ACT) can be trained without handles."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from demoforge.data_cards.card import FeatureDoc
from demoforge.extractors.state_layout import EEF_POS_NAMES
from demoforge.pipelines.machinery.dataset_io import DatasetError, DatasetView
from demoforge.pipelines.sources.base import CardSection, EpisodeColumns, FeatureColumn
from demoforge.pipelines.sources.handles import recorded_eef

EEF_POS = "observation.eef_pos"


@dataclass
class EefFeatureSource:
    name: str = "eef"
    state_keys: tuple[str, ...] = (EEF_POS,)
    needs_extras: bool = False

    def parameters(self) -> dict:
        return {}

    def episode(self, view: DatasetView, episode: int, frames: pa.Table) -> EpisodeColumns:
        eef = recorded_eef(view, frames)
        if eef is None:
            raise DatasetError(
                f"{view.root}: episode {episode}: observation.state has no {list(EEF_POS_NAMES)}"
            )
        doc = FeatureDoc("m, world frame", "end-effector position, as in observation.state")
        return EpisodeColumns(
            {EEF_POS: FeatureColumn(eef.astype(np.float32), list(EEF_POS_NAMES), doc)}
        )

    def check(self, records: list[dict]) -> None:
        return None

    def card(self, records: list[dict]) -> CardSection:
        return CardSection(
            description="the end-effector position was copied from observation.state (no door information)",
            conventions=["observation.eef_pos repeats observation.state's eef_pos_x/y/z."],
            summary={},
            figures={"episodes augmented": len(records)},
        )
