"""Labeling: the action of every frame transition of a video, from one model or an ensemble."""

from __future__ import annotations

import cv2
import numpy as np
import torch

from demoforge.errors import DemoforgeError, InputError
from demoforge.labelers.idm.model import IDMConfig, InverseDynamicsModel, snap_discrete


class VideoTooShortError(DemoforgeError, ValueError):
    """A video has too few frames for the model's frame gap."""


def resize_frames(frames: np.ndarray, size: int) -> np.ndarray:
    """frames: (T, H, W, 3) uint8 RGB -> (T, size, size, 3) uint8 (OpenCV area resampling)."""
    if frames.ndim != 4 or frames.shape[-1] != 3:
        raise ValueError(f"frames must be (T, H, W, 3) RGB, got {frames.shape}")
    if frames.shape[1:3] == (size, size):
        return np.ascontiguousarray(frames)
    return np.stack([cv2.resize(f, (size, size), interpolation=cv2.INTER_AREA) for f in frames])


def frames_to_tensor(frames: np.ndarray, device: torch.device) -> torch.Tensor:
    """(T, H, W, 3) uint8 -> (T, 3, H, W) float32 in [0, 1] on ``device``."""
    x = torch.from_numpy(np.ascontiguousarray(frames)).to(device)
    return x.permute(0, 3, 1, 2).float().div_(255.0)


def combine_windows(window_preds: np.ndarray, num_frames: int) -> np.ndarray:
    """Average the predictions that cover each transition.

    window_preds: (W, k, A), W = num_frames - k; row t holds the predicted actions of
    transitions t .. t+k-1 (the ones between frames t and t+k). Returns (num_frames - 1, A):
    transition j is the mean over every window t with t <= j <= t + k - 1 of
    ``window_preds[t, j - t]``. For k = 1 this is ``window_preds[:, 0]``.
    """
    windows, k, dim = window_preds.shape
    if windows != num_frames - k:
        raise ValueError(f"{windows} windows for {num_frames} frames and gap {k}")
    sums = np.zeros((num_frames - 1, dim), dtype=np.float64)
    counts = np.zeros((num_frames - 1, 1), dtype=np.float64)
    for offset in range(k):
        sums[offset : offset + windows] += window_preds[:, offset]
        counts[offset : offset + windows] += 1
    return sums / counts


@torch.no_grad()
def predict_windows(
    model: InverseDynamicsModel,
    cfg: IDMConfig,
    frames: torch.Tensor,
    states: torch.Tensor | None = None,
    batch: int = 256,
) -> torch.Tensor:
    """Normalised predictions (W, k, A) for every window (o_t, o_{t+k}) of one video.

    frames: (T, 3, H, W) float in [0, 1]; states: (T, S) normalised, or None.
    """
    k = cfg.frame_gap
    outs = []
    for start in range(0, len(frames) - k, batch):
        stop = min(start + batch, len(frames) - k)
        pair = torch.cat([frames[start:stop], frames[start + k : stop + k]], dim=1)
        s = (
            None
            if states is None
            else torch.cat([states[start:stop], states[start + k : stop + k]], 1)
        )
        outs.append(model(pair, s)[:, : k * cfg.action_dim])
    return torch.cat(outs).reshape(-1, k, cfg.action_dim)


def label_video(
    models: list[InverseDynamicsModel],
    cfg: IDMConfig,
    frames: np.ndarray,
    states: np.ndarray | None = None,
    device: torch.device | str = "cpu",
    batch: int = 256,
) -> tuple[np.ndarray, np.ndarray]:
    """Predicted actions of one video.

    frames: (T, H, W, 3) uint8 RGB (any size; resized to ``cfg.image_size``); states: (T, S)
    float in ``cfg.state_names`` order when the model uses state. Returns ``(mean, std)``, both
    (T, A) float32 in action units: frame t's action is the one taken between frames t and t+1;
    the last frame has no next frame and repeats the previous transition's prediction. ``std`` is
    the spread (population std) over ensemble members, zeros for a single model.
    """
    k, num_frames = cfg.frame_gap, len(frames)
    if num_frames < k + 1:
        raise VideoTooShortError(
            f"video has {num_frames} frames; frame gap {k} needs at least {k + 1}"
        )
    device = torch.device(device)
    norm = cfg.normalisation
    x = frames_to_tensor(resize_frames(frames, cfg.image_size), device)
    s = None
    if cfg.state_dim:
        if states is None:
            raise InputError(f"this model needs states {cfg.state_names}; none were given")
        s = (
            torch.as_tensor(states, dtype=torch.float32) - torch.tensor(norm.state_mean)
        ) / torch.tensor(norm.state_std)
        s = s.float().to(device)
    mean_a, std_a = np.asarray(norm.action_mean), np.asarray(norm.action_std)
    members = []
    for model in models:
        model.eval()
        windows = predict_windows(model, cfg, x, s, batch).cpu().numpy()
        members.append(combine_windows(windows, num_frames) * std_a + mean_a)
    stacked = np.stack(members)
    mean, std = stacked.mean(axis=0), stacked.std(axis=0)
    mean = snap_discrete(np.concatenate([mean, mean[-1:]]), cfg).astype(np.float32)
    std = np.concatenate([std, std[-1:]]).astype(np.float32)
    return mean, std


@torch.no_grad()
def predict_motion(
    models: list[InverseDynamicsModel],
    cfg: IDMConfig,
    first: np.ndarray,
    second: np.ndarray,
    device: torch.device | str = "cpu",
) -> tuple[np.ndarray, np.ndarray]:
    """A motion IDM's reading of pairs of frames (``cfg.motion_span`` > 0, frames only).

    first, second: (B, H, W, 3) uint8 RGB (any size), pair i = (first[i], second[i]).
    Returns ``(motion, actions)``: (B, 6) float64, the members' mean end-effector motion from
    each first frame to its second (position change m, rotation vector rad, world frame; see
    ``labelers.idm.pose.relative_motion``), and (B, A) float64, the mean of their first
    predicted actions (discrete dimensions snapped).
    """
    if not cfg.motion_dim or cfg.state_dim:
        raise InputError("predict_motion needs a frames-only IDM trained with motion targets")
    device = torch.device(device)
    a = frames_to_tensor(resize_frames(first, cfg.image_size), device)
    b = frames_to_tensor(resize_frames(second, cfg.image_size), device)
    norm, width = cfg.normalisation, cfg.frame_gap * cfg.action_dim
    outs = []
    for model in models:
        model.eval()
        outs.append(model(torch.cat([a, b], dim=1)).cpu().numpy().astype(np.float64))
    out = np.mean(outs, axis=0)
    motion = out[:, width:] * np.asarray(norm.motion_std) + np.asarray(norm.motion_mean)
    actions = out[:, : cfg.action_dim] * np.asarray(norm.action_std) + np.asarray(norm.action_mean)
    return motion, snap_discrete(actions, cfg)
