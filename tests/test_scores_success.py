"""One success definition (the task's: target door >= 0.9 of its range), every criterion per
episode, and progress measures, with the real simulator."""

from __future__ import annotations

import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from demoforge.evaluators.policies.expert import DoorExpert, ExpertParams
from demoforge.pipelines.cli import app
from demoforge.pipelines.evaluate import SimEvalConfig, eval_sim


def half_open_expert() -> DoorExpert:
    """The scripted expert, stopping its pull at 80% openness (robosuite's own success, hinge
    > 0.3 rad, is 75%): a ``python:`` policy for these tests."""
    return DoorExpert(params=ExpertParams(open_target=0.8))


HALF_OPEN = f"python:{__name__}:half_open_expert"


def test_an_expert_that_stops_below_0_9_does_not_count(tmp_path):
    summary = eval_sim(
        SimEvalConfig(policy=HALF_OPEN, out=tmp_path / "half", episodes=2, max_steps=90)
    )
    assert summary["criterion"] == "target-door" and summary["threshold"] == 0.9
    assert summary["successes"] == 0
    rows = pq.read_table(tmp_path / "half" / "episodes.parquet").to_pylist()
    for row in rows:
        assert 0.78 <= row["max_door_openness"] < 0.9
        assert row["success"] is False and row["success_target_door"] is False
        assert row["success_env"] is True  # robosuite's 0.3 rad would have counted it
        assert row["steps"] == 90  # not ended early on a criterion that is not scored
    assert summary["successes_by_criterion"]["env"] == 2


def test_env_criterion_is_scored_only_when_asked_and_records_no_threshold(tmp_path):
    summary = eval_sim(
        SimEvalConfig(
            policy=HALF_OPEN, out=tmp_path / "env", episodes=1, max_steps=90, success="env"
        )
    )
    assert summary["successes"] == 1 and summary["threshold"] is None
    row = pq.read_table(tmp_path / "env" / "episodes.parquet").to_pylist()[0]
    assert row["steps"] < 90 and 0.75 < row["final_door_openness"] < 0.9
    assert row["success_target_door"] is False


def test_expert_success_means_open_past_0_9_and_progress_measures_separate_policies(tmp_path):
    expert = eval_sim(SimEvalConfig(policy="expert", out=tmp_path / "e", episodes=3, max_steps=150))
    zero = eval_sim(SimEvalConfig(policy="zero", out=tmp_path / "z", episodes=3, max_steps=30))
    rows = pq.read_table(tmp_path / "e" / "episodes.parquet").to_pylist()
    assert expert["successes"] == 3
    for row in rows:
        assert row["final_door_openness"] >= 0.9 and row["success_target_door"]
        # the expert closes on the bar, 3.5 cm from the handle site: the geometry is reached
        assert row["min_handle_distance_m"] < 0.005
        assert 0 < row["first_close_near_handle_frame"] < row["steps"]
    zero_rows = pq.read_table(tmp_path / "z" / "episodes.parquet").to_pylist()
    assert all(r["first_close_near_handle_frame"] is None for r in zero_rows)
    assert all(r["min_handle_distance_m"] > 0.05 for r in zero_rows)
    assert zero["progress"]["closed_near_handle_episodes"] == 0
    assert expert["progress"]["closed_near_handle_episodes"] == 3


@pytest.mark.parametrize("threshold", ["-5", "nan", "0", "1.5"])
def test_bad_thresholds_are_refused_before_any_output(tmp_path, threshold):
    out = tmp_path / "run"
    result = CliRunner().invoke(
        app,
        [
            "eval",
            "sim",
            "--policy",
            "zero",
            "--out",
            str(out),
            "--episodes",
            "1",
            "--threshold",
            threshold,
        ],
    )
    assert result.exit_code == 2, result.output
    assert "--threshold must be" in result.output and "Traceback" not in result.output
    assert not out.exists()


def test_handle_distance_is_to_the_geometry_not_the_site():
    import mujoco
    import numpy as np

    from demoforge.evaluators.progress import distance_to_geoms, handle_geoms
    from demoforge.evaluators.sim_env import DoorEnvConfig, make_door_env, reset_door_env
    from demoforge.extractors.doors import discover_doors
    from demoforge.extractors.handle_features import frame_pos, frame_xaxis

    env = make_door_env(DoorEnvConfig(cameras=()))
    reset_door_env(env, 3)
    model, data = env.sim.model._model, env.sim.data._data
    mujoco.mj_kinematics(model, data)
    door = discover_doors(model)[0]
    geoms = handle_geoms(model, door)
    bar = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "Door_handle")
    assert bar in geoms
    # where the expert grasps: 3.5 cm in from the site along the bar, on the geometry
    grasp = frame_pos(data, door.handle) - 0.035 * frame_xaxis(data, door.handle)
    assert distance_to_geoms(model, data, geoms, grasp) == 0.0
    # 5 cm out from the bar's centre along its 2 cm half-height axis: 3 cm from the surface
    up = data.geom_xmat[bar].reshape(3, 3)[:, 2]
    assert distance_to_geoms(model, data, [bar], data.geom_xpos[bar] + 0.05 * up) == (
        pytest.approx(0.03, abs=1e-9)
    )
    assert np.linalg.norm(grasp - frame_pos(data, door.handle)) == pytest.approx(0.035)
