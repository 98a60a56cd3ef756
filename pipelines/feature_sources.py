"""Per-episode feature sources for ``demoforge augment``, and their registry.

A feature source turns one episode of a dataset into new per-frame feature columns:
``source.episode(view, episode, frames) -> EpisodeColumns``. ``augment`` does everything generic
around it (shards, writing through lerobot, stats, extras, card). A new source is one module
with a class that follows ``FeatureSource`` plus one entry in ``FEATURE_SOURCES``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import pyarrow as pa

from data_cards.card import FeatureDoc
from pipelines.dataset_io import DatasetView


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


def _handle_source(**options) -> FeatureSource:
    from pipelines.handle_source import HandleFeatureSource

    return HandleFeatureSource(**options)


def _eef_source(**_options) -> FeatureSource:
    from pipelines.eef_source import EefFeatureSource

    return EefFeatureSource()


def _tracks_source(**options) -> FeatureSource:
    from pipelines.tracks_source import TrackFeatureSource

    return TrackFeatureSource(**options)


def _labels_source(**options) -> FeatureSource:
    from pipelines.labels_source import LabelFeatureSource

    return LabelFeatureSource(**options)


FEATURE_SOURCES: dict[str, Callable[..., FeatureSource]] = {
    "handles": _handle_source,
    "eef": _eef_source,
    "tracks": _tracks_source,
    "labels": _labels_source,
}


def make_feature_source(name: str, **options) -> FeatureSource:
    if name not in FEATURE_SOURCES:
        raise ValueError(f"unknown feature source {name!r}; choose {', '.join(FEATURE_SOURCES)}")
    return FEATURE_SOURCES[name](**options)
