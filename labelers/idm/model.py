"""UniPi's inverse-dynamics model (UniPi, appendix A.2), in plain torch.

Two RGB frames (o_t, o_{t+k}) stacked on the channel axis, a 3x3 convolution, three residual
blocks of 3x3 convolutions, mean-pooling over every pixel, and an MLP with one hidden layer of
128 units. With a frame gap ``k`` the model predicts the ``k`` actions a_t .. a_{t+k-1} taken
between its two frames (``k * action_dim`` outputs; exactly ``action_dim`` for ``k = 1``).
A model trained with motion targets (``motion_span`` > 0) also predicts the end-effector motion
from its first frame to its second (``MOTION_DIM`` more outputs), learned on pairs of frames up
to ``motion_span`` apart in either order, so that it must read the motion and not the phase of
the task: ``label score --follow`` steers the live robot by it toward the video.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
import torch
from torch import nn

from demoforge.errors import InputError, OptionError
from demoforge.labelers.idm.settings import FRAME_INPUTS, POOLINGS

CONFIG_VERSION = 1
# observation.state's end-effector pose (m, quaternion x y z w), whose motion a model learns
POSE_NAMES = [f"eef_pos_{a}" for a in "xyz"] + [f"eef_quat_{a}" for a in "xyzw"]
MOTION_DIM = 6  # position change (m) then rotation vector (rad), world frame
DIFFERENCE_GAIN = 4.0  # frames_input "difference": o_{t+k} - o_t scaled toward the pair's range


@dataclass
class Normalisation:
    """Per-dimension mean and std of the training set: actions (A,), states (S,) and
    end-effector motions (6,), the last two empty when unused."""

    action_mean: list[float]
    action_std: list[float]
    state_mean: list[float] = field(default_factory=list)
    state_std: list[float] = field(default_factory=list)
    motion_mean: list[float] = field(default_factory=list)
    motion_std: list[float] = field(default_factory=list)

    @classmethod
    def from_arrays(
        cls,
        actions: np.ndarray,
        states: np.ndarray | None = None,
        motions: np.ndarray | None = None,
    ) -> Normalisation:
        """actions: (N, A), states: (N, S) or None, motions: (M, 6) or None, float; std
        floored at 1e-6."""

        def stats(x: np.ndarray | None) -> tuple[list[float], list[float]]:
            if x is None:
                return [], []
            x = np.asarray(x, dtype=np.float64)
            return x.mean(axis=0).tolist(), np.maximum(x.std(axis=0), 1e-6).tolist()

        return cls(*stats(actions), *stats(states), *stats(motions))


MIN_IMAGE_SIZE = 8  # idm train --image-size's minimum


@dataclass
class IDMConfig:
    """Everything needed to rebuild a model and feed it the right inputs.

    image_size: frames are resized to (image_size, image_size) RGB before the model.
    frame_gap: k, the model sees (o_t, o_{t+k}). state_names: empty = frames only.
    motion_span: 0, or the largest frame gap of the pairs whose end-effector motion the model
    also learns (see the module docstring).
    pooling: ``mean`` (UniPi: every pixel's features averaged, which keeps what is seen but not
    where) or ``keypoints`` (also a spatial softmax per channel, as robomimic's visual encoders:
    the expected image x, y of each feature, which is where things are).
    frames_input: ``pair`` (both frames, UniPi) or ``difference`` (only o_{t+k} - o_t: the
    motion without the view, so that the phase of the task cannot be read from the first frame).
    """

    action_names: list[str]
    camera: str
    image_size: int = 32
    frame_gap: int = 1
    channels: int = 32
    hidden: int = 128
    residual_blocks: int = 3
    state_names: list[str] = field(default_factory=list)
    motion_span: int = 0
    pooling: str = "mean"
    frames_input: str = "pair"
    normalisation: Normalisation | None = None
    ensemble: int = 1
    # action name -> the (at most 2) values it takes in training, e.g. a gripper's -1 / +1:
    # its labels are snapped to the nearest of them
    discrete_actions: dict[str, list[float]] = field(default_factory=dict)
    version: int = CONFIG_VERSION

    @property
    def action_dim(self) -> int:
        return len(self.action_names)

    @property
    def state_dim(self) -> int:
        return len(self.state_names)

    @property
    def motion_dim(self) -> int:
        return MOTION_DIM if self.motion_span else 0

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, raw: dict) -> IDMConfig:
        raw = dict(raw)
        norm = raw.pop("normalisation", None)
        known = set(cls.__dataclass_fields__)
        unknown = sorted(set(raw) - known)
        if unknown:
            raise InputError(f"unknown IDM config fields {unknown}")
        cfg = cls(**raw, normalisation=Normalisation(**norm) if norm else None)
        if cfg.version != CONFIG_VERSION:
            raise InputError(f"IDM config version {cfg.version}, this code reads {CONFIG_VERSION}")
        cfg.check_sizes()
        cfg.check_normalisation()
        if cfg.pooling not in POOLINGS:
            raise InputError(f"pooling {cfg.pooling!r}: must be one of {list(POOLINGS)}")
        if cfg.frames_input not in FRAME_INPUTS:
            raise InputError(
                f"frames_input {cfg.frames_input!r}: must be one of {list(FRAME_INPUTS)}"
            )
        return cfg

    def check_normalisation(self) -> None:
        """Finite means and finite positive stds, as many as the actions and states (motion
        statistics exist only once a motion model is trained), and discrete action values
        that are finite, of named actions: a hand-edited config.json may hold others."""
        norm = self.normalisation
        if norm is not None:
            sizes = {"action": (self.action_dim,), "state": (self.state_dim,)}
            sizes["motion"] = (0, self.motion_dim)
            for what, allowed in sizes.items():
                mean, std = getattr(norm, f"{what}_mean"), getattr(norm, f"{what}_std")
                if len(mean) not in allowed or len(std) != len(mean):
                    raise InputError(f"normalisation {what}_mean/std: {allowed[-1]} values each")
                finite = np.isfinite(mean).all() and np.isfinite(std).all()
                if not finite or min(std, default=1.0) <= 0:
                    raise InputError(f"normalisation {what}: means finite, stds finite and > 0")
        for name, values in self.discrete_actions.items():
            if name not in self.action_names or not values or not np.isfinite(values).all():
                raise InputError(
                    f"discrete_actions {name!r}: must name an action and list finite values"
                )

    def check_sizes(self) -> None:
        """The sizes ``idm train`` accepts (a hand-edited config.json may hold others)."""
        lows = {"image_size": MIN_IMAGE_SIZE, "frame_gap": 1, "channels": 1, "hidden": 1}
        lows |= {"ensemble": 1, "residual_blocks": 0, "motion_span": 0}
        for name, low in lows.items():
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise InputError(f"{name} {value!r}: must be an integer >= {low} (as idm train)")


def discrete_action_values(actions: np.ndarray, names: list[str]) -> dict[str, list[float]]:
    """actions: (N, A) training actions, columns in ``names`` order. The dimensions that take
    exactly two distinct values (a binary command such as a gripper's open / close), with
    those values ascending."""
    out = {}
    for i, name in enumerate(names):
        values = np.unique(np.asarray(actions[:, i], dtype=np.float64))
        if len(values) == 2:
            out[name] = values.tolist()
    return out


def snap_discrete(actions: np.ndarray, cfg: IDMConfig) -> np.ndarray:
    """actions: (T, A) predicted actions in ``cfg.action_names`` order. A copy in which each
    dimension of ``cfg.discrete_actions`` holds the nearest of its training values."""
    out = np.array(actions, copy=True)
    for name, values in cfg.discrete_actions.items():
        i, v = cfg.action_names.index(name), np.asarray(values, dtype=out.dtype)
        out[:, i] = v[np.abs(out[:, i : i + 1] - v[None, :]).argmin(axis=1)]
    return out


class ResidualBlock(nn.Module):
    """x + conv3x3(relu(conv3x3(x))), then ReLU; channels and resolution unchanged."""

    def __init__(self, channels: int):
        super().__init__()
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=1)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=1)
        self.act = nn.ReLU()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(x + self.conv2(self.act(self.conv1(x))))


def spatial_softmax(features: torch.Tensor) -> torch.Tensor:
    """features: (B, C, H, W). Returns (B, 2C): per channel, the expected x then y (in
    [-1, 1], left/top to right/bottom) under the softmax of that channel over its pixels."""
    b, c, h, w = features.shape
    weights = torch.softmax(features.reshape(b, c, h * w), dim=-1).reshape(b, c, h, w)
    xs = torch.linspace(-1.0, 1.0, w, device=features.device, dtype=features.dtype)
    ys = torch.linspace(-1.0, 1.0, h, device=features.device, dtype=features.dtype)
    x = (weights.sum(dim=2) * xs).sum(dim=-1)
    y = (weights.sum(dim=3) * ys).sum(dim=-1)
    return torch.cat([x, y], dim=1)


class InverseDynamicsModel(nn.Module):
    """UniPi IDM. Input frames (B, 6, H, W) float in [0, 1] (o_t RGB then o_{t+k} RGB; with
    ``frames_input`` "difference" only their difference reaches the convolutions),
    optional states (B, 2*S) normalised; output (B, k*A + M) normalised actions, then (with
    motion targets, M = 6) the normalised end-effector motion from the first frame to the
    second."""

    def __init__(self, cfg: IDMConfig):
        super().__init__()
        self.difference = cfg.frames_input == "difference"
        self.stem = nn.Conv2d(3 if self.difference else 6, cfg.channels, 3, padding=1)
        self.blocks = nn.Sequential(
            *[ResidualBlock(cfg.channels) for _ in range(cfg.residual_blocks)]
        )
        self.keypoints = cfg.pooling == "keypoints"
        pooled = cfg.channels * (3 if self.keypoints else 1)
        self.head = nn.Sequential(
            nn.Linear(pooled + 2 * cfg.state_dim, cfg.hidden),
            nn.ReLU(),
            nn.Linear(cfg.hidden, cfg.frame_gap * cfg.action_dim + cfg.motion_dim),
        )

    def forward(self, frames: torch.Tensor, states: torch.Tensor | None = None) -> torch.Tensor:
        if self.difference:  # motion of one step: a few hundredths of the [0, 1] range
            frames = (frames[:, 3:] - frames[:, :3]) * DIFFERENCE_GAIN
        else:
            frames = frames - 0.5
        x = self.blocks(torch.relu(self.stem(frames)))
        pooled = x.mean(dim=(2, 3))
        if self.keypoints:
            pooled = torch.cat([pooled, spatial_softmax(x)], dim=1)
        if states is not None:
            pooled = torch.cat([pooled, states], dim=1)
        return self.head(pooled)


def build_model(cfg: IDMConfig, seed: int | None = None) -> InverseDynamicsModel:
    """A freshly initialised model; ``seed`` makes the initialisation reproducible."""
    if seed is None:
        return InverseDynamicsModel(cfg)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return InverseDynamicsModel(cfg)


def resolve_device(name: str) -> torch.device:
    """``auto`` picks CUDA when present, else the CPU; ``cpu``/``cuda`` as given."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name not in ("cpu", "cuda"):
        raise OptionError(f"unknown device {name!r}; use auto, cpu or cuda")
    if name == "cuda" and not torch.cuda.is_available():
        raise OptionError("--device cuda: no CUDA device is available")
    return torch.device(name)
