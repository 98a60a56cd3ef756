"""The tracker backends: the only place that lists them (CLI help and errors read it).

A new backend (a learned tracker such as CoTracker3 on a GPU) is one new module with a
``Tracker`` subclass plus one entry here.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import import_module

from demoforge.labelers.tracking.base import Tracker, TrackerError
from demoforge.registry import Registry


@dataclass(frozen=True)
class Backend:
    """Where a backend's ``Tracker`` class lives, and the options it is made with."""

    module: str
    cls: str
    options: dict = field(default_factory=dict)


BACKENDS: Registry[Backend] = Registry("tracker backend", error=TrackerError)
BACKENDS.add(
    "lk",
    Backend("demoforge.labelers.tracking.lk", "LucasKanade"),
    "OpenCV pyramidal Lucas-Kanade, forward-backward check, lost once stays lost",
)
BACKENDS.add(
    "lk-anchored",
    Backend(
        "demoforge.labelers.tracking.lk",
        "LucasKanade",
        {
            "anchor": True,
            "fb_threshold": 0.5,
            "anchor_fb_threshold": 0.3,
            "min_eigen": 0.003,
            "hold_threshold": 4.0,
        },
    ),
    "lk re-tracked from the query frame each frame (less drift, lost points come back); "
    "textureless points held still while their patch still matches (a fixed-camera prior)",
)
BACKENDS.add(
    "dis",
    Backend("demoforge.labelers.tracking.dis", "DenseInverseSearch"),
    "OpenCV DIS dense flow chained frame to frame, bilinear sampling, forward-backward check",
)
DEFAULT_BACKEND = "lk"


def backend_names() -> list[str]:
    return list(BACKENDS)


def describe_backends() -> str:
    """``name: description`` of every backend."""
    return BACKENDS.describe()


def tracker_class(name: str) -> Callable[..., Tracker]:
    """The class of backend ``name``; the error lists the backends."""
    backend = BACKENDS.get(name)
    return getattr(import_module(backend.module), backend.cls)


def make_tracker(name: str, **options) -> Tracker:
    """An instance of backend ``name``: its registry options, then ``options`` (the
    backend's dataclass fields) on top; ``tracker.name`` is the registry name."""
    tracker = tracker_class(name)(**{**BACKENDS.get(name).options, **options})
    tracker.name = name
    return tracker
