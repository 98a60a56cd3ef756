"""Gaussian noise on a policy's executed arm actions (DART: Laskey et al. 2017).

A closed-loop expert run with noise visits states off its own path and records the actions
that bring it back: data an inverse-dynamics model or a policy never sees in clean expert
demonstrations. The noise is drawn from the episode's seed alone (its own generator, not
numpy's global one that the env's reset draws from), and the action returned is the one
executed: clipped to robosuite's input range [-1, 1], which the controller would clip to
anyway, so a recorded (o_t, a_t, o_t+1) stays consistent inverse dynamics.
"""

from __future__ import annotations

import numpy as np

from demoforge.evaluators.policies.base import Policy, needs_sim

ARM_DIMS = 6  # OSC_POSE delta position (3) and rotation (3); the gripper (last) is left alone
NOISE_STREAM = 0x0DA27  # keeps the noise generator apart from any other use of the seed


class NoisyActions:
    """``policy`` with N(0, ``std``^2) added to the first ``ARM_DIMS`` action dimensions
    (action units) at every step, from a generator seeded with ``seed``."""

    def __init__(self, policy: Policy, std: float, seed: int):
        if not np.isfinite(std) or std < 0:
            raise ValueError(f"action noise std must be finite and >= 0, not {std}")
        self.policy, self.std, self.seed = policy, float(std), int(seed)
        self.name = f"{policy.name}+noise{std:g}"
        self.needs_sim = needs_sim(policy)
        self._rng = self._generator()

    def _generator(self) -> np.random.Generator:
        return np.random.default_rng([self.seed, NOISE_STREAM])

    def reset(self, env) -> dict | None:
        self._rng = self._generator()
        return self.policy.reset(env)

    def act(self, observation: dict | None = None) -> np.ndarray:
        action = np.array(self.policy.act(observation), dtype=np.float64)
        noise = self._rng.normal(0.0, self.std, ARM_DIMS)
        action[:ARM_DIMS] = np.clip(action[:ARM_DIMS] + noise, -1.0, 1.0)
        return action
