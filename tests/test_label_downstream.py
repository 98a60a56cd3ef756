"""The demo's policy stages end to end at toy size: record, IDM on the annotated episodes,
labels of the rest, four policies trained by lerobot-train, scored on shared seeds."""

from __future__ import annotations

import numpy as np
import pytest

from demoforge.pipelines.label import read_ground_truth
from demoforge.pipelines.label.downstream import DownstreamConfig, label_usefulness, run_downstream
from demoforge.pipelines.machinery.dataset_io import open_dataset
from demoforge.pipelines.machinery.shards import ExecutorConfig


def test_every_arm_is_trained_and_scored_on_the_same_seeds(tmp_path):
    cfg = DownstreamConfig(
        out=tmp_path / "policy",
        seeds=4,
        annotated=2,
        image_size=32,
        idm_image_size=16,
        idm_steps=8,
        train_steps=2,
        eval_seeds=2,
        eval_max_steps=5,
        follow_episodes=1,
        max_steps=120,
        executor=ExecutorConfig(workers=1),
    )
    said = []
    result = run_downstream(cfg, say=said.append)
    kept = result.recorded.episodes
    assert result.annotated == [0, 1] and result.label_score["episodes"] == kept - 2
    assert set(result.sims) == {"a", "b", "c", "blind"}
    assert {s["episodes"] for s in result.sims.values()} == {2}
    assert set(result.comparisons) == {"c-blind", "b-a", "c-a", "b-c"}
    assert all(c["shared_seeds"] == 2 for c in result.comparisons.values())
    assert result.sim_score["sim"]["episodes"] == 1 and "follow" in result.sim_score["sim"]
    rates = [result.sims[arm]["success_rate"] for arm in "abc"]
    assert result.usefulness == label_usefulness(*rates)
    # arm (b)'s data: the annotated episodes' true actions, the others' labels
    mixed = open_dataset(cfg.out / "state_labeled")
    truth, _ = read_ground_truth(cfg.out / "action_free")
    np.testing.assert_allclose(mixed.column(1, "action"), truth[1], atol=1e-6)
    assert np.abs(mixed.column(kept - 1, "action") - truth[kept - 1]).max() > 1e-4
    assert "observation.environment_state" in mixed.features
    assert any("recorded" in line for line in said)


def test_nothing_left_to_label_is_a_clear_error(tmp_path):
    cfg = DownstreamConfig(
        out=tmp_path / "p", seeds=2, annotated=2, image_size=32, max_steps=120,
        executor=ExecutorConfig(workers=1),
    )  # fmt: skip
    with pytest.raises(ValueError, match="nothing left to label"):
        run_downstream(cfg)
