"""The tracker backends: the only place that lists them (CLI help and errors read it).

A new backend (a learned tracker such as CoTracker3 on a GPU) is one new module with a
``Tracker`` subclass plus one entry here.
"""

from __future__ import annotations

from collections.abc import Callable
from importlib import import_module

from labelers.tracking.base import Tracker, TrackerError

# name -> (module, class, default options, one-line description)
BACKENDS: dict[str, tuple[str, str, dict, str]] = {
    "lk": (
        "labelers.tracking.lk",
        "LucasKanade",
        {},
        "OpenCV pyramidal Lucas-Kanade, forward-backward check, lost once stays lost",
    ),
    "lk-anchored": (
        "labelers.tracking.lk",
        "LucasKanade",
        {
            "anchor": True,
            "fb_threshold": 0.5,
            "anchor_fb_threshold": 0.3,
            "min_eigen": 0.003,
            "hold_threshold": 4.0,
        },
        "lk re-tracked from the query frame each frame (less drift, lost points come back); "
        "textureless points held still while their patch still matches (a fixed-camera prior)",
    ),
    "dis": (
        "labelers.tracking.dis",
        "DenseInverseSearch",
        {},
        "OpenCV DIS dense flow chained frame to frame, bilinear sampling, forward-backward check",
    ),
}
DEFAULT_BACKEND = "lk"


def backend_names() -> list[str]:
    return list(BACKENDS)


def describe_backends() -> str:
    """One line per backend, ``name: description``."""
    return "; ".join(f"{name}: {desc}" for name, (_, _, _, desc) in BACKENDS.items())


def tracker_class(name: str) -> Callable[..., Tracker]:
    """The class of backend ``name``; the error lists the backends."""
    if name not in BACKENDS:
        raise TrackerError(f"unknown tracker backend {name!r}; available: {', '.join(BACKENDS)}")
    module, cls, _, _ = BACKENDS[name]
    return getattr(import_module(module), cls)


def make_tracker(name: str, **options) -> Tracker:
    """An instance of backend ``name``: its registry options, then ``options`` (the
    backend's dataclass fields) on top; ``tracker.name`` is the registry name."""
    tracker = tracker_class(name)(**{**BACKENDS[name][2], **options})
    tracker.name = name
    return tracker
