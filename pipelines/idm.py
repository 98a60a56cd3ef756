"""``demoforge idm train``: train UniPi's inverse-dynamics model on the episodes of a dataset
that have actions, validate on held-out episodes and write a model folder (see
``labelers.idm.io``) atomically."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from demoforge.errors import OptionError
from demoforge.labelers.idm.settings import FRAME_INPUTS, POOLINGS, TrainSettings
from demoforge.options import EPISODES, input_path, option, output_path, render_episode_spec

if TYPE_CHECKING:
    from demoforge.labelers.idm import Episode
from demoforge.pipelines.machinery.atomic import atomic_output_dir
from demoforge.pipelines.machinery.dataset_io import (
    DatasetError,
    DatasetView,
    open_dataset,
    read_video_frames,
)
from demoforge.pipelines.machinery.guard import guarded
from demoforge.pipelines.machinery.memory import check_memory, max_memory_option

CAMERA_PREFIX = "observation.images."


@dataclass
class IDMTrainConfig:
    dataset: Path = input_path(help="LeRobot dataset with actions and video.", positional=True)
    out: Path = output_path(help="Model folder to write (must not exist).", positional=True)
    camera: str | None = option(None, "Camera to learn from (default: the only one).")
    frame_gap: int = option(1, "k: the model sees (o_t, o_t+k).", minimum=1)
    val_episodes: list[int] | None = option(
        None,
        "Held-out validation episodes among them, e.g. 16-19 (default: the last 20%).",
        codec=EPISODES,
    )
    image_size: int = option(32, "Frames are resized to this square.", minimum=8)
    channels: int = option(32, "Convolution channels.", minimum=1)
    with_state: bool = option(False, "Also feed observation.state of both frames.")
    pooling: str = option(
        "mean",
        "How image features are pooled: mean (UniPi) or keypoints (mean and a spatial softmax, "
        "which keeps where things are: use it with --motion-span).",
        choices=lambda: POOLINGS,
    )
    frames_input: str = option(
        "pair",
        "What the model sees of its two frames: pair (both, UniPi) or difference (only "
        "o_{t+k} - o_t, the motion without the view, so it cannot read the task's phase from "
        "the first frame).",
        choices=lambda: FRAME_INPUTS,
    )
    motion_span: int = option(
        0,
        "Also learn the end-effector motion (from observation.state) between two frames up to "
        "N apart, either way: what label score --follow steers by (0: none).",
        minimum=0,
    )
    settings: TrainSettings = field(default_factory=TrainSettings)
    episodes: list[int] | None = option(  # None: every episode
        None,
        "Episodes to learn from, e.g. 0-17 (default: all); leave failed or action-free ones "
        "out here.",
        codec=EPISODES,
    )
    max_memory: int | None = max_memory_option()  # bytes; default: half of the machine's RAM
    threads: int = option(0, "torch CPU threads (0: torch's default).", minimum=0, execution=True)

    def __post_init__(self) -> None:
        if self.motion_span and self.with_state:  # a followed video has no state to feed
            raise OptionError("--motion-span is for frames-only models: drop --with-state")


def pick_camera(view: DatasetView, camera: str | None) -> str:
    """The camera name (without ``observation.images.``); the only one when not given."""
    cameras = [k.removeprefix(CAMERA_PREFIX) for k in view.video_keys]
    if not cameras:
        option = f"--camera {camera}: " if camera is not None else ""
        raise DatasetError(f"{view.root}: {option}the dataset has no cameras (no video features)")
    if camera is None:
        if len(cameras) != 1:
            raise DatasetError(f"{view.root}: choose --camera among {cameras}")
        return cameras[0]
    if camera not in cameras:
        raise DatasetError(f"{view.root}: no camera {camera!r}; the dataset has {cameras}")
    return camera


def episode_frames(view: DatasetView, episode: int, camera: str, size: int) -> np.ndarray:
    """(T, size, size, 3) uint8 frames of one episode's camera video; the frame count must
    match the episode length."""
    ep = view.episode(episode)
    path, start, stop = ep.videos[CAMERA_PREFIX + camera]
    frames = read_video_frames(path, start, stop, episode=episode)
    if len(frames) != ep.length:
        raise DatasetError(
            f"{path}: episode {episode}: {len(frames)} video frames, metadata says {ep.length}"
        )
    from demoforge.labelers.idm.infer import resize_frames

    return resize_frames(frames, size)


def load_episode(
    view: DatasetView, episode: int, camera: str, size: int, with_state: bool, poses: bool = False
) -> Episode:
    """An episode with frames, actions and (when asked) ``observation.state`` and the
    end-effector poses (``POSE_NAMES`` columns of the state)."""
    from demoforge.labelers.idm import Episode
    from demoforge.labelers.idm.model import POSE_NAMES

    frames = episode_frames(view, episode, camera, size)
    actions = view.column(episode, "action").astype(np.float32)
    state = (
        view.column(episode, "observation.state").astype(np.float32)
        if with_state or poses
        else None
    )
    columns = [view.names("observation.state").index(n) for n in POSE_NAMES] if poses else None
    return Episode(
        episode,
        frames,
        actions,
        state if with_state else None,
        state[:, columns] if poses else None,
    )


def split_episodes(
    view: DatasetView, val: list[int] | None, among: list[int] | None = None
) -> tuple[list[int], list[int]]:
    """Training and validation episode indices, both among ``among`` (default: every
    episode); default validation: the last 20% (>= 1) of them."""
    episodes = [e.index for e in view.episodes]
    if among is not None:
        missing = sorted(set(among) - set(episodes))
        if missing:
            raise DatasetError(f"{view.root}: episodes {render_episode_spec(missing)} do not exist")
        episodes = sorted(set(among))
    if len(episodes) < 2:
        raise DatasetError(f"{view.root}: need at least 2 episodes (training and validation)")
    if val is None:
        val = episodes[-max(1, len(episodes) // 5) :]
    missing = sorted(set(val) - set(episodes))
    if missing:
        raise DatasetError(
            f"{view.root}: validation episodes {render_episode_spec(missing)} do not exist"
        )
    train = [e for e in episodes if e not in set(val)]
    if not train:
        raise DatasetError(f"{view.root}: every episode is a validation episode")
    return train, sorted(val)


def check_train_memory(cfg: IDMTrainConfig, view: DatasetView, camera: str, episodes) -> None:
    """Before any frame is decoded: an image no larger than the video, and the estimated peak
    (every frame resized as uint8 and float32, one batch's activations and gradients) within
    the memory budget."""
    h, w = view.features[CAMERA_PREFIX + camera]["shape"][:2]
    size = cfg.image_size
    if size > max(h, w):
        raise DatasetError(
            f"{view.root}: --image-size {size} is larger than the {camera} video ({w}x{h}); "
            f"choose at most {max(h, w)}"
        )
    lengths = [view.episode(e).length for e in episodes]
    pixels, batch = size * size, cfg.settings.batch
    peak = sum(lengths) * pixels * 15 + max(lengths) * h * w * 3
    peak += batch * pixels * (24 + 120 * cfg.channels) * cfg.settings.ensemble
    check_memory(
        peak,
        f"idm train: {sum(lengths)} frames at {size}x{size}, batches of {batch} through "
        f"{cfg.channels} channels",
        "--image-size, --batch or --channels",
        cfg.max_memory,
    )


def check_pose_columns(view: DatasetView) -> None:
    """--motion-span needs the end-effector pose columns in observation.state."""
    from demoforge.labelers.idm.model import POSE_NAMES

    names = view.names("observation.state") if "observation.state" in view.features else []
    missing = [n for n in POSE_NAMES if n not in names]
    if missing:
        raise DatasetError(f"{view.root}: --motion-span needs observation.state columns {missing}")


@guarded
def train_on_dataset(cfg: IDMTrainConfig, on_step: Callable[[dict], None] | None = None) -> dict:
    """Train on ``cfg.dataset`` and write the model folder ``cfg.out``; returns the metrics."""
    view = open_dataset(cfg.dataset)
    if "action" not in view.features:
        raise DatasetError(f"{cfg.dataset}: the dataset has no action column to train on")
    if cfg.with_state and "observation.state" not in view.features:
        raise DatasetError(f"{cfg.dataset}: --with-state needs observation.state")
    if cfg.motion_span:
        check_pose_columns(view)
    camera = pick_camera(view, cfg.camera)
    train_ids, val_ids = split_episodes(view, cfg.val_episodes, cfg.episodes)
    check_train_memory(cfg, view, camera, train_ids + val_ids)
    from demoforge.labelers.idm import IDMConfig, save_idm, train_idm
    from demoforge.labelers.idm.model import resolve_device

    if cfg.threads:
        import torch

        torch.set_num_threads(cfg.threads)
    device = resolve_device(cfg.settings.device)
    settings = TrainSettings(**{**asdict(cfg.settings), "device": str(device)})
    load = lambda e: load_episode(  # noqa: E731
        view, e, camera, cfg.image_size, cfg.with_state, bool(cfg.motion_span)
    )
    train, val = [load(e) for e in train_ids], [load(e) for e in val_ids]
    model_cfg = IDMConfig(
        action_names=view.names("action"),
        camera=camera,
        image_size=cfg.image_size,
        frame_gap=cfg.frame_gap,
        channels=cfg.channels,
        state_names=view.names("observation.state") if cfg.with_state else [],
        motion_span=cfg.motion_span,
        pooling=cfg.pooling,
        frames_input=cfg.frames_input,
    )
    model_cfg, result = train_idm(model_cfg, train, val, settings, on_step)
    metrics = {
        **result.metrics,
        "dataset": str(cfg.dataset),
        "settings": asdict(settings),
    }
    with atomic_output_dir(Path(cfg.out)) as tmp:
        save_idm(tmp, model_cfg, result.state_dicts, metrics, result.log)
    return metrics
