"""A feature source from ``demoforge label``'s shard outputs: each episode's predicted
``action`` (and ``action.std`` for an ensemble), so that labels reach the dataset through
augment's feature path like every other per-frame feature."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from demoforge.data_cards.card import FeatureDoc
from demoforge.pipelines.machinery.dataset_io import DatasetError, DatasetView
from demoforge.pipelines.sources.base import CardSection, EpisodeColumns, FeatureColumn

ACTION_STD = "action.std"


@dataclass
class LabelFeatureSource:
    """predictions: ``{episode: path of its item_XXXXXX.npz}`` (``action``, ``std``: (T, A)
    float32 in action units); names: the training dataset's action names, in order."""

    predictions: dict[str, str]
    names: list[str]
    ensemble: int = 1
    name: str = "labels"
    state_keys: tuple[str, ...] = ()
    needs_extras: bool = False

    def parameters(self) -> dict:
        return {"names": list(self.names), "ensemble": self.ensemble}

    def episode(self, view: DatasetView, episode: int, frames: pa.Table) -> EpisodeColumns:
        path = self.predictions.get(str(episode))
        if path is None:
            raise DatasetError(f"{view.root}: episode {episode}: no labels predicted for it")
        with np.load(path) as npz:
            action, std = npz["action"], npz["std"]
        if len(action) != len(frames):
            raise DatasetError(
                f"{path}: episode {episode}: {len(action)} labels for {len(frames)} frames"
            )
        doc = FeatureDoc("action units", "inverse-dynamics model's predicted action")
        columns = {"action": FeatureColumn(action.astype(np.float32), list(self.names), doc)}
        if self.ensemble > 1:
            spread = FeatureDoc("action units", "ensemble standard deviation per dimension")
            std_names = [f"{n}_std" for n in self.names]
            columns[ACTION_STD] = FeatureColumn(std.astype(np.float32), std_names, spread)
        return EpisodeColumns(columns)

    def check(self, records: list[dict]) -> None:
        return None

    def card(self, records: list[dict]) -> CardSection:
        return CardSection(
            description="actions predicted by an inverse-dynamics model",
            conventions=[],
            summary={},
            figures={"episodes labeled": len(records)},
        )
