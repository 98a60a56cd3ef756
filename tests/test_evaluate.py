"""Scoring policies in simulation and offline, with the real simulator and a real LeRobot
policy trained with LeRobot's own code."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from demoforge.evaluators.observations import ObservationError
from demoforge.evaluators.policies.lerobot_policy import CheckpointError
from demoforge.pipelines.evaluate import (
    EvalError,
    OfflineEvalConfig,
    SimEvalConfig,
    compare_runs,
    eval_offline,
    eval_sim,
)
from demoforge.pipelines.machinery.shards import ExecutorConfig
from demoforge.pipelines.train import TrainConfig, train_policy


def test_expert_opens_the_door_in_most_seeds(tmp_path):
    summary = eval_sim(
        SimEvalConfig(policy="expert", out=tmp_path / "expert", episodes=20, max_steps=150)
    )
    assert summary["success_rate"] >= 0.9
    low, high = summary["success_rate_wilson95"]
    assert low <= summary["success_rate"] <= high
    rows = pq.read_table(tmp_path / "expert" / "episodes.parquet").to_pylist()
    assert [r["seed"] for r in rows] == list(range(1000, 1020))
    # the task's success: the door at >= 90% of its range when the episode ends
    assert all(r["final_door_openness"] >= 0.9 for r in rows if r["success"])


def test_zero_policy_never_succeeds_and_compare_is_paired(tmp_path):
    zero = eval_sim(SimEvalConfig(policy="zero", out=tmp_path / "zero", episodes=10, max_steps=40))
    assert zero["success_rate"] == 0.0 and zero["successes"] == 0
    eval_sim(SimEvalConfig(policy="expert", out=tmp_path / "expert", episodes=10, max_steps=150))
    result = compare_runs(tmp_path / "expert", tmp_path / "zero")
    assert result["shared_seeds"] == 10
    assert result["discordant"]["only_b"] == 0
    n = result["discordant"]["only_a"]
    assert result["mcnemar_exact_p"] == pytest.approx(min(1.0, 2 * 0.5**n))
    low, high = result["difference_newcombe95"]
    assert low < result["difference"] <= high


def test_replay_of_a_demo_episode_succeeds(door_dataset, tmp_path):
    summary = eval_sim(
        SimEvalConfig(
            policy=f"replay:{door_dataset}:1", out=tmp_path / "replay", episodes=1, max_steps=150
        )
    )
    assert summary["successes"] == 1


def test_worker_count_does_not_change_results(tmp_path):
    tables = []
    for workers in (1, 2):
        out = tmp_path / f"w{workers}"
        eval_sim(
            SimEvalConfig(
                policy="random",
                out=out,
                episodes=4,
                max_steps=30,
                executor=ExecutorConfig(workers=workers),
            )
        )
        tables.append(pq.read_table(out / "episodes.parquet").drop_columns(["wall_time_s"]))
    assert tables[0].equals(tables[1])


def test_offline_expert_matches_its_own_demonstrations(door_dataset, tmp_path):
    summary = eval_offline(
        OfflineEvalConfig(policy="expert", dataset=door_dataset, out=tmp_path / "off", episodes=[2])
    )
    one_step = summary["errors"]["one_step"]
    assert max(one_step["mse"].values()) < 1e-6 and one_step["nmse_mean"] < 1e-4
    assert one_step["gripper_accuracy"] == 1.0 and one_step["gripper_balanced_accuracy"] == 1.0
    assert set(one_step["phase_frames"]) == {"approach", "grasp", "door moving"}
    assert all(v > 0 for v in one_step["phase_frames"].values())
    assert "chunk_every_frame" not in summary["errors"]  # the expert does not chunk
    zero = eval_offline(
        OfflineEvalConfig(policy="zero", dataset=door_dataset, out=tmp_path / "zero", episodes=[2])
    )
    assert zero["errors"]["one_step"]["arm_mse_mean"] > 0.01
    diff = compare_runs(tmp_path / "off", tmp_path / "zero")
    assert diff["difference_a_minus_b"]["one_step/mse/delta_eef_y"] < 0


@pytest.fixture(scope="module")
def act_checkpoint(door_dataset, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("act") / "ckpt"
    return train_policy(
        TrainConfig(dataset=door_dataset, out=out, steps=4, batch_size=4, episodes=[0, 1])
    )


def test_trained_lerobot_policy_scores_offline_and_in_sim(act_checkpoint, door_dataset, tmp_path):
    assert (act_checkpoint / "model.safetensors").exists() and (
        act_checkpoint / "policy_preprocessor.json"
    ).exists()
    spec = f"lerobot:{act_checkpoint}"
    offline = eval_offline(
        OfflineEvalConfig(policy=spec, dataset=door_dataset, out=tmp_path / "off", episodes=[2])
    )
    assert offline["held_out"]["checked"] and offline["held_out"]["held_out"]
    assert offline["errors"]["one_step"]["nmse_mean"] > 0
    assert len(offline["chunk_mse_by_horizon"]["nmse_mean"]) == 10
    sim = eval_sim(
        SimEvalConfig(policy=spec, out=tmp_path / "sim", episodes=1, max_steps=12, videos=1)
    )
    assert sim["episodes"] == 1 and sim["observation"]["image_size"] == 48
    assert (tmp_path / "sim" / "videos" / "episode_000_agentview.mp4").stat().st_size > 0


def test_policy_needing_inputs_the_env_lacks(act_checkpoint, tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(act_checkpoint, broken)
    config = json.loads((broken / "config.json").read_text())
    config["input_features"]["observation.environment_state"] = {"type": "ENV", "shape": [5]}
    (broken / "config.json").write_text(json.dumps(config))
    with pytest.raises(ObservationError, match="observation.environment_state"):
        eval_sim(
            SimEvalConfig(policy=f"lerobot:{broken}", out=tmp_path / "run", episodes=1, max_steps=5)
        )
    assert not (tmp_path / "run").exists()


def test_bad_inputs_are_clear_errors_and_write_nothing(tmp_path):
    with pytest.raises(CheckpointError, match="no LeRobot checkpoint"):
        eval_sim(
            SimEvalConfig(policy=f"lerobot:{tmp_path / 'missing'}", out=tmp_path / "a", episodes=1)
        )
    with pytest.raises(EvalError, match="unknown env 'kitchen'"):
        eval_sim(SimEvalConfig(policy="zero", env="kitchen", out=tmp_path / "b", episodes=1))
    with pytest.raises(ValueError, match="unknown success criterion 'half'"):
        eval_sim(SimEvalConfig(policy="zero", success="half", out=tmp_path / "c", episodes=1))
    with pytest.raises(ValueError, match="unknown policy 'genius'"):
        eval_sim(SimEvalConfig(policy="genius", out=tmp_path / "d", episodes=1))
    assert list(tmp_path.iterdir()) == []


def test_live_observation_matches_augment_features(door_dataset, tmp_path):
    """A policy trained on an augmented dataset sees, live, the values augment computes."""
    import numpy as np

    from demoforge.evaluators.observations import ObservationBuilder, ObservationSpec
    from demoforge.evaluators.policies.expert import DoorExpert
    from demoforge.evaluators.sim_env import DoorEnvConfig, make_door_env, reset_door_env
    from demoforge.pipelines.augment import AugmentConfig, augment
    from demoforge.pipelines.machinery.dataset_io import open_dataset

    augmented = tmp_path / "aug"
    augment(AugmentConfig(source=door_dataset, out=augmented, episodes=[0], concat_state=True))
    view = open_dataset(augmented)
    spec = ObservationSpec.from_features(view.features)
    assert len(spec.state_names) == 27 and "observation.handle_pos" in spec.handle_keys
    env = make_door_env(DoorEnvConfig(cameras=spec.cameras, image_size=spec.image_size))
    obs = reset_door_env(env, view.extras(0).ep_meta["seed"])
    build, expert = ObservationBuilder(spec), DoorExpert()
    build.reset(env)
    expert.reset(env)
    recorded = view.column(0, "observation.state")
    for t in range(25):
        live = build(env, obs)
        np.testing.assert_allclose(live["observation.state"], recorded[t], atol=1e-5)
        np.testing.assert_allclose(live["observation.handle_pos"], live["observation.state"][16:19])
        obs, *_ = env.step(expert.act(live))


def test_checkpoint_scored_on_its_training_episodes_is_refused_or_flagged(
    act_checkpoint, door_dataset, tmp_path
):
    spec = f"lerobot:{act_checkpoint}"
    train_config = json.loads((act_checkpoint / "train_config.json").read_text())
    assert train_config["dataset"]["episodes"] == [0, 1]
    with pytest.raises(EvalError, match=r"trained on episodes 0-1 .* --allow-training-episodes"):
        eval_offline(
            OfflineEvalConfig(policy=spec, dataset=door_dataset, out=tmp_path / "a", episodes=None)
        )
    assert not (tmp_path / "a").exists()
    flagged = eval_offline(
        OfflineEvalConfig(
            policy=spec,
            dataset=door_dataset,
            out=tmp_path / "b",
            episodes=[1],
            allow_training_episodes=True,
        )
    )
    assert flagged["held_out"]["held_out"] is False
    assert flagged["held_out"]["scored_training_episodes"] == [1]


def test_offline_errors_each_under_its_own_name(act_checkpoint, door_dataset, tmp_path):
    """One-step = first chunk step from every frame; the whole chunk from every frame; the
    open-loop queue; normalised by the dataset's action std; constant baseline beside."""
    import numpy as np

    from demoforge.evaluators.policies.lerobot_policy import LeRobotPolicy
    from demoforge.pipelines.evaluate import _dataset_observations
    from demoforge.pipelines.machinery.dataset_io import open_dataset

    summary = eval_offline(
        OfflineEvalConfig(
            policy=f"lerobot:{act_checkpoint}",
            dataset=door_dataset,
            out=tmp_path / "o",
            episodes=[2],
        )
    )
    errors = summary["errors"]
    assert set(errors) == {"one_step", "chunk_every_frame", "open_loop_queue"}
    view = open_dataset(door_dataset)
    frames = view.episode(2).length
    horizon = summary["chunk_mse_by_horizon"]
    assert horizon["pairs"] == [frames - h for h in range(10)]  # a chunk at every frame
    assert errors["chunk_every_frame"]["frames"] == sum(horizon["pairs"])
    assert horizon["nmse_mean"][0] == pytest.approx(errors["one_step"]["nmse_mean"])
    # recompute the one-step error from the policy itself, frame by frame
    policy = LeRobotPolicy(act_checkpoint)
    observations = _dataset_observations(view, 2, policy.observation_spec(view.fps))
    first = np.stack([policy.predict_chunk(o)[0] for o in observations])
    recorded = view.column(2, "action")
    expected = ((first - recorded) ** 2).mean(axis=0)
    assert list(errors["one_step"]["mse"].values()) == pytest.approx(expected, rel=1e-5)
    std = np.asarray(summary["action_std"])
    nmse = list(errors["one_step"]["nmse"].values())
    assert nmse == pytest.approx(expected / std**2, rel=1e-5)
    # the open-loop queue is a different quantity, not the headline
    assert errors["open_loop_queue"]["mse"] != errors["one_step"]["mse"]


def test_constant_baseline_and_balanced_gripper_accuracy(door_dataset, tmp_path):
    summary = eval_offline(
        OfflineEvalConfig(policy="zero", dataset=door_dataset, out=tmp_path / "z")
    )
    base, zero = summary["baseline_constant"], summary["errors"]["one_step"]
    names = summary["action_names"]
    # the dataset's mean action scored on every frame of the dataset: nmse 1 per arm dim
    assert [base["nmse"][n] for n in names[:-1]] == pytest.approx([1.0] * 6)
    # a policy that never closes is right on the open frames only: balanced accuracy 0.5
    assert zero["gripper_balanced_accuracy"] == 0.5 == base["gripper_balanced_accuracy"]
    assert 0 < zero["gripper_accuracy"] < 1


def wrong_width_policy():
    """A ``python:`` policy whose actions have 6 dims (the Door dataset's have 7)."""
    import numpy as np

    class SixDims:
        name = "six"

        def reset(self, env):
            return None

        def act(self, observation):
            return np.zeros(6)

    return SixDims()


def test_policy_with_another_action_dimension_is_a_clear_error(door_dataset, tmp_path):
    from typer.testing import CliRunner

    from demoforge.pipelines.cli import app

    result = CliRunner().invoke(
        app,
        [
            "eval",
            "offline",
            "--policy",
            f"python:{__name__}:wrong_width_policy",
            "--dataset",
            str(door_dataset),
            "--out",
            str(tmp_path / "w"),
            "--episodes",
            "1",
        ],
    )
    assert result.exit_code == 2, result.output
    assert "predicts 6-d actions but the dataset's action has 7 dims (episode 1, frame 0)" in (
        " ".join(result.output.split())
    )
    assert not (tmp_path / "w").exists()


def test_compare_prints_a_table_and_json_on_request(tmp_path):
    from typer.testing import CliRunner

    from demoforge.pipelines.cli import app

    for policy in ("zero", "random"):
        eval_sim(SimEvalConfig(policy=policy, out=tmp_path / policy, episodes=2, max_steps=5))
    runner = CliRunner()
    table = runner.invoke(
        app, ["eval", "compare", str(tmp_path / "zero"), str(tmp_path / "random")]
    )
    assert table.exit_code == 0 and "exact McNemar p" in table.output and "{" not in table.output
    raw = runner.invoke(
        app,
        ["eval", "compare", str(tmp_path / "zero"), str(tmp_path / "random"), "--format", "json"],
    )
    assert json.loads(raw.output)["shared_seeds"] == 2


def test_training_episodes_follow_lerobots_eval_split(door_dataset):
    from demoforge.pipelines.evaluate import TrainingRecord, _trained_episodes
    from demoforge.pipelines.machinery.dataset_io import open_dataset

    view = open_dataset(door_dataset)
    record = TrainingRecord(Path("train_config.json"), door_dataset, None, 0.34)
    # one task, 3 episodes: lerobot holds out the last ceil(3 * 0.34) = 2
    assert _trained_episodes(record, view) == [0]
    assert _trained_episodes(TrainingRecord(record.path, door_dataset, [1, 2], 0.0), view) == [1, 2]
