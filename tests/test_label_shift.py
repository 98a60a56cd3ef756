"""Visual shifts change what the camera sees and nothing else; collect --action-free and
--visual-shift write stand-ins for generated videos."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from demoforge.evaluators.sim_env import DoorEnvConfig, flat_state, make_door_env, reset_door_env
from demoforge.evaluators.visual_shift import VISUAL_SHIFTS, apply_visual_shift
from demoforge.pipelines.cli import app
from demoforge.pipelines.machinery.dataset_io import load_lerobot

runner = CliRunner()


@pytest.fixture(scope="module")
def env():
    env = make_door_env(DoorEnvConfig(image_size=48))
    yield env
    env.close()


@pytest.fixture(scope="module")
def reference(env):
    obs = reset_door_env(env, 7)
    return obs["agentview_image"].copy(), flat_state(env)


@pytest.mark.parametrize("kind", [k for k in VISUAL_SHIFTS if k != "none"])
def test_shift_changes_pixels_not_physics_and_is_seeded(kind, env, reference):
    image0, state0 = reference
    env.demoforge_visual_shift = kind  # what make_door_env(DoorEnvConfig(visual_shift=kind)) sets
    obs = reset_door_env(env, 7)
    np.testing.assert_array_equal(flat_state(env), state0)
    diff = np.abs(obs["agentview_image"].astype(int) - image0).mean()
    assert diff > 1.0, f"{kind}: image unchanged ({diff:.2f})"
    again = reset_door_env(env, 7)["agentview_image"]
    np.testing.assert_array_equal(again, obs["agentview_image"])  # same seed, same shift
    other = reset_door_env(env, 8)["agentview_image"]
    assert not np.array_equal(other, obs["agentview_image"])
    env.demoforge_visual_shift = "none"


def test_config_carries_the_shift_to_the_env(env, reference):
    """make_door_env applies the config's shift at each reset: the same images as the shift set
    by hand above, a different image from the unshifted env, the same physics."""
    image0, state0 = reference
    shifted = make_door_env(DoorEnvConfig(image_size=48, visual_shift="camera"))
    try:
        image = reset_door_env(shifted, 7)["agentview_image"]
        np.testing.assert_array_equal(flat_state(shifted), state0)
    finally:
        shifted.close()
    assert not np.array_equal(image, image0)
    env.demoforge_visual_shift = "camera"
    try:
        np.testing.assert_array_equal(image, reset_door_env(env, 7)["agentview_image"])
    finally:
        env.demoforge_visual_shift = "none"


def test_unknown_shift_is_an_error():
    with pytest.raises(ValueError, match="unknown visual shift 'fog'"):
        apply_visual_shift(None, "fog", 0)


def test_collect_action_free_with_a_visual_shift(tmp_path):
    out = tmp_path / "af"
    args = ["collect", "--out", str(out), "--episodes", "1", "--image-size", "48"]
    args += ["--max-steps", "20", "--action-free", "--visual-shift", "light"]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "collect: 1/1, " in result.output  # the progress line a log gets
    info = json.loads((out / "meta" / "info.json").read_text())
    assert "action" not in info["features"]
    assert load_lerobot(out).meta.total_frames == 20
    assert (out / "ground_truth" / "actions.parquet").exists()
    assert (out / "extras" / "episode_000000" / "states.npz").exists()
    assert (
        json.loads((out / "meta" / "demoforge.json").read_text())["provenance"][0]["parameters"][
            "env"
        ]["visual_shift"]
        == "light"
    )
    assert not list(tmp_path.glob(".af*"))  # the with-actions copy is gone
    bad = runner.invoke(app, ["collect", "--out", str(tmp_path / "x"), "--visual-shift", "fog"])
    assert bad.exit_code == 2 and "'fog' is not one of 'none'" in " ".join(bad.output.split())
