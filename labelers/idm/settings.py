"""The IDM's training settings: a config with its options (imports no torch, so that the
command line can derive its options without loading it)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from demoforge.errors import OptionError
from demoforge.options import option

DEVICES = ("auto", "cpu", "cuda")
POOLINGS = ("mean", "keypoints")  # the IDM's image pooling (labelers.idm.model)
FRAME_INPUTS = ("pair", "difference")  # what the IDM sees of its two frames


@dataclass
class TrainSettings:
    steps: int = option(2000, "Optimiser steps per ensemble member.", minimum=1)
    batch: int = option(32, "Transitions per batch.", minimum=1)
    lr: float = option(  # docs/labeling.md's table; UniPi's 1e-4 learns far slower here
        1e-3, "Adam learning rate (measured best at these budgets; UniPi used 1e-4)."
    )
    warmup_steps: int = option(200, "Linear warm-up steps.", minimum=0, flag="warmup")
    grad_clip: float = option(1.0, cli=False)
    val_every: int = option(250, "Validate every N steps.", minimum=1)
    seed: int = option(0, "Seed of the first member.")
    ensemble: int = option(1, "K members with seeds S..S+K-1 (uncertainty).", minimum=1)
    device: str = option(
        "auto", "auto (CUDA when present), cpu or cuda.", choices=lambda: DEVICES, execution=True
    )
    shift: int = option(  # DrQ's random shift
        0, "Random-shift augmentation: both frames moved by up to N px (0: none).", minimum=0
    )
    jitter: float = option(
        0.0,
        "Colour-jitter augmentation: brightness, contrast and per-channel gains drawn from "
        "1 ± J, the same for both frames of a pair (0: none).",
        minimum=0,
    )

    def __post_init__(self) -> None:
        if not (math.isfinite(self.jitter) and self.jitter < 1):
            raise OptionError(f"--jitter must be in [0, 1), got {self.jitter}")
        for name, value in (("--lr", self.lr), ("grad_clip", self.grad_clip)):
            if not (math.isfinite(value) and value > 0):
                raise OptionError(f"{name} must be a finite number > 0, got {value}")
