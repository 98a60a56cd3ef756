"""Shared fixtures: one small Door dataset collected with the real simulator, per session."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

from evaluators.sim_env import DoorEnvConfig  # noqa: E402
from pipelines.collect import CollectConfig, collect  # noqa: E402

SMALL_ENV = DoorEnvConfig(cameras=("agentview",), image_size=48)


@pytest.fixture(scope="session")
def door_dataset(tmp_path_factory) -> Path:
    """Three expert episodes, 48 px agentview video, saved states in extras/."""
    out = tmp_path_factory.mktemp("collect") / "door"
    collect(CollectConfig(out=out, episodes=3, seed=0, max_steps=120, env=SMALL_ENV))
    return out


@pytest.fixture(scope="module")
def one_torch_thread():
    """torch on one thread for a module: the test machines are shared, and one thread is much
    faster than oversubscribed ones."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
