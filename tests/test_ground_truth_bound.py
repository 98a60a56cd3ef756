"""Ground truth is bound to its source: ``ground_truth/actions.parquet`` records a digest of
each of its episodes, and ``label score`` refuses ground truth of other episodes even when
every length matches. Real collected episodes (cut at 30 steps, so that two seeds give the
same length), a real IDM, real labels and the real ``demoforge`` command."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from demoforge.labelers.idm import TrainSettings
from demoforge.pipelines.collect import CollectConfig, collect
from demoforge.pipelines.idm import IDMTrainConfig, train_on_dataset
from demoforge.pipelines.label import GROUND_TRUTH, LabelConfig, label, make_action_free
from demoforge.pipelines.machinery.dataset_io import open_dataset
from tests.conftest import SMALL_ENV
from tests.test_errors import demoforge, refused

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def two_sources(door_dataset: Path, tmp_path_factory) -> tuple[Path, Path, Path]:
    """Action-free copies of two one-episode datasets of equal length (seeds 100 and 200),
    and the first one labeled by a tiny IDM."""
    root = tmp_path_factory.mktemp("bound")
    frees = []
    for seed in (100, 200):
        recorded = root / f"seed{seed}"
        collect(CollectConfig(out=recorded, episodes=1, seed=seed, max_steps=30, env=SMALL_ENV))
        frees.append(make_action_free(recorded, root / f"seed{seed}_af"))
    settings = TrainSettings(steps=2, batch=4, val_every=1, device="cpu")
    idm = root / "idm"
    train_on_dataset(IDMTrainConfig(door_dataset, idm, image_size=8, channels=4, settings=settings))
    labeled = root / "labeled"
    label(LabelConfig(source=frees[0], out=labeled, idm=idm))
    return frees[0], frees[1], labeled


def test_ground_truth_records_a_digest_per_episode(two_sources):
    own, other, _ = two_sources
    for source in (own, other):
        meta = pq.read_schema(source / GROUND_TRUTH).metadata
        assert list(json.loads(meta[b"episode_digests"])) == ["0"]
    digest = json.loads(pq.read_schema(own / GROUND_TRUTH).metadata[b"episode_digests"])
    assert digest != json.loads(pq.read_schema(other / GROUND_TRUTH).metadata[b"episode_digests"])


def test_score_refuses_ground_truth_of_other_episodes_of_the_same_length(two_sources, tmp_path):
    own, other, labeled = two_sources
    lengths = [open_dataset(p).episode(0).length for p in (own, other, labeled)]
    assert lengths[0] == lengths[1] == lengths[2]  # else the old length check would catch it
    out = tmp_path / "score"
    result = demoforge("label", "score", labeled, "--ground-truth", other, "--out", out)
    refused(
        result,
        f"{other / GROUND_TRUTH}: the ground truth of episodes [0] belongs to other episodes "
        f"than those of {labeled} (their observation.state differ)",
    )
    assert not out.exists()
    result = demoforge("label", "score", labeled, "--ground-truth", own, "--out", out)
    assert result.returncode == 0, result.stdout + result.stderr
    assert (out / "summary.json").exists()


def test_ground_truth_without_digests_is_still_read(two_sources, tmp_path):
    """A ground truth written before digests existed is scored as before (not checked)."""
    own, _, labeled = two_sources
    old = tmp_path / "old_af"
    shutil.copytree(own, old)
    table = pq.read_table(old / GROUND_TRUTH)
    meta = {k: v for k, v in table.schema.metadata.items() if k != b"episode_digests"}
    pq.write_table(table.replace_schema_metadata(meta), old / GROUND_TRUTH)
    result = demoforge("label", "score", labeled, "--ground-truth", old, "--out", tmp_path / "s")
    assert result.returncode == 0, result.stdout + result.stderr
