"""Success criteria for door tasks: one function per criterion, one registry entry each.

The task's success (``target-door``, the default everywhere) is the episode's target door
open to at least ``threshold`` (default 0.9) of its hinge range. ``any-door`` / ``all-doors``
serve models with several doors (RoboCasa's OpenCabinet counts any door); ``env`` is
robosuite's own ``_check_success`` (Door: hinge > 0.3 rad, openness 0.75), which ignores the
threshold. Every criterion reads a ``DoorStatus`` of one step.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from demoforge.errors import OptionError
from demoforge.registry import Registry

DEFAULT_CRITERION = "target-door"
DEFAULT_THRESHOLD = 0.9  # fraction of the hinge range


@dataclass(frozen=True)
class DoorStatus:
    """The doors after one step. openness: (D,) float, each door's openness in [0, 1] in
    ``discover_doors`` order; target: index of the episode's target door in it;
    env_success: robosuite's own success flag."""

    openness: np.ndarray
    target: int
    env_success: bool


@dataclass(frozen=True)
class Criterion:
    """A success criterion: ``check(status, threshold) -> success`` of one step, and whether
    it reads the threshold."""

    check: Callable[[DoorStatus, float], bool]
    uses_threshold: bool = True

    def __call__(self, status: DoorStatus, threshold: float) -> bool:
        return self.check(status, threshold)


def env_success(status: DoorStatus, threshold: float) -> bool:
    """robosuite's own success (Door: hinge > 0.3 rad); ``threshold`` is not used."""
    return bool(status.env_success)


def target_door(status: DoorStatus, threshold: float) -> bool:
    """The episode's target door is open to at least ``threshold`` of its hinge range."""
    return bool(status.openness[status.target] >= threshold)


def any_door(status: DoorStatus, threshold: float) -> bool:
    """Some door is open to at least ``threshold`` of its hinge range."""
    return bool((status.openness >= threshold).any())


def all_doors(status: DoorStatus, threshold: float) -> bool:
    """Every door is open to at least ``threshold`` of its hinge range."""
    return bool((status.openness >= threshold).all())


CRITERIA: Registry[Criterion] = Registry("success criterion")
CRITERIA.add(
    "target-door",
    Criterion(target_door),
    "the task's: the target door open to >= threshold of its range",
)
CRITERIA.add("any-door", Criterion(any_door), "some door open to >= threshold")
CRITERIA.add("all-doors", Criterion(all_doors), "every door open to >= threshold")
CRITERIA.add(
    "env", Criterion(env_success, uses_threshold=False), "robosuite's own (hinge > 0.3 rad)"
)


def get_criterion(name: str) -> Criterion:
    return CRITERIA.get(name)


def check_threshold(threshold: float) -> float:
    """``threshold`` when it is a finite fraction in (0, 1]; else a ValueError that says so."""
    if not (isinstance(threshold, int | float) and math.isfinite(threshold)):
        raise OptionError(f"--threshold must be a number in (0, 1], got {threshold!r}")
    if not 0.0 < threshold <= 1.0:
        raise OptionError(
            f"--threshold must be in (0, 1] (a fraction of the hinge range), got {threshold}"
        )
    return float(threshold)


def criterion_column(name: str) -> str:
    """The ``episodes.parquet`` column of a criterion: ``success_target_door`` etc."""
    return "success_" + name.replace("-", "_")


def all_criteria(status: DoorStatus, threshold: float) -> dict[str, bool]:
    """Every criterion's verdict on one step, keyed by ``criterion_column``."""
    return {criterion_column(n): c(status, threshold) for n, c in CRITERIA.items()}
