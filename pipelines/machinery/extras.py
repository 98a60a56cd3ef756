"""RoboCasa's ``extras/`` layout of saved simulator states, read and written.

```
extras/dataset_meta.json                 env name, env kwargs, controller config, versions
extras/episode_XXXXXX/states.npz         states: (T, 1+nq+nv) = [time, qpos, qvel]
extras/episode_XXXXXX/model.xml.gz       the episode's MuJoCo model
extras/episode_XXXXXX/ep_meta.json       seed, placement, success, fixture_refs, ...
```
"""

from __future__ import annotations

import gzip
import json
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from demoforge.errors import DemoforgeError
from demoforge.extractors.alignment import frame_rows


class ExtrasError(DemoforgeError, ValueError):
    """The ``extras/`` folder is missing, incomplete or does not match the dataset."""


def episode_dir(extras: Path, episode_index: int) -> Path:
    return Path(extras) / f"episode_{episode_index:06d}"


@dataclass
class EpisodeExtras:
    """Saved simulator data of one episode of ``num_frames`` (T) frames.

    saved_states: (R, 1+nq+nv) float64, every saved row ``[time, qpos, qvel]``; R is T or
        T + 1. Which T rows are the frames is for the extractor to decide from the recorded
        end effector: pass ``saved_states`` and ``num_frames`` to
        ``extractors.episode_features.episode_features``.
    states: (T, 1+nq+nv) the first T rows (the usual alignment), for callers that do not
        decide; ``frame_states("last")`` gives the other one.
    """

    episode_index: int
    saved_states: np.ndarray
    model_path: Path
    ep_meta: dict
    num_frames: int

    @property
    def states(self) -> np.ndarray:
        return self.frame_states("first")

    def frame_states(self, alignment: str = "first") -> np.ndarray:
        """(T, 1+nq+nv) the rows of the frames: the first T or the last T of the saved rows."""
        return self.saved_states[frame_rows(len(self.saved_states), self.num_frames, alignment)]


def write_episode_extras(
    extras: Path, episode_index: int, states: np.ndarray, model_xml: str, ep_meta: dict
) -> Path:
    """Write one episode's states, gzipped model XML and metadata; returns its folder."""
    folder = episode_dir(extras, episode_index)
    folder.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(folder / "states.npz", states=np.asarray(states, dtype=np.float64))
    with gzip.open(folder / "model.xml.gz", "wt", encoding="utf-8") as f:
        f.write(model_xml)
    (folder / "ep_meta.json").write_text(json.dumps(ep_meta, indent=2), encoding="utf-8")
    return folder


def write_dataset_meta(extras: Path, meta: dict) -> None:
    Path(extras).mkdir(parents=True, exist_ok=True)
    (Path(extras) / "dataset_meta.json").write_text(json.dumps(meta, indent=2), encoding="utf-8")


def read_dataset_meta(extras: Path) -> dict:
    path = Path(extras) / "dataset_meta.json"
    return json.loads(path.read_text(encoding="utf-8")) if path.exists() else {}


def read_episode_meta(extras: Path, episode_index: int) -> dict:
    """One episode's ``ep_meta.json`` ({} when it has none)."""
    meta_path = episode_dir(extras, episode_index) / "ep_meta.json"
    return json.loads(meta_path.read_text(encoding="utf-8")) if meta_path.exists() else {}


def renumber_episode_meta(extras: Path, episode_index: int) -> None:
    """Set the ``episode_index`` that episode ``episode_index``'s ``ep_meta.json`` records
    (where it records one: a copied episode keeps its input's number otherwise)."""
    path = episode_dir(extras, episode_index) / "ep_meta.json"
    if not path.is_file():
        return
    meta = json.loads(path.read_text(encoding="utf-8"))
    if isinstance(meta, dict) and "episode_index" in meta:
        meta["episode_index"] = episode_index
        path.write_text(json.dumps(meta, indent=2), encoding="utf-8")


def read_episode_extras(extras: Path, episode_index: int, num_frames: int) -> EpisodeExtras:
    """Read one episode's extras and check that it has ``num_frames`` or ``num_frames + 1``
    state rows; all of them are returned (``EpisodeExtras.saved_states``).

    Errors name the file and the episode.
    """
    folder = episode_dir(extras, episode_index)
    if not Path(extras).is_dir():
        raise ExtrasError(f"{extras}: no extras/ folder: the dataset has no saved simulator states")
    states_path = folder / "states.npz"
    if not states_path.exists():
        raise ExtrasError(f"{states_path}: episode {episode_index}: states.npz is missing")
    try:
        with np.load(states_path) as npz:
            states = np.asarray(npz["states"], dtype=np.float64)
    except (OSError, KeyError, ValueError, zipfile.BadZipFile) as exc:
        raise ExtrasError(
            f"{states_path}: episode {episode_index}: cannot read states: {exc}"
        ) from exc
    if states.ndim != 2 or len(states) not in (num_frames, num_frames + 1):
        raise ExtrasError(
            f"{states_path}: episode {episode_index}: states have {len(states)} rows but the "
            f"episode has {num_frames} frames (expected {num_frames} or {num_frames + 1})"
        )
    model_path = next(
        (p for p in (folder / "model.xml.gz", folder / "model.xml") if p.exists()), None
    )
    if model_path is None:
        raise ExtrasError(f"{folder}: episode {episode_index}: model.xml(.gz) is missing")
    return EpisodeExtras(
        episode_index, states, model_path, read_episode_meta(extras, episode_index), num_frames
    )
