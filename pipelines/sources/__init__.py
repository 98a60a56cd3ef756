"""Per-episode feature sources for ``demoforge augment``, and their registry.

A feature source turns one episode of a dataset into new per-frame feature columns:
``source.episode(view, episode, frames) -> EpisodeColumns``. ``augment`` does everything generic
around it (shards, writing through lerobot, stats, extras, card). A new source is one module
with a class that follows ``FeatureSource`` (``pipelines.sources.base``) plus one
``FEATURE_SOURCES.add`` call. The registry imports each source when it is made, and the sources import
only ``base``: no import cycle.
"""

from __future__ import annotations

from collections.abc import Callable

from demoforge.pipelines.sources.base import FeatureSource
from demoforge.registry import Registry


def _handle_source(**options) -> FeatureSource:
    from demoforge.pipelines.sources.handles import HandleFeatureSource

    return HandleFeatureSource(**options)


def _eef_source(**_options) -> FeatureSource:
    from demoforge.pipelines.sources.eef import EefFeatureSource

    return EefFeatureSource()


def _tracks_source(**options) -> FeatureSource:
    from demoforge.pipelines.sources.tracks import TrackFeatureSource

    return TrackFeatureSource(**options)


def _labels_source(**options) -> FeatureSource:
    from demoforge.pipelines.sources.labels import LabelFeatureSource

    return LabelFeatureSource(**options)


FEATURE_SOURCES: Registry[Callable[..., FeatureSource]] = Registry("feature source")
FEATURE_SOURCES.add(
    "handles",
    _handle_source,
    "the 11 handle features (handle position, handle-to-eef vector, door openness, handle "
    "x-axis, hinge direction) replayed from the saved MuJoCo states",
)
FEATURE_SOURCES.add("eef", _eef_source, "the recorded end-effector position (a blind baseline)")
FEATURE_SOURCES.add("tracks", _tracks_source, "point tracks written by demoforge track")
FEATURE_SOURCES.add("labels", _labels_source, "IDM action labels (written by demoforge label)")


def make_feature_source(name: str, **options) -> FeatureSource:
    return FEATURE_SOURCES.get(name)(**options)
