"""Action-free copies of datasets (``make_action_free``) and their ground truth.

An action-free dataset is a copy without the ``action`` column (videos copied, not re-encoded)
with the true actions kept aside, for scoring only, in ``ground_truth/actions.parquet``:
one row per frame, columns ``episode_index``, ``frame_index``, ``action`` (list of float32),
action names in the schema metadata key ``action_names`` (JSON).
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from demoforge.data_cards.card import ProvenanceStep, command_line, read_card_meta
from demoforge.errors import DemoforgeError
from demoforge.pipelines.cards import write_card
from demoforge.pipelines.machinery.atomic import atomic_output_dir
from demoforge.pipelines.machinery.dataset_io import (
    DatasetError,
    DatasetView,
    dataset_fingerprint,
    episode_meta_files,
    load_lerobot,
    open_dataset,
    read_video_frames,
)
from demoforge.pipelines.machinery.guard import guard_paths

GROUND_TRUTH = Path("ground_truth") / "actions.parquet"


class LabelError(DemoforgeError, ValueError):
    """Label input that cannot be used: wrong camera, missing files, mismatched actions."""


# --- action-free copies -----------------------------------------------------------------


def episode_digests(view: DatasetView, episodes: list[int]) -> dict[int, str]:
    """A content digest of each episode that an action-free dataset and a labeled copy of it
    share: its ``observation.state`` values, else its first camera's decoded frames."""
    digests = {}
    for e in episodes:
        h = hashlib.blake2b(digest_size=16)
        if "observation.state" in view.features:
            h.update(np.ascontiguousarray(view.column(e, "observation.state"), np.float32).data)
        elif view.video_keys:
            path, start, stop = view.episode(e).videos[sorted(view.video_keys)[0]]
            h.update(read_video_frames(path, start, stop, episode=e).data)
        else:
            continue
        digests[e] = h.hexdigest()
    return digests


def write_ground_truth(path: Path, view: DatasetView, names: list[str]) -> int:
    """Write every episode's true actions to ``path`` (see the module docstring), bound to
    their episodes by ``episode_digests``; returns rows."""
    tables = []
    for ep in view.episodes:
        rows = view.frames(ep.index, ["episode_index", "frame_index", "action"])
        tables.append(rows)
    table = pa.concat_tables(tables)
    digests = episode_digests(view, [ep.index for ep in view.episodes])
    table = table.replace_schema_metadata(
        {"action_names": json.dumps(names), "episode_digests": json.dumps(digests)}
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path)
    return table.num_rows


def ground_truth_paths(path: Path) -> list[Path]:
    """What a ground truth reads: the path and, for a dataset's ``ground_truth/actions.parquet``,
    that dataset (an output inside it is refused too)."""
    path = Path(path)
    return [path, path.parent.parent] if path.parts[-2:] == GROUND_TRUTH.parts else [path]


def read_ground_truth(path: Path) -> tuple[dict[int, np.ndarray], list[str]]:
    """``{episode: (T, A) float64 true actions in frame order}`` and the action names.

    ``path`` is an ``actions.parquet`` file or a dataset folder holding ``ground_truth/``.
    """
    path = Path(path)
    if path.is_dir():
        path = path / GROUND_TRUTH
    if not path.exists():
        raise LabelError(f"{path}: ground-truth actions file is missing")
    try:
        table = pq.read_table(path)
    except (pa.ArrowException, OSError) as exc:
        raise LabelError(f"{path}: cannot read ground-truth parquet: {exc}") from exc
    meta = table.schema.metadata or {}
    if b"action_names" not in meta or "action" not in table.column_names:
        raise LabelError(f"{path}: not a ground-truth actions file (no action / action_names)")
    names = json.loads(meta[b"action_names"])
    table = table.sort_by([("episode_index", "ascending"), ("frame_index", "ascending")])
    episodes = table["episode_index"].to_numpy()
    actions = np.asarray(table["action"].to_pylist(), dtype=np.float64)
    return {int(e): actions[episodes == e] for e in np.unique(episodes)}, names


def check_ground_truth_source(path: Path, view: DatasetView, episodes: list[int]) -> None:
    """Refuse ground truth of other episodes than ``view``'s (same lengths or not): the
    digests it was written with must be those of ``view``'s episodes. Ground truth written
    before digests existed is not checked."""
    path = Path(path) / GROUND_TRUTH if Path(path).is_dir() else Path(path)
    meta = pq.read_schema(path).metadata or {}
    if b"episode_digests" not in meta:
        return
    theirs = json.loads(meta[b"episode_digests"])
    mine = episode_digests(view, episodes)
    wrong = [e for e in episodes if e in mine and theirs.get(str(e)) != mine[e]]
    if wrong:
        what = "observation.state" if "observation.state" in view.features else "video frames"
        raise LabelError(
            f"{path}: the ground truth of episodes {wrong} belongs to other episodes than "
            f"those of {view.root} (their {what} differ); score against the ground truth of "
            "the dataset that was labeled"
        )


def _drop_episode_stats(root: Path, key: str) -> None:
    """Remove the per-episode ``stats/KEY/...`` columns lerobot copied for a removed feature."""
    for path in episode_meta_files(root):
        table = pq.read_table(path)
        drop = [c for c in table.column_names if c.startswith(f"stats/{key}/")]
        if drop:
            pq.write_table(table.drop_columns(drop), path)


def make_action_free(dataset: Path, out: Path, command: str | None = None) -> Path:
    """Write ``out``: a copy of ``dataset`` without its ``action`` column, through lerobot's
    ``dataset_tools.remove_feature`` (videos copied, not re-encoded), with ``extras/`` copied and
    the true actions in ``out/ground_truth/actions.parquet``. ``command``: the provenance
    command of the copy (default: this process's command line)."""
    with guard_paths([Path(out)], [Path(dataset)]):
        return _make_action_free(Path(dataset), Path(out), command)


def _make_action_free(dataset: Path, out: Path, command: str | None) -> Path:
    from lerobot.datasets.dataset_tools import remove_feature

    view = open_dataset(dataset)
    if "action" not in view.features:
        raise DatasetError(f"{dataset}: the dataset has no action column to remove")
    if not view.version.startswith("v3"):
        raise DatasetError(f"{dataset}: make_action_free reads v3.0 datasets")
    names = view.names("action")
    with atomic_output_dir(out) as tmp:
        remove_feature(load_lerobot(dataset), "action", output_dir=tmp, repo_id=f"local/{out.name}")
        _drop_episode_stats(tmp, "action")
        write_ground_truth(tmp / GROUND_TRUTH, view, names)
        if view.extras_dir.is_dir():
            shutil.copytree(view.extras_dir, tmp / "extras")
        meta = read_card_meta(dataset)
        if meta is not None:
            meta.feature_docs.pop("action", None)
            meta.title = f"{meta.title} (action-free)"
            meta.limitations.append(
                "Action-free copy: `action` removed; the true actions are kept in "
                "`ground_truth/actions.parquet` for scoring labels only."
            )
            meta.provenance.append(
                ProvenanceStep(
                    step="action-free",
                    command=command or command_line(),
                    parameters={"removed": ["action"], "ground_truth": str(GROUND_TRUTH)},
                    input_fingerprint=dataset_fingerprint(dataset),
                )
            )
        write_card(tmp, meta)
    return out
