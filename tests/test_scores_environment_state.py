"""``eval sim`` and ``eval offline`` provide ``observation.environment_state`` (the 11 handle
features in HANDLE_FEATURE_NAMES order), with the values augment writes."""

from __future__ import annotations

import numpy as np
import pytest

from demoforge.evaluators.observations import (
    ENVIRONMENT_STATE,
    HANDLE_NAMES,
    ObservationBuilder,
    ObservationError,
    ObservationSpec,
)
from demoforge.evaluators.policies.expert import DoorExpert
from demoforge.evaluators.sim_env import STATE_NAMES, DoorEnvConfig, make_door_env, reset_door_env
from demoforge.extractors.handle_features import HANDLE_FEATURE_NAMES
from demoforge.pipelines.augment import AugmentConfig, augment
from demoforge.pipelines.evaluate import _dataset_observations
from demoforge.pipelines.machinery.dataset_io import open_dataset

# what a LeRobot policy config declares: a shape, no names
POLICY_FEATURES = {
    "observation.state": {"dtype": "float32", "shape": (16,), "names": STATE_NAMES},
    ENVIRONMENT_STATE: {"dtype": "float32", "shape": (11,)},
}


@pytest.fixture(scope="module")
def augmented(door_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("envstate") / "aug"
    augment(AugmentConfig(source=door_dataset, out=out, episodes=[0]))
    return out


def test_live_environment_state_equals_augmented_handle_features(augmented):
    view = open_dataset(augmented)
    spec = ObservationSpec.from_features(POLICY_FEATURES)
    assert spec.environment_state == tuple(HANDLE_NAMES) and spec.cameras == ()
    recorded = np.concatenate(
        [view.column(0, key).reshape(view.episode(0).length, -1) for key in HANDLE_FEATURE_NAMES],
        axis=1,
    )
    env = make_door_env(DoorEnvConfig(cameras=()))
    obs = reset_door_env(env, view.extras(0).ep_meta["seed"])
    build, expert = ObservationBuilder(spec), DoorExpert()
    build.reset(env)
    expert.reset(env)
    for t in range(20):
        live = build(env, obs)
        assert live[ENVIRONMENT_STATE].shape == (11,)
        np.testing.assert_allclose(live[ENVIRONMENT_STATE], recorded[t], atol=1e-5)
        obs, *_ = env.step(expert.act(live))
    # offline, the same vector is assembled from the dataset's separate handle columns
    offline = _dataset_observations(view, 0, spec)
    np.testing.assert_allclose(
        np.stack([o[ENVIRONMENT_STATE] for o in offline]), recorded, atol=1e-7
    )


def test_named_environment_state_follows_its_names_and_refuses_unknown_ones():
    names = ["door_openness", "handle_pos_x"]
    spec = ObservationSpec.from_features(
        {ENVIRONMENT_STATE: {"dtype": "float32", "shape": (2,), "names": names}}
    )
    assert spec.environment_state == tuple(names)
    with pytest.raises(ObservationError, match="environment_state names \\['mass'\\]"):
        ObservationSpec.from_features(
            {ENVIRONMENT_STATE: {"dtype": "float32", "shape": (1,), "names": ["mass"]}}
        )
    with pytest.raises(ObservationError, match="shape \\[5\\] without names"):
        ObservationSpec.from_features({ENVIRONMENT_STATE: {"dtype": "float32", "shape": (5,)}})
