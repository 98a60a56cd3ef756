"""Open-loop replay of a recorded episode's actions from its saved initial state."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from demoforge.errors import InputError
from demoforge.evaluators.sim_env import reset_to_state


@dataclass(frozen=True)
class RecordedEpisode:
    """One recorded episode, as pipelines read it from a dataset.

    actions: (T, A) float64, the recorded actions in the dataset's units;
    states: (S, 1+nq+nv) float64, the saved ``[time, qpos, qvel]`` per frame (S >= 1);
    model_xml: the episode's MuJoCo model as an XML string.
    """

    dataset: str
    episode: int
    actions: np.ndarray
    states: np.ndarray
    model_xml: str


class ReplayPolicy:
    """``replay:DATASET[:EPISODE]``: moves the env to the episode's saved model and first
    state at reset, then plays its recorded actions; zeros after the last one."""

    needs_sim = True

    def __init__(self, recorded: RecordedEpisode):
        if recorded.actions.ndim != 2 or recorded.states.ndim != 2 or not len(recorded.states):
            raise InputError(
                f"{recorded.dataset}: episode {recorded.episode}: expected actions (T, A) and "
                f"states (S, 1+nq+nv), got {recorded.actions.shape} and {recorded.states.shape}"
            )
        self.recorded = recorded
        self.actions = np.asarray(recorded.actions, dtype=np.float64)
        self.name = f"replay:{recorded.dataset}:{recorded.episode}"
        self._t = 0

    def reset(self, env) -> dict:
        self._t = 0
        return reset_to_state(env, self.recorded.model_xml, self.recorded.states[0])

    def act(self, observation: dict) -> np.ndarray:
        t, self._t = self._t, self._t + 1
        return self.actions[t] if t < len(self.actions) else np.zeros(self.actions.shape[1])
