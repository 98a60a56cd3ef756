"""Shared fixtures: one small Door dataset collected with the real simulator, per session."""

from __future__ import annotations

import inspect
import os
import re

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

from demoforge.evaluators.sim_env import DoorEnvConfig  # noqa: E402
from demoforge.pipelines.collect import CollectConfig, collect  # noqa: E402

SMALL_ENV = DoorEnvConfig(cameras=("agentview",), image_size=48)

# fixtures that run the simulator or train a model: a test that needs one (directly or through
# another fixture) is marked ``sim`` and left out of ``make test-fast``
SIM_FIXTURES = {
    "door_dataset",
    "cabinet_dataset",
    "robocasa",
    "act_checkpoint",
    "tiny_idm",
    "idm_model",
    "env",
    "cabinet",
    "model",
    "model_path",
    "episode",
    "collected",
    "big_dataset",
    "state_dataset",
    "two_sources",
    "shifted",
    "reference",
}


# calls in a test's own body that simulate or train
SIM_CALLS = re.compile(
    r"\b(collect|eval_sim|run_episode|make_door_env|make_env|train_policy|train_idm|"
    r"train_on_dataset|run_demo|run_downstream|cabinet_stage|getfixturevalue|reset_door_env)\("
    r"|\"(collect|demo|train|eval)\",|\[\"(collect|demo|train|eval)\""
)


def _simulates(item) -> bool:
    if SIM_FIXTURES & set(getattr(item, "fixturenames", ())):
        return True
    try:
        return bool(SIM_CALLS.search(inspect.getsource(item.function)))
    except (OSError, TypeError, AttributeError):
        return False


def pytest_collection_modifyitems(config, items) -> None:
    for item in items:
        if _simulates(item):
            item.add_marker(pytest.mark.sim)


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
