"""The collected Door dataset, read back with lerobot's own LeRobotDataset and our reader."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from demoforge.evaluators.sim_env import ACTION_NAMES, STATE_NAMES
from demoforge.extractors.doors import discover_doors, find_eef
from demoforge.extractors.replay import replay
from demoforge.extractors.scene import load_model
from demoforge.pipelines.collect import TASK, CollectConfig, collect
from demoforge.pipelines.machinery.atomic import OutputExistsError
from demoforge.pipelines.machinery.dataset_io import load_lerobot, open_dataset
from tests.conftest import SMALL_ENV


def test_lerobot_loads_collected_dataset(door_dataset):
    ds = load_lerobot(door_dataset)
    view = open_dataset(door_dataset)
    assert ds.num_episodes == 3
    assert len(ds) == sum(ep.length for ep in view.episodes) == view.info["total_frames"]
    assert ds.meta.features["observation.state"]["names"] == STATE_NAMES
    assert ds.meta.features["action"]["names"] == ACTION_NAMES
    first, last = ds[0], ds[len(ds) - 1]
    assert first["observation.state"].shape == (16,)
    assert first["action"].shape == (7,)
    assert first["task"] == TASK
    image = first["observation.images.agentview"]
    assert tuple(image.shape) == (3, 48, 48)
    assert float(image.std()) > 0.01, "decoded frame is blank"
    # the door moves during the episode, so first and last frames differ
    assert (
        float(
            (first["observation.images.agentview"] - last["observation.images.agentview"])
            .abs()
            .mean()
        )
        > 0.005
    )
    assert bool(last["next.done"]) and not bool(first["next.done"])


def test_every_episode_opens_the_door(door_dataset):
    view = open_dataset(door_dataset)
    for ep in view.episodes:
        meta = view.extras(ep.index).ep_meta
        assert meta["success"], meta
        assert meta["final_door_openness"] >= 0.9
        assert meta["seed"] == ep.index
        success = view.column(ep.index, "next.success")
        assert success[-1] == 1


def test_door_placement_varies_with_seed(door_dataset):
    view = open_dataset(door_dataset)
    placements = [view.extras(ep.index).ep_meta["door_placement"]["pos"] for ep in view.episodes]
    assert len({tuple(np.round(p, 4)) for p in placements}) == len(placements)


def test_replayed_states_reproduce_recorded_eef_position(door_dataset):
    view = open_dataset(door_dataset)
    worst = 0.0
    for ep in view.episodes:
        extras = view.extras(ep.index)
        model = load_model(extras.model_path)
        doors = discover_doors(model)
        result = replay(model, extras.states, doors, 0, find_eef(model))
        recorded = view.column(ep.index, "observation.state")[:, :3]
        worst = max(worst, float(np.abs(result.eef_pos - recorded).max()))
    print(f"max replay eef error: {worst:.2e} m")
    assert worst < 1e-5  # float32 storage of the recorded state


def test_states_are_recorded_for_every_frame(door_dataset):
    view = open_dataset(door_dataset)
    states = np.load(door_dataset / "extras" / "episode_000000" / "states.npz")["states"]
    model = load_model(view.extras(0).model_path)
    assert states.shape == (view.episode(0).length + 1, 1 + model.nq + model.nv)
    meta = json.loads((door_dataset / "extras" / "dataset_meta.json").read_text())
    assert meta["env_name"] == "Door" and meta["env_kwargs"]["use_latch"] is False


def test_collect_refuses_existing_output_and_leaves_it(door_dataset, tmp_path):
    target = tmp_path / "exists"
    target.mkdir()
    (target / "keep.txt").write_text("mine")
    with pytest.raises(OutputExistsError):
        collect(CollectConfig(out=target, episodes=1, env=SMALL_ENV))
    assert (target / "keep.txt").read_text() == "mine"


def test_failed_collect_leaves_nothing(tmp_path):
    bad = CollectConfig(
        out=tmp_path / "bad",
        episodes=1,
        max_steps=5,
        env=SMALL_ENV.__class__(cameras=("no_such_camera",)),
    )
    with pytest.raises(Exception, match="no_such_camera"):
        collect(bad)
    assert list(tmp_path.iterdir()) == []


def test_card_describes_collected_dataset(door_dataset):
    card = (door_dataset / "README.md").read_text()
    assert card.startswith("---\n")
    assert "| episodes | 3 |" in card
    assert "expert success rate | 100.0% (3/3)" in card
    assert "`observation.state`" in card and "eef_pos_x" in card
    assert "demoforge collect" in card or "command:" in card


def test_copy_is_independent(door_dataset, tmp_path):
    # a dataset folder is self-contained: a copy elsewhere still loads
    copy = tmp_path / "copy"
    shutil.copytree(door_dataset, copy)
    assert load_lerobot(copy).num_episodes == 3


@pytest.mark.sim  # renders frames
def test_encoded_videos_are_checked_against_the_rendered_frames(tmp_path):
    """collect decodes every video it wrote: a faithful encode passes, frames that do not
    match (a corrupt encode) are named with the file and the episode's seed."""
    import dataclasses

    from demoforge.pipelines.collect import (
        TASK,
        dataset_features,
        expert_rollout,
        rollout_frames,
        video_problem,
    )
    from demoforge.pipelines.machinery.dataset_io import write_dataset

    rollout = expert_rollout(SMALL_ENV, seed=3, max_steps=8, settle_steps=10)
    root = tmp_path / "ds"
    write_dataset(
        root,
        fps=SMALL_ENV.control_freq,
        features=dataset_features(SMALL_ENV),
        robot_type="panda",
        episodes=[(rollout_frames(rollout, SMALL_ENV), TASK)],
    )
    assert video_problem(root, [rollout]) is None
    images = {cam: 255 - frames for cam, frames in rollout.images.items()}
    problem = video_problem(root, [dataclasses.replace(rollout, images=images)])
    assert problem is not None and "seed 3" in problem and ".mp4" in problem


def test_a_corrupt_recording_is_recorded_again_from_a_new_env(tmp_path, monkeypatch, caplog):
    """A render glitch (a noise frame) in the first recording of a shard is caught by the
    decode check and the shard is recorded again from a new env: the output matches the
    simulator, the retry is logged with the frame, and a second glitch is an error."""
    import dataclasses
    import logging

    import demoforge.pipelines.collect as collect_module
    from demoforge.pipelines.machinery.dataset_io import open_dataset, read_video_frames
    from demoforge.pipelines.machinery.shards import ShardError

    real_rollout, glitches = collect_module.expert_rollout, []

    def glitching_rollout(*args, **kwargs):
        rollout = real_rollout(*args, **kwargs)
        if len(glitches) < glitches_wanted:
            glitches.append(kwargs.get("fresh_env", False))
            noise = np.random.default_rng(0).integers(0, 256, rollout.images["agentview"][5].shape)
            images = rollout.images["agentview"].copy()
            images[5] = noise.astype(np.uint8)
            rollout = dataclasses.replace(rollout, images={"agentview": images})
        return rollout

    monkeypatch.setattr(collect_module, "expert_rollout", glitching_rollout)
    glitches_wanted = 1
    out = tmp_path / "door"
    with caplog.at_level(logging.WARNING, logger="demoforge.pipelines.collect"):
        collect(CollectConfig(out=out, episodes=1, seed=4, max_steps=12, env=SMALL_ENV))
    assert glitches == [False]
    assert "frame 5" in caplog.text and "seed 4" in caplog.text
    clean = real_rollout(SMALL_ENV, 4, 12, 10).images["agentview"]
    path, start, stop = open_dataset(out).episode(0).videos["observation.images.agentview"]
    decoded = read_video_frames(path, start, stop).astype(np.float32)
    assert np.abs(decoded - clean).mean(axis=(1, 2, 3)).max() < collect_module.VIDEO_TOLERANCE

    glitches.clear()
    glitches_wanted = 2
    with pytest.raises(ShardError, match="seed 4.*frame 5.*recording and encoding again"):
        collect(
            CollectConfig(out=tmp_path / "bad", episodes=1, seed=4, max_steps=12, env=SMALL_ENV)
        )
    assert glitches == [False, True] and not (tmp_path / "bad").exists()


def test_soft_reset_episodes_equal_hard_reset_episodes():
    """collect resets softly (the door pose re-sampled into the same model): two seeds in a
    row give the states, frames and model XML that hard resets give."""
    from demoforge.evaluators.policies.expert import DoorExpert
    from demoforge.evaluators.rollout import run_episode
    from demoforge.evaluators.sim_env import make_door_env
    from demoforge.pipelines.collect import _WORKER_ENVS, expert_rollout

    hard_env = make_door_env(SMALL_ENV)
    assert hard_env.hard_reset
    for seed in (5, 6):
        soft = expert_rollout(SMALL_ENV, seed, max_steps=8, settle_steps=10)
        assert not _WORKER_ENVS[SMALL_ENV].hard_reset
        hard = run_episode(hard_env, SMALL_ENV, DoorExpert(), seed, 8, 10)
        assert soft.placement == hard.placement and soft.model_xml == hard.model_xml
        np.testing.assert_array_equal(soft.states, hard.states)
        np.testing.assert_array_equal(soft.images["agentview"], hard.images["agentview"])
    hard_env.close()


def test_action_noise_is_seeded_executed_and_recorded():
    """--action-noise (DART): 0 is the clean expert exactly; > 0 changes the arm actions, the
    same way for the same seed, and the recorded actions are the executed ones: replayed from
    the saved initial state they reproduce the saved states (the pre-noise actions do not)."""
    from demoforge.evaluators.policies.replay import RecordedEpisode, ReplayPolicy
    from demoforge.evaluators.rollout import run_episode
    from demoforge.evaluators.sim_env import make_door_env
    from demoforge.pipelines.collect import expert_rollout

    steps, seed = 30, 5
    clean = expert_rollout(SMALL_ENV, seed, steps, settle_steps=10)
    zero = expert_rollout(SMALL_ENV, seed, steps, settle_steps=10, action_noise=0.0)
    np.testing.assert_array_equal(zero.actions, clean.actions)
    np.testing.assert_array_equal(zero.states, clean.states)
    noisy = expert_rollout(SMALL_ENV, seed, steps, settle_steps=10, action_noise=0.3)
    again = expert_rollout(SMALL_ENV, seed, steps, settle_steps=10, action_noise=0.3)
    other = expert_rollout(SMALL_ENV, seed + 1, steps, settle_steps=10, action_noise=0.3)
    np.testing.assert_array_equal(again.actions, noisy.actions)
    np.testing.assert_array_equal(again.states, noisy.states)
    assert noisy.placement == clean.placement  # the noise does not touch the env's draws
    arm_change = np.abs(noisy.actions[:, :6] - clean.actions[:, :6])
    assert arm_change.mean() > 0.1 and np.abs(noisy.actions[:, :6]).max() <= 1.0
    assert not np.allclose(other.actions[:, :6] - noisy.actions[:, :6], 0)

    env = make_door_env(SMALL_ENV)
    try:

        def replay_error(actions, recorded):
            episode = RecordedEpisode("x", 0, actions, recorded.states[:1], recorded.model_xml)
            states = run_episode(env, SMALL_ENV, ReplayPolicy(episode), seed, steps, 10).states
            return float(np.abs(states - recorded.states).max())

        # a clean episode's own replay sets the bar: from the saved state it drifts ~5e-3
        # (qvel; ~3e-3 qpos) over 30 steps, the noise or not
        fidelity = replay_error(clean.actions, clean)
        worst = replay_error(noisy.actions, noisy)
        without = replay_error(clean.actions, noisy)  # actions that were not the executed ones
    finally:
        env.close()
    print(f"replay: clean {fidelity:.2e}, noisy {worst:.2e}, noisy states from clean {without:.2e}")
    assert worst < max(2 * fidelity, 1e-6) and worst < 1e-2 and without > 0.1


def test_noisy_actions_perturb_the_arm_only_and_restart_at_reset():
    from demoforge.evaluators.policies.noise import NoisyActions

    class Constant:
        name, needs_sim = "constant", True

        def reset(self, env):
            return None

        def act(self, observation):
            return np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.95, 1.0])

    noisy = NoisyActions(Constant(), 0.3, seed=7)
    noisy.reset(None)
    first = np.stack([noisy.act({}) for _ in range(2000)])
    noisy.reset(None)
    second = np.stack([noisy.act({}) for _ in range(2000)])
    np.testing.assert_array_equal(first, second)
    assert noisy.needs_sim and (first[:, 6] == 1.0).all()
    assert abs(first[:, :5].std() - 0.3) < 0.02 and abs(first[:, :5].mean()) < 0.02
    assert first[:, 5].max() == 1.0  # clipped to the controller's range, as executed
    other = NoisyActions(Constant(), 0.3, seed=8)
    assert not np.array_equal(other.act({}), first[0])
