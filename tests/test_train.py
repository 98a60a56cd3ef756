"""``demoforge train`` as a front end to lerobot-train (presets, policy options, threads, loss
progress) and the data filters the training recipes rely on (collect --drop-failed)."""

from __future__ import annotations

import json

import pytest
import torch
from typer.testing import CliRunner

from demoforge.evaluators.sim_env import DoorEnvConfig
from demoforge.pipelines.cli import app
from demoforge.pipelines.collect import CollectConfig, collect
from demoforge.pipelines.machinery.dataset_io import load_lerobot, open_dataset
from demoforge.pipelines.train import (
    PRESETS,
    TrainConfig,
    read_log_progress,
    thread_env,
    train_command,
)

runner = CliRunner()


def _policy_args(cfg: TrainConfig, tmp_path) -> dict[str, str]:
    args = train_command(cfg, tmp_path / "run")
    return dict(a.removeprefix("--").split("=", 1) for a in args[1:] if "=" in a)


def test_the_preset_sets_the_recipe_and_explicit_options_override_it(door_dataset, tmp_path):
    preset = PRESETS["door-state"]
    args = _policy_args(TrainConfig(door_dataset, tmp_path / "out", preset="door-state"), tmp_path)
    assert args["steps"] == str(preset.steps) and args["batch_size"] == str(preset.batch_size)
    assert args["policy.optimizer_lr"] == "0.0003" and args["policy.n_action_steps"] == "1"
    assert args["policy.pretrained_backbone_weights"] == "null"  # never the network
    custom = TrainConfig(
        door_dataset,
        tmp_path / "out",
        preset="door-state",
        steps=7,
        policy_kwargs={"optimizer_lr": 1e-3, "chunk_size": 5},
    )
    args = _policy_args(custom, tmp_path)
    assert (args["steps"], args["policy.optimizer_lr"], args["policy.chunk_size"]) == (
        "7",
        "0.001",
        "5",
    )
    assert args["policy.dim_model"] == "64"  # the rest of the preset stays


def test_another_policy_type_drops_the_presets_act_fields(door_dataset, tmp_path):
    args = _policy_args(
        TrainConfig(door_dataset, tmp_path / "o", preset="door-state", policy="diffusion"),
        tmp_path,
    )
    assert args["policy.type"] == "diffusion" and "policy.dim_model" not in args
    assert args["policy.pretrained_backbone_weights"] == "null"


def test_unknown_policy_option_is_refused_before_training(door_dataset, tmp_path):
    out = tmp_path / "ckpt"
    result = runner.invoke(
        app, ["train", str(door_dataset), str(out), "--policy-option", "dim_modle=32"]
    )
    assert result.exit_code == 2, result.output
    assert "act has no option dim_modle" in result.output
    assert not out.exists()
    result = runner.invoke(app, ["train", str(door_dataset), str(out), "--preset", "fast"])
    assert result.exit_code == 2
    assert "'fast' is not one of 'tiny-act'" in " ".join(result.output.split())


def test_threads_and_log_progress(tmp_path):
    assert thread_env(1) == {
        "OMP_NUM_THREADS": "1",
        "MKL_NUM_THREADS": "1",
        "OPENBLAS_NUM_THREADS": "1",
    }
    log = tmp_path / "log.txt"
    log.write_bytes(
        b"INFO step:10 smpl:640 ep:9 epch:0.13 loss:1.234 grdn:3.1 lr:3.0e-04\n"
        b"Training:  40%|####      | 20/50 [00:02<00:03]"
    )
    assert read_log_progress(log) == (20, 1.234)
    assert read_log_progress(tmp_path / "missing.txt") == (0, None)


def test_cli_training_writes_the_requested_config(door_dataset, tmp_path):
    """A real lerobot-train run of 2 steps: the checkpoint's config holds what was asked."""
    out = tmp_path / "ckpt"
    result = runner.invoke(
        app,
        [
            "train", str(door_dataset), str(out), "--preset", "door-state", "--steps", "2",
            "--batch-size", "4", "--lr", "0.001", "--chunk-size", "4", "--n-action-steps", "2",
            "--policy-option", "kl_weight=5", "--episodes", "0-1",
        ],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    config = json.loads((out / "pretrained_model" / "config.json").read_text())
    assert config["optimizer_lr"] == 0.001 and config["chunk_size"] == 4
    assert config["n_action_steps"] == 2 and config["kl_weight"] == 5
    assert config["dim_model"] == 64 and config["use_vae"] is False
    assert config["pretrained_backbone_weights"] is None


def test_drop_failed_leaves_failed_episodes_out_and_the_card_counts_them(tmp_path):
    # at the wide placement the expert opens the door of seeds 0 and 2 and fails seed 1
    env = DoorEnvConfig(placement="wide", cameras=())
    keep = collect(CollectConfig(tmp_path / "keep", episodes=3, max_steps=100, env=env))
    drop = collect(
        CollectConfig(tmp_path / "drop", episodes=3, max_steps=100, env=env, drop_failed=True)
    )
    failed = keep.attempted - keep.successes
    assert 0 < failed < 3, "some seeds should fail and others not"
    assert drop.successes == keep.successes and drop.dropped == failed
    assert drop.episodes == keep.successes and drop.success_rate == keep.success_rate
    view = open_dataset(drop.out)
    kept_seeds = [
        json.loads(p.read_text())["seed"] for p in sorted(drop.out.glob("extras/*/ep_meta.json"))
    ]
    kept_view = open_dataset(keep.out)
    succeeded = [
        json.loads(p.read_text())["seed"]
        for p in sorted(keep.out.glob("extras/*/ep_meta.json"))
        if json.loads(p.read_text())["success"]
    ]
    assert kept_seeds == succeeded and len(view.episodes) == len(succeeded)
    assert len(kept_view.episodes) == 3
    assert load_lerobot(drop.out).num_episodes == len(succeeded)
    card = (drop.out / "README.md").read_text()
    assert f"{failed} dropped" in card


def test_drop_failed_with_no_success_writes_nothing(tmp_path):
    cfg = CollectConfig(
        tmp_path / "none", episodes=2, max_steps=3, env=DoorEnvConfig(cameras=()), drop_failed=True
    )
    with pytest.raises(ValueError, match="every expert episode failed"):
        collect(cfg)
    assert not (tmp_path / "none").exists()


@pytest.fixture(scope="module")
def state_dataset(door_dataset, tmp_path_factory):
    """The door dataset with handle features as environment state and no video."""
    from demoforge.pipelines.augment import AugmentConfig, augment

    out = tmp_path_factory.mktemp("state") / "door_state"
    augment(AugmentConfig(door_dataset, out, as_environment_state=True, videos=False))
    return out


def _same_item(a: dict, b: dict) -> bool:
    return set(a) == set(b) and all(
        torch.equal(a[k], b[k]) if isinstance(a[k], torch.Tensor) else a[k] == b[k] for k in a
    )


def test_cached_items_equal_lerobots_own_at_every_index(state_dataset):
    """Chunk windows padded at episode ends, an episode filter, and a second (cached) read."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from demoforge.pipelines.machinery.cached_items import ItemCache, cache_items

    window = {"action": [i / 20 for i in range(10)], "observation.state": [-0.05, 0.0]}
    for episodes in (None, [1, 2]):
        plain = LeRobotDataset("local/s", root=state_dataset, delta_timestamps=window,
                               episodes=episodes)  # fmt: skip
        cached = cache_items(
            LeRobotDataset(
                "local/s", root=state_dataset, delta_timestamps=window, episodes=episodes
            )  # fmt: skip
        )
        assert isinstance(cached, ItemCache) and len(cached) == len(plain)
        assert cached.meta.total_episodes == plain.meta.total_episodes  # attributes pass through
        for _ in range(2):  # served from the cache, twice
            for i in range(len(plain)):
                assert _same_item(cached[i], plain[i]), (episodes, i)
        assert plain[len(plain) - 1]["action_is_pad"].any()  # the padding was exercised


def test_cache_is_skipped_for_video_and_over_the_limit(door_dataset, state_dataset):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from demoforge.pipelines.machinery.cached_items import ItemCache, cache_items

    assert not isinstance(cache_items(LeRobotDataset("local/v", root=door_dataset)), ItemCache)
    small = LeRobotDataset("local/s", root=state_dataset)
    assert not isinstance(cache_items(small, max_bytes=100), ItemCache)


def test_training_runs_through_the_item_cache(state_dataset, tmp_path):
    """lerobot-train's own loop with the cached dataset: it trains and says it cached."""
    from demoforge.pipelines.train import train_policy

    cfg = TrainConfig(state_dataset, tmp_path / "ckpt", preset="door-state", steps=3,
                      batch_size=8)  # fmt: skip
    assert "demoforge.pipelines.machinery.cached_items" in train_command(cfg, tmp_path / "run")
    checkpoint = train_policy(cfg)
    assert (checkpoint / "model.safetensors").exists()
    assert "items cached in memory" in (tmp_path / "ckpt" / "train_log.txt").read_text()
