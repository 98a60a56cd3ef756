"""``demoforge train``: LeRobot's own ``lerobot-train`` on a demoforge dataset, offline, on the
CPU with one torch thread by default; the checkpoint it writes is what ``lerobot:PATH`` loads.

A preset holds a measured recipe (policy type, its options, steps, batch); options given
explicitly override it, and any other field of the policy's lerobot config passes through as
``policy_kwargs``."""

from __future__ import annotations

import math
import os
import re
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from demoforge.errors import OptionError
from demoforge.options import EPISODES, KEY_VALUES, input_path, option, output_path
from demoforge.pipelines.machinery.atomic import atomic_output_dir
from demoforge.pipelines.machinery.dataset_io import VIDEO_BACKEND
from demoforge.pipelines.machinery.guard import guarded

CHECKPOINT = Path("checkpoints") / "last" / "pretrained_model"
NO_NETWORK = {"pretrained_backbone_weights": None}  # never fetch ImageNet weights


@dataclass(frozen=True)
class Preset:
    """A training recipe: lerobot policy type, its config fields, steps and batch size."""

    policy: str
    policy_kwargs: dict
    steps: int
    batch_size: int
    doc: str


_TINY_ACT = {
    "dim_model": 64,
    "n_heads": 2,
    "dim_feedforward": 128,
    "n_encoder_layers": 1,
    "n_decoder_layers": 1,
    "use_vae": False,
}
PRESETS: dict[str, Preset] = {
    "tiny-act": Preset(
        "act",
        {**_TINY_ACT, "chunk_size": 10, "n_action_steps": 10},
        steps=200,
        batch_size=8,
        doc="a CPU-sized ACT for smoke tests (ACT's default lr 1e-5: learns little)",
    ),
    "door-state": Preset(
        "act",
        {**_TINY_ACT, "chunk_size": 10, "n_action_steps": 1, "optimizer_lr": 3e-4},
        steps=1250,
        batch_size=64,
        doc="state-only ACT for Door (measured: opens wide-placement doors with handle "
        "features as observation.environment_state, ~3 min on one CPU thread)",
    ),
}


class TrainError(RuntimeError):
    """lerobot-train failed; the message carries the end of its output."""


@dataclass
class TrainConfig:
    dataset: Path = input_path(help="LeRobot v3.0 dataset to train on.", positional=True)
    out: Path = output_path(
        help="Folder to write; the checkpoint lands in OUT/pretrained_model.", positional=True
    )
    preset: str = option(
        "tiny-act",
        "Training recipe: "
        + "; ".join(
            f"{name}: {p.policy}, {p.steps} steps, batch {p.batch_size} ({p.doc})"
            for name, p in PRESETS.items()
        ),
        choices=lambda: tuple(PRESETS),
    )
    policy: str | None = option(None, "LeRobot policy type (default: the preset's).")
    steps: int | None = option(None, "Optimiser steps (default: the preset's).", minimum=1)
    batch_size: int | None = option(None, "Batch size (default: the preset's).", minimum=1)
    seed: int = option(0, "Training seed.")
    episodes: list[int] | None = option(  # None: every episode
        None, "Training episodes, e.g. 0-15.", codec=EPISODES
    )
    threads: int = option(
        1,
        "torch threads of the training process. One is fastest on a shared machine (0.13 s a "
        "tiny-ACT step, against 1-2 s with every thread); two one-thread trainings can run side "
        "by side on two cores.",
        minimum=1,
        execution=True,
    )
    # a state-only dataset's items kept in memory (machinery.cached_items): the same checkpoint
    cache_items: bool = option(True, cli=False, execution=True)
    lr: float | None = option(None, "Learning rate (policy.optimizer_lr).", minimum=0)
    chunk_size: int | None = option(None, "Actions predicted per call.", minimum=1)
    n_action_steps: int | None = option(
        None, "Actions executed per call (<= chunk size).", minimum=1
    )
    dim_model: int | None = option(None, "Transformer width (ACT).", minimum=1)
    vae: bool | None = option(None, "ACT's VAE objective.")
    policy_kwargs: dict = option(  # over the preset's and the named options above
        default_factory=dict,
        help="Any field of the policy's lerobot config, KEY=VALUE (repeatable).",
        flag="policy_option",
        codec=KEY_VALUES,
    )

    def __post_init__(self) -> None:
        if self.lr is not None and not math.isfinite(self.lr):
            raise OptionError(f"--lr must be a finite number, got {self.lr}")
        if self.preset not in PRESETS:
            raise OptionError(f"unknown preset {self.preset!r}; choose {', '.join(PRESETS)}")
        if self.threads < 1:
            raise OptionError(f"threads must be >= 1, got {self.threads}")

    def resolved(self) -> tuple[str, int, int, dict]:
        """(policy type, steps, batch size, policy config fields) after the preset."""
        preset = PRESETS[self.preset]
        policy = self.policy or preset.policy
        kwargs = preset.policy_kwargs if policy == preset.policy else {}
        return (
            policy,
            self.steps or preset.steps,
            self.batch_size or preset.batch_size,
            {**NO_NETWORK, **kwargs, **self.named_policy_kwargs(), **self.policy_kwargs},
        )

    def named_policy_kwargs(self) -> dict:
        """The policy fields given by name (``--lr``, ``--chunk-size``, ...)."""
        named = {
            "optimizer_lr": self.lr,
            "chunk_size": self.chunk_size,
            "n_action_steps": self.n_action_steps,
            "dim_model": self.dim_model,
            "use_vae": self.vae,
        }
        return {k: v for k, v in named.items() if v is not None}


def policy_fields(policy: str) -> set[str]:
    """The fields of lerobot's config class of ``policy`` (e.g. ``act``, ``diffusion``)."""
    import dataclasses

    import lerobot.policies  # noqa: F401  (registers the policy configs)
    from lerobot.configs.policies import PreTrainedConfig

    known = PreTrainedConfig.get_known_choices()
    if policy not in known:
        raise OptionError(f"unknown lerobot policy {policy!r}; choose {', '.join(sorted(known))}")
    return {f.name for f in dataclasses.fields(PreTrainedConfig.get_choice_class(policy))}


def checked_policy_kwargs(policy: str, kwargs: dict) -> dict:
    """``kwargs`` without the no-network defaults the policy lacks; an unknown field is an
    error naming it (before lerobot-train starts)."""
    fields = policy_fields(policy)
    unknown = sorted(set(kwargs) - fields - set(NO_NETWORK))
    if unknown:
        raise OptionError(
            f"{policy} has no option {', '.join(unknown)} (lerobot's {policy} config fields: "
            f"{', '.join(sorted(fields))})"
        )
    return {k: v for k, v in kwargs.items() if k in fields}


def _value(value) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return str(value).lower()
    return str(value)


def train_command(cfg: TrainConfig, output_dir: Path) -> list[str]:
    """The ``lerobot-train`` command line for ``cfg`` (offline, CPU, no hub, no wandb)."""
    root = Path(cfg.dataset).resolve()
    policy, steps, batch_size, kwargs = cfg.resolved()
    kwargs = checked_policy_kwargs(policy, kwargs)
    args = [
        sys.executable,
        "-m",
        "demoforge.pipelines.machinery.cached_items"
        if cfg.cache_items
        else "lerobot.scripts.lerobot_train",
        f"--policy.type={policy}",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        f"--dataset.repo_id=local/{root.name}",
        f"--dataset.root={root}",
        f"--dataset.video_backend={VIDEO_BACKEND}",
        "--wandb.enable=false",
        f"--steps={steps}",
        f"--batch_size={batch_size}",
        f"--save_freq={steps}",
        f"--log_freq={max(steps // 20, 1)}",
        f"--seed={cfg.seed}",
        "--num_workers=0",
        f"--output_dir={output_dir}",
    ]
    if cfg.episodes is not None:
        args.append(f"--dataset.episodes=[{','.join(map(str, cfg.episodes))}]")
    args += [f"--policy.{k}={_value(v)}" for k, v in kwargs.items()]
    return args


_PROGRESS = re.compile(rb"(\d+)/(\d+) \[")  # tqdm's "Training: 151/1500 [" in the log
_LOSS = re.compile(rb"\bloss:([-+0-9.eE]+)")  # lerobot's "step:100 ... loss:0.345 ..."


def read_log_progress(log: Path) -> tuple[int, float | None]:
    """(steps done, last logged training loss or None) from lerobot-train's log."""
    tail = log.read_bytes()[-8192:] if log.exists() else b""
    steps = _PROGRESS.findall(tail)
    losses = _LOSS.findall(tail)
    return (int(steps[-1][0]) if steps else 0, float(losses[-1]) if losses else None)


def thread_env(threads: int) -> dict[str, str]:
    """Environment that holds torch and its BLAS to ``threads`` threads (a shared machine is
    much slower with every thread: 0.13 s a tiny-ACT step with one, 1-2 s with all)."""
    n = str(threads)
    return {"OMP_NUM_THREADS": n, "MKL_NUM_THREADS": n, "OPENBLAS_NUM_THREADS": n}


@guarded
def train_policy(
    cfg: TrainConfig, on_steps: Callable[[int, float | None], None] | None = None
) -> Path:
    """Run lerobot-train; returns the checkpoint folder ``cfg.out/pretrained_model``
    (config.json, model.safetensors, pre/post-processors), written aside and renamed into
    place. ``on_steps(n, loss)`` is told of every ``n`` steps done and the last logged loss."""
    with atomic_output_dir(Path(cfg.out)) as tmp:
        tmp.mkdir(parents=True)
        env = {
            **os.environ,
            **thread_env(cfg.threads),
            "HF_HUB_OFFLINE": "1",
            "WANDB_MODE": "disabled",
            "TQDM_DISABLE": "0",
        }
        log = tmp / "train_log.txt"  # lerobot-train's own output, live
        with open(log, "w") as out:
            proc = subprocess.Popen(
                train_command(cfg, tmp / "run"), env=env, stdout=out, stderr=subprocess.STDOUT
            )
            reported = 0
            while proc.poll() is None:
                time.sleep(0.5)
                done, loss = read_log_progress(log)
                if on_steps and done > reported:
                    on_steps(done - reported, loss)
                    reported = done
        if proc.returncode != 0:
            tail = "\n".join(log.read_text(errors="replace").splitlines()[-25:])
            raise TrainError(f"lerobot-train failed (exit {proc.returncode}):\n{tail}")
        (tmp / "run" / CHECKPOINT).rename(tmp / "pretrained_model")
        shutil.rmtree(tmp / "run")
    return Path(cfg.out) / "pretrained_model"


def train_side_by_side(configs: dict[str, TrainConfig]) -> dict[str, Path]:
    """lerobot-train for each config at once (one thread each), under one progress bar per
    run; returns each run's checkpoint folder."""
    from concurrent.futures import ThreadPoolExecutor

    from demoforge.pipelines.machinery.progress import progress_bar

    with progress_bar() as bar, ThreadPoolExecutor(len(configs)) as pool:
        futures = {}
        for name, cfg in configs.items():
            task = bar.add_task(f"lerobot-train {name}", total=cfg.resolved()[1], status="")

            def on_steps(n: int, loss: float | None, task=task) -> None:
                bar.update(task, advance=n, status=f"loss {loss:.4f}" if loss else "")

            futures[name] = pool.submit(train_policy, cfg, on_steps)
        return {name: future.result() for name, future in futures.items()}
