"""Success criteria for door tasks: one function per criterion, one registry entry each.

Each criterion takes the live env and the openness of every door (D,) and says whether the
episode counts as a success at this step.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

Criterion = Callable[[object, np.ndarray, float], bool]


def env_success(env, openness: np.ndarray, threshold: float) -> bool:
    """robosuite's own success (Door: hinge > 0.3 rad)."""
    return bool(env._check_success())


def any_door(env, openness: np.ndarray, threshold: float) -> bool:
    """Some door is open to at least ``threshold`` of its hinge range."""
    return bool((openness >= threshold).any())


def all_doors(env, openness: np.ndarray, threshold: float) -> bool:
    """Every door is open to at least ``threshold`` of its hinge range."""
    return bool((openness >= threshold).all())


CRITERIA: dict[str, Criterion] = {"env": env_success, "any-door": any_door, "all-doors": all_doors}


def get_criterion(name: str) -> Criterion:
    if name not in CRITERIA:
        raise ValueError(
            f"unknown success criterion {name!r}; choose one of: {', '.join(CRITERIA)}"
        )
    return CRITERIA[name]
