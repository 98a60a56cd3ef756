"""Training the IDM on episodes that have actions: MSE on normalised actions, Adam, gradient
norm clipped at 1, linear warm-up, validation on held-out episodes, best checkpoint kept."""

from __future__ import annotations

import copy
import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from demoforge.errors import InputError
from demoforge.labelers.idm.infer import frames_to_tensor, label_video, resize_frames
from demoforge.labelers.idm.metrics import action_metrics
from demoforge.labelers.idm.model import (
    IDMConfig,
    InverseDynamicsModel,
    Normalisation,
    build_model,
    discrete_action_values,
    resolve_device,
)
from demoforge.labelers.idm.settings import TrainSettings


@dataclass
class Episode:
    """One episode for training or validation.

    frames: (T, H, W, 3) uint8 RGB; actions: (T, A) float32 in action units, row t the
    action taken at frame t; states: (T, S) float32 or None; poses: (T, 7) float32 end-effector
    poses (``POSE_NAMES``: position m, quaternion x y z w) or None.
    """

    index: int
    frames: np.ndarray
    actions: np.ndarray
    states: np.ndarray | None = None
    poses: np.ndarray | None = None


@dataclass
class TrainResult:
    """The best state of each ensemble member, the metrics and the log."""

    state_dicts: list[dict[str, torch.Tensor]]
    metrics: dict
    log: list[dict] = field(default_factory=list)


def motion_pairs(ep: Episode, span: int, gaps: tuple[int, ...] | None = None) -> tuple:
    """Every pair of frames (a, b) of ``ep`` with 1 <= |b - a| <= ``span`` (or, given
    ``gaps``, with b - a in ``gaps``) and the end-effector motion between them. Returns
    ``(a, b, motion)``: (P,) int64 frame indices and (P, 6) float64 (``relative_motion``)."""
    from demoforge.labelers.idm.pose import relative_motion

    n = len(ep.frames)
    offsets = gaps or [g for g in range(-span, span + 1) if g]
    a = np.concatenate([np.arange(max(0, -g), min(n, n - g)) for g in offsets])
    b = np.concatenate([np.arange(max(0, -g), min(n, n - g)) + g for g in offsets])
    return a, b, relative_motion(ep.poses[a], ep.poses[b])


class _Windows:
    """Every training window (o_t, o_{t+k}) of every episode, as tensors on one device, and
    with motion targets every pair of ``motion_pairs``."""

    def __init__(self, episodes: list[Episode], cfg: IDMConfig, device: torch.device):
        k, norm = cfg.frame_gap, cfg.normalisation
        frames, first, targets, states = [], [], [], []
        pairs_a, pairs_b, motions = [], [], []
        offset = 0
        for ep in episodes:
            n = len(ep.frames)
            frames.append(frames_to_tensor(resize_frames(ep.frames, cfg.image_size), device))
            first.append(np.arange(n - k) + offset)
            acts = (ep.actions - np.asarray(norm.action_mean)) / np.asarray(norm.action_std)
            targets.append(np.stack([acts[t : t + k].reshape(-1) for t in range(n - k)]))
            if cfg.motion_span:
                a, b, motion = motion_pairs(ep, cfg.motion_span)
                pairs_a.append(a + offset)
                pairs_b.append(b + offset)
                motions.append((motion - norm.motion_mean) / np.asarray(norm.motion_std))
            if cfg.state_dim:
                st = (ep.states - np.asarray(norm.state_mean)) / np.asarray(norm.state_std)
                states.append(torch.as_tensor(st, dtype=torch.float32, device=device))
            offset += n
        self.frames = torch.cat(frames)
        self.first = torch.as_tensor(np.concatenate(first), device=device)
        self.targets = torch.as_tensor(np.concatenate(targets), dtype=torch.float32, device=device)
        self.states = torch.cat(states) if states else None
        self.k = k
        if motions:
            self.pairs = torch.as_tensor(
                np.stack([np.concatenate(pairs_a), np.concatenate(pairs_b)])
            )
            self.motions = torch.as_tensor(np.concatenate(motions), dtype=torch.float32)

    def __len__(self) -> int:
        return len(self.first)

    def batch(self, rows: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor]:
        a, b = self.first[rows], self.first[rows] + self.k
        pair = torch.cat([self.frames[a], self.frames[b]], dim=1)
        states = None if self.states is None else torch.cat([self.states[a], self.states[b]], 1)
        return pair, states, self.targets[rows]

    def motion_batch(self, size: int, generator: torch.Generator) -> tuple:
        """``size`` random motion pairs (B, 6, H, W) and their normalised motions (B, 6)."""
        rows = torch.randint(self.motions.shape[0], (size,), generator=generator)
        a, b = self.pairs[0, rows], self.pairs[1, rows]
        device = self.frames.device
        pair = torch.cat([self.frames[a.to(device)], self.frames[b.to(device)]], dim=1)
        return pair, self.motions[rows].to(device)


def random_shift(pairs: torch.Tensor, pad: int, generator: torch.Generator) -> torch.Tensor:
    """DrQ's augmentation: each (B, C, H, W) pair edge-padded by ``pad`` px and cropped back to
    H x W at a random offset, the same offset for both frames of a pair (their difference, the
    motion, is kept). ``pad`` 0 returns ``pairs``."""
    if pad == 0:
        return pairs
    b, _, h, w = pairs.shape
    padded = torch.nn.functional.pad(pairs, (pad, pad, pad, pad), mode="replicate")
    dy, dx = torch.randint(0, 2 * pad + 1, (2, b), generator=generator).tolist()
    crops = [
        padded[i, :, y : y + h, x : x + w] for i, (y, x) in enumerate(zip(dy, dx, strict=True))
    ]
    return torch.stack(crops)


def color_jitter(pairs: torch.Tensor, strength: float, generator: torch.Generator) -> torch.Tensor:
    """Colour jitter of (B, 3F, H, W) pairs of F RGB frames in [0, 1]: per pair a brightness
    gain, a contrast gain about the pair's mean and one gain per colour channel, each drawn
    from U(1 - ``strength``, 1 + ``strength``) and applied alike to every frame of the pair
    (their difference, the motion, is only rescaled); clamped to [0, 1]. ``strength`` 0
    returns ``pairs``."""
    if strength == 0:
        return pairs
    b, c, h, w = pairs.shape
    frames = pairs.view(b, c // 3, 3, h, w)
    gains = 1 + strength * (2 * torch.rand(2, b, generator=generator) - 1)
    channel = 1 + strength * (2 * torch.rand(b, 1, 3, 1, 1, generator=generator) - 1)
    brightness, contrast = gains[0].view(b, 1, 1, 1, 1), gains[1].view(b, 1, 1, 1, 1)
    mean = frames.mean(dim=(1, 2, 3, 4), keepdim=True)
    jittered = (frames - mean) * contrast + mean
    jittered = jittered * brightness * channel.to(pairs.device)
    return jittered.clamp_(0, 1).view(b, c, h, w)


def augment_pairs(
    pairs: torch.Tensor, settings: TrainSettings, generator: torch.Generator
) -> torch.Tensor:
    """``settings``' augmentations of (B, C, H, W) pairs: the random shift, then colour jitter."""
    return color_jitter(random_shift(pairs, settings.shift, generator), settings.jitter, generator)


def validate(
    models: list[InverseDynamicsModel],
    cfg: IDMConfig,
    episodes: list[Episode],
    device: torch.device,
) -> dict:
    """Metrics (see ``action_metrics``) of the models' (mean) labels of every transition of
    ``episodes`` (each episode's last frame, which has no next frame, is left out)."""
    predicted, true = [], []
    for ep in episodes:
        mean, _ = label_video(models, cfg, ep.frames, ep.states, device)
        predicted.append(mean[:-1])
        true.append(ep.actions[:-1])
    metrics = action_metrics(np.concatenate(predicted), np.concatenate(true), cfg.action_names)
    if cfg.motion_span:
        metrics["motion"] = {
            f"gap_{gap}": validate_motion(models, cfg, episodes, gap, device)
            for gap in sorted({min(2, cfg.motion_span), cfg.motion_span})
        }
    return metrics


def validate_motion(
    models: list[InverseDynamicsModel],
    cfg: IDMConfig,
    episodes: list[Episode],
    gap: int,
    device: torch.device,
) -> dict[str, float]:
    """``motion_errors`` of the motion read between every pair of frames ``gap`` apart."""
    from demoforge.labelers.idm.infer import predict_motion
    from demoforge.labelers.idm.pose import motion_errors

    predicted, true = [], []
    for ep in episodes:
        a, b, motion = motion_pairs(ep, cfg.motion_span, gaps=(gap,))
        predicted.append(predict_motion(models, cfg, ep.frames[a], ep.frames[b], device)[0])
        true.append(motion)
    return motion_errors(np.concatenate(predicted), np.concatenate(true))


def _check_episodes(episodes: list[Episode], cfg: IDMConfig, what: str) -> None:
    if not episodes:
        raise InputError(f"no {what} episodes")
    for ep in episodes:
        if len(ep.frames) != len(ep.actions):
            raise InputError(
                f"{what} episode {ep.index}: {len(ep.frames)} frames but {len(ep.actions)} actions"
            )
        if len(ep.frames) < cfg.frame_gap + 1:
            raise InputError(
                f"{what} episode {ep.index}: {len(ep.frames)} frames; frame gap "
                f"{cfg.frame_gap} needs at least {cfg.frame_gap + 1}"
            )
        if ep.actions.shape[1] != cfg.action_dim:
            raise InputError(
                f"{what} episode {ep.index}: actions have {ep.actions.shape[1]} dims, "
                f"config names {cfg.action_dim}"
            )
        if cfg.state_dim and (ep.states is None or ep.states.shape[1] != cfg.state_dim):
            raise InputError(f"{what} episode {ep.index}: needs {cfg.state_dim}-d states")
        if cfg.motion_span and (ep.poses is None or ep.poses.shape != (len(ep.frames), 7)):
            raise InputError(f"{what} episode {ep.index}: needs an end-effector pose per frame")


def fit_normalisation(cfg: IDMConfig, train: list[Episode]) -> IDMConfig:
    """``cfg`` with the training set's action (and state, motion) mean and std."""
    actions = np.concatenate([ep.actions for ep in train])
    states = np.concatenate([ep.states for ep in train]) if cfg.state_dim else None
    motions = None
    if cfg.motion_span:
        motions = np.concatenate([motion_pairs(ep, cfg.motion_span)[2] for ep in train])
    return dataclasses.replace(
        cfg,
        normalisation=Normalisation.from_arrays(actions, states, motions),
        discrete_actions=discrete_action_values(actions, cfg.action_names),
    )


def train_member(
    cfg: IDMConfig,
    windows: _Windows,
    val: list[Episode],
    settings: TrainSettings,
    seed: int,
    on_step: Callable[[dict], None] | None = None,
) -> tuple[dict[str, torch.Tensor], dict, list[dict]]:
    """Train one model; returns its best state (lowest validation MSE), that state's
    validation metrics and the log rows."""
    device = resolve_device(settings.device)
    model = build_model(cfg, seed).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=settings.lr)
    warmup = max(1, settings.warmup_steps)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: min(1.0, (s + 1) / warmup))
    gen = torch.Generator(device="cpu").manual_seed(seed)
    best_state, best, log = None, None, []
    start = time.perf_counter()
    for step in range(1, settings.steps + 1):
        loss = _batch_loss(model, cfg, windows, settings, gen)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), settings.grad_clip)
        opt.step()
        sched.step()
        row = {
            "seed": seed,
            "step": step,
            "loss": float(loss.detach()),
            "lr": sched.get_last_lr()[0],
        }
        if step % settings.val_every == 0 or step == settings.steps:
            metrics = validate([model], cfg, val, device)
            model.train()
            row.update(
                val_mse=metrics["mse_mean"],
                val_r2=metrics["r2"],
                time_s=time.perf_counter() - start,
            )
            for gap, errors in metrics.get("motion", {}).items():
                row[f"val_motion_error_m/{gap}"] = errors["position_error_mean_m"]
            if best is None or metrics["mse_mean"] < best["mse_mean"]:
                best, best_state = {**metrics, "step": step}, copy.deepcopy(model.state_dict())
            log.append(row)
        if on_step:
            on_step(row)
    return {k: v.cpu() for k, v in best_state.items()}, best, log


def _batch_loss(
    model: InverseDynamicsModel,
    cfg: IDMConfig,
    windows: _Windows,
    settings: TrainSettings,
    gen: torch.Generator,
) -> torch.Tensor:
    """MSE of one random batch: actions of windows (o_t, o_{t+k}); with motion targets, half
    the batch is motion pairs instead, and the loss is the mean of the two MSEs."""
    device = windows.frames.device
    motion = settings.batch // 2 if cfg.motion_span else 0
    rows = torch.randint(len(windows), (settings.batch - motion,), generator=gen).to(device)
    frames, states, target = windows.batch(rows)
    width = cfg.frame_gap * cfg.action_dim
    if not motion:
        out = model(augment_pairs(frames, settings, gen), states)
        return torch.nn.functional.mse_loss(out[:, :width], target)
    pairs, motions = windows.motion_batch(motion, gen)
    out = model(augment_pairs(torch.cat([frames, pairs]), settings, gen))
    n = len(rows)
    action_loss = torch.nn.functional.mse_loss(out[:n, :width], target)
    return (action_loss + torch.nn.functional.mse_loss(out[n:, width:], motions)) / 2


def train_idm(
    cfg: IDMConfig,
    train: list[Episode],
    val: list[Episode],
    settings: TrainSettings,
    on_step: Callable[[dict], None] | None = None,
) -> tuple[IDMConfig, TrainResult]:
    """Fit the normalisation on ``train``, train ``settings.ensemble`` members (seeds
    ``seed``, ``seed + 1``, ...) and score the ensemble on ``val``.

    Returned metrics: ``members`` (each member's best validation metrics), ``ensemble`` (the
    members' mean prediction on ``val``) and ``constant_mean`` (predicting the training mean
    for every frame: the baseline any useful model beats).
    """
    _check_episodes(train, cfg, "training")
    _check_episodes(val, cfg, "validation")
    cfg = fit_normalisation(cfg, train)
    cfg = dataclasses.replace(cfg, ensemble=settings.ensemble)
    device = resolve_device(settings.device)
    windows = _Windows(train, cfg, device)
    states, members, log = [], [], []
    for i in range(settings.ensemble):
        state, best, rows = train_member(cfg, windows, val, settings, settings.seed + i, on_step)
        states.append(state)
        members.append(best)
        log += rows
    models = [load_state(cfg, s, device) for s in states]
    true_all = np.concatenate([ep.actions[:-1] for ep in val])
    constant = np.broadcast_to(np.asarray(cfg.normalisation.action_mean), true_all.shape)
    metrics = {
        "ensemble": validate(models, cfg, val, device),
        "members": members,
        "constant_mean": action_metrics(constant, true_all, cfg.action_names),
        "train_episodes": [ep.index for ep in train],
        "val_episodes": [ep.index for ep in val],
        "train_windows": len(windows),
        "device": str(device),
    }
    return cfg, TrainResult(states, metrics, log)


def load_state(
    cfg: IDMConfig, state: dict[str, torch.Tensor], device: torch.device | str = "cpu"
) -> InverseDynamicsModel:
    model = InverseDynamicsModel(cfg)
    model.load_state_dict(state, strict=True)
    return model.to(device).eval()
