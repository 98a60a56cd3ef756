"""Open-loop replay of a recorded episode's actions from its saved initial state."""

from __future__ import annotations

from pathlib import Path

import numpy as np


class ReplayPolicy:
    """``replay:DATASET[:EPISODE]``: moves the env to the episode's saved model and first
    state at reset, then plays its recorded actions; zeros after the last one."""

    needs_sim = True

    def __init__(self, dataset: Path, episode: int = 0):
        from pipelines.dataset_io import open_dataset  # reading datasets lives in pipelines

        view = open_dataset(dataset)
        self.extras = view.extras(episode)
        self.actions = view.column(episode, "action")
        self.name = f"replay:{dataset}:{episode}"
        self._t = 0

    def reset(self, env) -> dict:
        from extractors.scene import read_model_xml

        env.reset_from_xml_string(read_model_xml(self.extras.model_path))
        env.sim.set_state_from_flattened(self.extras.states[0])
        env.sim.forward()
        self._t = 0
        return env._get_observations(force_update=True)

    def act(self, observation: dict) -> np.ndarray:
        t, self._t = self._t, self._t + 1
        return self.actions[t] if t < len(self.actions) else np.zeros(self.actions.shape[1])
