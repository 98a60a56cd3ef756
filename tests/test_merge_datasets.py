"""``demoforge merge``: lerobot merges the data and videos, the saved simulator states follow
the episodes they belong to (checked by replaying them: augment's fidelity check compares
the replayed end effector with the recorded one), the inputs stay as they were, and inputs
whose episodes cannot share a dataset are refused, naming the file."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from demoforge.data_cards.card import read_card_meta
from demoforge.pipelines.augment import AugmentConfig, augment
from demoforge.pipelines.collect import CollectConfig, collect
from demoforge.pipelines.machinery.dataset_io import load_lerobot, open_dataset
from demoforge.pipelines.machinery.extras import read_dataset_meta, read_episode_extras
from tests.conftest import SMALL_ENV
from tests.test_nothing_lost import assert_refused, demoforge, tree_hash


@pytest.fixture(scope="module")
def second_dataset(tmp_path_factory) -> Path:
    """One short episode of another seed: a dataset the door dataset's episodes can join."""
    out = tmp_path_factory.mktemp("second") / "second"
    collect(CollectConfig(out=out, episodes=1, seed=11, max_steps=40, env=SMALL_ENV))
    return out


def _states(root: Path, episode: int) -> np.ndarray:
    view = open_dataset(root)
    return read_episode_extras(view.extras_dir, episode, view.episode(episode).length).states


def test_merge_keeps_each_episodes_saved_states(door_dataset, second_dataset, tmp_path):
    before = {p: tree_hash(p) for p in (door_dataset, second_dataset)}
    out = tmp_path / "merged"
    result = demoforge("merge", second_dataset, door_dataset, "--out", out)
    assert result.returncode == 0, result.stderr
    assert f"wrote {out}: 4 episodes" in result.stderr and "with extras/" in result.stderr

    merged = load_lerobot(out)  # lerobot's own reader
    assert merged.meta.total_episodes == 4
    lengths = [open_dataset(second_dataset).episode(0).length] + [
        e.length for e in open_dataset(door_dataset).episodes
    ]
    assert [e.length for e in open_dataset(out).episodes] == lengths
    # input order, then episode order: the second dataset's episode first, then the door's
    for new, root, old in ((0, second_dataset, 0), (1, door_dataset, 0), (3, door_dataset, 2)):
        np.testing.assert_array_equal(_states(out, new), _states(root, old))
        meta = json.loads((out / "extras" / f"episode_{new:06d}" / "ep_meta.json").read_text())
        assert meta.get("episode_index", new) == new
    first_frame = merged[merged.meta.episodes["dataset_from_index"][1]]
    door_frame = load_lerobot(door_dataset)[0]
    np.testing.assert_array_equal(first_frame["observation.state"], door_frame["observation.state"])
    assert (
        read_dataset_meta(out / "extras")["env_kwargs"]
        == read_dataset_meta(door_dataset / "extras")["env_kwargs"]
    )

    # the states replay into the episodes they sit beside: augment's fidelity check passes
    report = augment(AugmentConfig(source=out, out=tmp_path / "aug", episodes=[0, 3]))
    assert report.max_eef_error is not None and report.max_eef_error < 1e-3

    step = read_card_meta(out).provenance[-1]
    assert step.step == "merge"
    assert step.parameters["inputs"] == [str(second_dataset), str(door_dataset)]
    assert {p: tree_hash(p) for p in (door_dataset, second_dataset)} == before


def _copy(door_dataset: Path, tmp_path: Path, name: str) -> Path:
    copy = tmp_path / name
    shutil.copytree(door_dataset, copy)
    return copy


def test_merge_refuses_inputs_that_cannot_share_a_dataset(door_dataset, tmp_path):
    other_fps = _copy(door_dataset, tmp_path, "fps")
    info = json.loads((other_fps / "meta" / "info.json").read_text())
    (other_fps / "meta" / "info.json").write_text(json.dumps({**info, "fps": info["fps"] + 1}))
    no_extras = _copy(door_dataset, tmp_path, "no extras")
    shutil.rmtree(no_extras / "extras")
    other_env = _copy(door_dataset, tmp_path, "it's <env>")
    meta_path = other_env / "extras" / "dataset_meta.json"
    meta = json.loads(meta_path.read_text())
    meta["env_kwargs"] = {**meta["env_kwargs"], "placement": "elsewhere"}
    meta_path.write_text(json.dumps(meta))
    out = tmp_path / "merged"
    for bad, needle in (
        (other_fps, "fps"),
        (no_extras, "no extras/"),
        (other_env, "another environment"),
    ):
        line = assert_refused(demoforge("merge", door_dataset, bad, "--out", out), needle)
        assert str(bad) in line
    assert_refused(demoforge("merge", door_dataset, "--out", out), "at least two")
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fps", "it's <env>", "no extras"]


def test_a_path_lerobots_video_merge_cannot_list_is_refused_naming_it(door_dataset, tmp_path):
    quoted = _copy(door_dataset, tmp_path, "q'uote")
    before = tree_hash(quoted)
    for inputs, out, named in (
        ((door_dataset, quoted), tmp_path / "m", quoted),
        ((door_dataset, door_dataset), tmp_path / "m'q", tmp_path / "m'q"),
    ):
        line = assert_refused(demoforge("merge", *inputs, "--out", out), "a quote (')")
        assert str(named) in line and not out.exists()
    assert tree_hash(quoted) == before


def test_a_damaged_input_file_is_named_before_lerobot_reads_it(door_dataset, tmp_path):
    out = tmp_path / "merged"
    for name, relative in (
        ("episodes", next(p for p in (door_dataset / "meta" / "episodes").rglob("*.parquet"))),
        ("tasks", door_dataset / "meta" / "tasks.parquet"),
        ("stats", door_dataset / "meta" / "stats.json"),
        ("video", next(p for p in (door_dataset / "videos").rglob("*.mp4"))),
        ("states", door_dataset / "extras" / "episode_000001" / "states.npz"),
    ):
        bad = _copy(door_dataset, tmp_path, name)
        damaged = bad / relative.relative_to(door_dataset)
        damaged.write_bytes(damaged.read_bytes()[: len(damaged.read_bytes()) // 3])
        line = assert_refused(demoforge("merge", door_dataset, bad, "--out", out), str(damaged))
        assert "internal error" not in line and not out.exists()
