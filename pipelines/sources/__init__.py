"""Per-episode feature sources for ``demoforge augment``, and their registry.

A feature source turns one episode of a dataset into new per-frame feature columns:
``source.episode(view, episode, frames) -> EpisodeColumns``. ``augment`` does everything generic
around it (shards, writing through lerobot, stats, extras, card). A new source is one module
with a class that follows ``FeatureSource`` (``pipelines.sources.base``) plus one entry in
``FEATURE_SOURCES``. The registry imports each source when it is made, and the sources import
only ``base``: no import cycle.
"""

from __future__ import annotations

from collections.abc import Callable

from demoforge.errors import OptionError
from pipelines.sources.base import FeatureSource


def _handle_source(**options) -> FeatureSource:
    from pipelines.sources.handles import HandleFeatureSource

    return HandleFeatureSource(**options)


def _eef_source(**_options) -> FeatureSource:
    from pipelines.sources.eef import EefFeatureSource

    return EefFeatureSource()


def _tracks_source(**options) -> FeatureSource:
    from pipelines.sources.tracks import TrackFeatureSource

    return TrackFeatureSource(**options)


def _labels_source(**options) -> FeatureSource:
    from pipelines.sources.labels import LabelFeatureSource

    return LabelFeatureSource(**options)


FEATURE_SOURCES: dict[str, Callable[..., FeatureSource]] = {
    "handles": _handle_source,
    "eef": _eef_source,
    "tracks": _tracks_source,
    "labels": _labels_source,
}


def make_feature_source(name: str, **options) -> FeatureSource:
    if name not in FEATURE_SOURCES:
        raise OptionError(f"unknown feature source {name!r}; choose {', '.join(FEATURE_SOURCES)}")
    return FEATURE_SOURCES[name](**options)
