"""``demoforge train``: LeRobot's own ``lerobot-train`` on a demoforge dataset, offline, with a
tiny CPU-sized ACT by default; the checkpoint it writes is what ``lerobot:PATH`` loads."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from pipelines.atomic import atomic_output_dir
from pipelines.dataset_io import VIDEO_BACKEND
from pipelines.guard import guarded, input_path, output_path

TINY_ACT = {
    "chunk_size": 10,
    "n_action_steps": 10,
    "dim_model": 64,
    "n_heads": 2,
    "dim_feedforward": 128,
    "n_encoder_layers": 1,
    "n_decoder_layers": 1,
    "use_vae": False,
    "pretrained_backbone_weights": None,  # no network: never fetch ImageNet weights
}
CHECKPOINT = Path("checkpoints") / "last" / "pretrained_model"


class TrainError(RuntimeError):
    """lerobot-train failed; the message carries the end of its output."""


@dataclass
class TrainConfig:
    dataset: Path = input_path()
    out: Path = output_path()
    policy: str = "act"
    steps: int = 200
    batch_size: int = 8
    seed: int = 0
    episodes: list[int] | None = None  # None: every episode
    policy_kwargs: dict = field(default_factory=dict)


def _value(value) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return str(value).lower()
    return str(value)


def train_command(cfg: TrainConfig, output_dir: Path) -> list[str]:
    """The ``lerobot-train`` command line for ``cfg`` (offline, CPU, no hub, no wandb)."""
    root = Path(cfg.dataset).resolve()
    kwargs = {**(TINY_ACT if cfg.policy == "act" else {}), **cfg.policy_kwargs}
    args = [
        str(Path(sys.executable).with_name("lerobot-train")),
        f"--policy.type={cfg.policy}",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        f"--dataset.repo_id=local/{root.name}",
        f"--dataset.root={root}",
        f"--dataset.video_backend={VIDEO_BACKEND}",
        "--wandb.enable=false",
        f"--steps={cfg.steps}",
        f"--batch_size={cfg.batch_size}",
        f"--save_freq={cfg.steps}",
        f"--log_freq={max(cfg.steps // 10, 1)}",
        f"--seed={cfg.seed}",
        "--num_workers=0",
        f"--output_dir={output_dir}",
    ]
    if cfg.episodes is not None:
        args.append(f"--dataset.episodes=[{','.join(map(str, cfg.episodes))}]")
    args += [f"--policy.{k}={_value(v)}" for k, v in kwargs.items()]
    return args


_PROGRESS = re.compile(rb"(\d+)/(\d+) \[")  # tqdm's "Training: 151/1500 [" in the log


def _steps_done(log: Path) -> int:
    """The last step count lerobot-train's progress bar wrote to ``log``."""
    tail = log.read_bytes()[-4096:] if log.exists() else b""
    matches = _PROGRESS.findall(tail)
    return int(matches[-1][0]) if matches else 0


@guarded
def train_policy(cfg: TrainConfig, on_steps: Callable[[int], None] | None = None) -> Path:
    """Run lerobot-train; returns the checkpoint folder ``cfg.out`` (config.json,
    model.safetensors, pre/post-processors), written aside and renamed into place.
    ``on_steps(n)`` is told of every ``n`` optimiser steps done, read from its log."""
    with atomic_output_dir(Path(cfg.out)) as tmp:
        tmp.mkdir(parents=True)
        env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "TQDM_DISABLE": "0"}
        log = tmp / "train_log.txt"  # lerobot-train's own output, live
        with open(log, "w") as out:
            proc = subprocess.Popen(
                train_command(cfg, tmp / "run"), env=env, stdout=out, stderr=subprocess.STDOUT
            )
            reported = 0
            while proc.poll() is None:
                time.sleep(0.5)
                done = _steps_done(log)
                if on_steps and done > reported:
                    on_steps(done - reported)
                    reported = done
        if proc.returncode != 0:
            tail = "\n".join(log.read_text(errors="replace").splitlines()[-25:])
            raise TrainError(f"lerobot-train failed (exit {proc.returncode}):\n{tail}")
        (tmp / "run" / CHECKPOINT).rename(tmp / "pretrained_model")
        shutil.rmtree(tmp / "run")
    return Path(cfg.out) / "pretrained_model"
