"""What a feature source is and gives: the ``FeatureSource`` protocol and the columns,
records and card section it returns (the registry is ``pipelines.sources``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import pyarrow as pa

from demoforge.data_cards.card import FeatureDoc
from demoforge.pipelines.machinery.dataset_io import DatasetView


@dataclass
class FeatureColumn:
    """One new feature of one episode. values: (T, d), one row per frame in ``frame_index``
    order, written as ``dtype`` (``float32``, or ``float64`` for a state kept in its source
    dtype); ``names`` the d element names, in column order."""

    values: np.ndarray
    names: list[str]
    doc: FeatureDoc
    dtype: str = "float32"

    @property
    def spec(self) -> dict:
        return {"dtype": self.dtype, "shape": [len(self.names)], "names": list(self.names)}


@dataclass
class EpisodeColumns:
    """What a source gives for one episode: its columns (``{feature key: column}``) and a
    small JSON-able record of per-episode facts (target door, replay error, ...) that goes
    into the per-episode table beside the card."""

    columns: dict[str, FeatureColumn]
    record: dict = field(default_factory=dict)


@dataclass
class CardSection:
    """What a source says on the card about the episodes it augmented."""

    description: str
    conventions: list[str]
    summary: dict[str, str]
    figures: dict


class FeatureSource(Protocol):
    """``name``: the registry key. ``state_keys``: the columns that ``--concat-state`` appends
    to ``observation.state`` and ``--as-environment-state`` writes as
    ``observation.environment_state``, in this order. ``needs_extras``: whether the source reads
    the saved simulator states (``extras/``), so that augment can refuse a dataset without."""

    name: str
    state_keys: tuple[str, ...]
    needs_extras: bool  # reads the episodes' saved simulator states (extras/)

    def parameters(self) -> dict:
        """Every option that changes the output (fingerprint and provenance)."""
        ...

    def episode(self, view: DatasetView, episode: int, frames: pa.Table) -> EpisodeColumns:
        """Columns for ``episode``; ``frames`` are its rows of the source, in frame order."""
        ...

    def check(self, records: list[dict]) -> None:
        """Raise when the episodes' columns cannot share one dataset (called before merging)."""
        ...

    def card(self, records: list[dict]) -> CardSection: ...
