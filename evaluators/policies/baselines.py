"""Baseline policies: do nothing, or act uniformly at random."""

from __future__ import annotations

import numpy as np

ACTION_DIM = 7


class ZeroPolicy:
    """Always the zero action: the arm holds still and the gripper stays half way."""

    name = "zero"

    def reset(self, env) -> None:
        return None

    def act(self, observation: dict) -> np.ndarray:
        return np.zeros(ACTION_DIM)


class RandomPolicy:
    """Uniform actions in [-1, 1]; reseeded at every reset from numpy's global generator,
    which the rollout seeds per episode, so episodes are reproducible."""

    name = "random"

    def reset(self, env) -> None:
        self.rng = np.random.default_rng(np.random.randint(2**31))
        return None

    def act(self, observation: dict) -> np.ndarray:
        return self.rng.uniform(-1.0, 1.0, ACTION_DIM)
