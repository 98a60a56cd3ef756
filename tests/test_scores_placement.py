"""The ``wide`` door placement: the door moves over a wider range, recorded per episode."""

from __future__ import annotations

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from demoforge.evaluators.sim_env import PLACEMENTS, DoorEnvConfig
from demoforge.pipelines.cli import app
from demoforge.pipelines.evaluate import SimEvalConfig, eval_sim


def test_wide_placement_spreads_the_door_wider_on_the_same_seeds(tmp_path):
    spreads = {}
    for placement in ("default", "wide"):
        out = tmp_path / placement
        summary = eval_sim(
            SimEvalConfig(policy="zero", out=out, episodes=8, max_steps=1, placement=placement)
        )
        assert summary["env"]["placement"] == placement
        assert summary["env"]["placement_ranges"]["y"] == list(PLACEMENTS[placement][1])
        rows = pq.read_table(out / "episodes.parquet").to_pylist()
        positions = np.array([[r["door_pos_x"], r["door_pos_y"]] for r in rows])
        spreads[placement] = np.ptp(positions, axis=0)
    assert spreads["wide"][1] > 2 * spreads["default"][1]


def test_unknown_placement_is_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match="unknown placement 'huge'; choose one of: default, wide"):
        DoorEnvConfig(placement="huge")
    result = CliRunner().invoke(
        app,
        ["eval", "sim", "--policy", "zero", "--out", str(tmp_path / "r"), "--placement", "huge"],
    )
    assert result.exit_code == 2
    assert "'huge' is not one of 'default', 'wide'" in " ".join(result.output.split())
    assert not (tmp_path / "r").exists()
