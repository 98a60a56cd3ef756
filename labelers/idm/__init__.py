"""UniPi's inverse-dynamics model: architecture, training on arrays, save/load, labeling."""

from labelers.idm.infer import VideoTooShortError, combine_windows, label_video
from labelers.idm.io import IDMLoadError, LoadedIDM, load_idm, save_idm
from labelers.idm.metrics import action_metrics
from labelers.idm.model import IDMConfig, InverseDynamicsModel, Normalisation, build_model
from labelers.idm.train import Episode, TrainSettings, train_idm

__all__ = [
    "Episode",
    "IDMConfig",
    "IDMLoadError",
    "InverseDynamicsModel",
    "LoadedIDM",
    "Normalisation",
    "TrainSettings",
    "VideoTooShortError",
    "action_metrics",
    "build_model",
    "combine_windows",
    "label_video",
    "load_idm",
    "save_idm",
    "train_idm",
]
