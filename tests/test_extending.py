"""docs/extending.md's worked example runs: its feature source module, registered with one
call, augments a collected dataset, and the new column is the recorded eef's speed."""

from __future__ import annotations

import re
import sys
from pathlib import Path

import numpy as np

from demoforge.pipelines.augment import AugmentConfig, augment
from demoforge.pipelines.machinery.dataset_io import open_dataset
from demoforge.pipelines.sources import FEATURE_SOURCES

DOC = Path(__file__).resolve().parents[1] / "docs" / "extending.md"


def test_the_worked_feature_source_of_the_docs_augments_a_dataset(door_dataset, tmp_path):
    block = re.search(r"```python\n(.*?)```", DOC.read_text(encoding="utf-8"), re.S)
    assert block, "docs/extending.md has no python block"
    (tmp_path / "eef_speed_example.py").write_text(block[1], encoding="utf-8")
    sys.path.insert(0, str(tmp_path))
    try:
        __import__("eef_speed_example")
        assert "eef-speed" in FEATURE_SOURCES
        report = augment(
            AugmentConfig(source=door_dataset, out=tmp_path / "out", feature_source="eef-speed")
        )
    finally:
        sys.path.remove(str(tmp_path))
        sys.modules.pop("eef_speed_example", None)
        if "eef-speed" in FEATURE_SOURCES:
            FEATURE_SOURCES.remove("eef-speed")
    assert report.episodes == 3
    view = open_dataset(tmp_path / "out")
    for episode in range(3):
        speed = view.column(episode, "observation.eef_speed").reshape(-1)
        state = view.column(episode, "observation.state")
        names = view.names("observation.state")
        eef = state[:, [names.index(n) for n in ("eef_pos_x", "eef_pos_y", "eef_pos_z")]]
        expected = np.linalg.norm(np.diff(eef, axis=0), axis=1) * view.fps
        np.testing.assert_allclose(speed[:-1], expected, rtol=1e-4, atol=1e-6)
        assert speed[-1] == speed[-2]
