"""UniPi's inverse-dynamics model: architecture, training on arrays, save/load, labeling.

The names load on first use (PEP 562), so that ``labelers.idm.settings`` (the training
options, read by the command line) imports without torch."""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "VideoTooShortError": "infer",
    "combine_windows": "infer",
    "label_video": "infer",
    "IDMLoadError": "io",
    "LoadedIDM": "io",
    "load_idm": "io",
    "save_idm": "io",
    "action_metrics": "metrics",
    "IDMConfig": "model",
    "InverseDynamicsModel": "model",
    "Normalisation": "model",
    "build_model": "model",
    "Episode": "train",
    "train_idm": "train",
    "TrainSettings": "settings",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'demoforge.labelers.idm' has no attribute {name!r}")
    return getattr(importlib.import_module(f"demoforge.labelers.idm.{_EXPORTS[name]}"), name)
