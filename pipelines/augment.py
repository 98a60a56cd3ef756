"""``demoforge augment``: add handle features to a LeRobot dataset by replaying the MuJoCo
states saved in its ``extras/``.

The output is a new v3.0 dataset written by lerobot's own ``dataset_tools`` (source
features unchanged, videos copied, not re-encoded), with stats for every new feature in
``meta/stats.json`` and in the per-episode ``stats/...`` columns, ``extras/`` copied and the
data card extended. The input is never modified.
"""

from __future__ import annotations

import json
import logging
import shutil
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from data_cards.card import (
    CardMeta,
    FeatureDoc,
    ProvenanceStep,
    command_line,
    fingerprint,
    read_card_meta,
)
from extractors.episode_features import EpisodeFeatures, Overrides, episode_features
from extractors.handle_features import (
    HANDLE_FEATURE_NAMES,
    HANDLE_FEATURE_UNITS,
    split_handle_features,
)
from pipelines.atomic import OutputExistsError, atomic_output_dir
from pipelines.cards import write_card
from pipelines.dataset_io import DatasetError, DatasetView, load_lerobot, open_dataset
from pipelines.parallel import map_ordered

log = logging.getLogger(__name__)
FIDELITY_WARN_M = 1e-4
EEF_POS_NAMES = ("eef_pos_x", "eef_pos_y", "eef_pos_z")
OPENNESS_ALL = "observation.door_openness_all"
HANDLE_DEFINITIONS = {
    "observation.handle_pos": "world position of the target door's handle",
    "observation.handle_to_eef_pos": "handle_pos - eef_pos: the vector from the end effector to the handle",
    "observation.door_openness": "(q - lo) / (hi - lo) of the target door's hinge, flipped when lo < 0",
    "observation.handle_xaxis": "x axis of the handle frame in world coordinates",
    "observation.hinge_direction": "+1 if the target door opens counter-clockwise about world +z, else -1",
}


@dataclass
class AugmentConfig:
    source: Path
    out: Path
    concat_state: bool = False
    episodes: list[int] | None = None
    workers: int = 1
    resume: bool = False
    overrides: Overrides = field(default_factory=Overrides)


@dataclass
class AugmentReport:
    out: Path
    episodes: list[EpisodeFeatures]
    warnings: list[str]
    skipped: bool = False

    @property
    def max_eef_error(self) -> float | None:
        errors = [e.eef_error for e in self.episodes if e.eef_error is not None]
        return max(errors) if errors else None


def parse_episode_spec(spec: str | None) -> list[int] | None:
    """``"0,3,5-9"`` -> ``[0, 3, 5, 6, 7, 8, 9]``; None or empty -> None (all episodes)."""
    if not spec:
        return None
    out: list[int] = []
    for part in spec.split(","):
        part = part.strip()
        if "-" in part:
            lo, hi = (int(x) for x in part.split("-", 1))
            if hi < lo:
                raise ValueError(f"bad episode range {part!r}")
            out.extend(range(lo, hi + 1))
        elif part:
            out.append(int(part))
    return sorted(set(out))


def _recorded_eef(view: DatasetView, episode: int) -> np.ndarray | None:
    names = view.features.get("observation.state", {}).get("names") or []
    if not all(n in names for n in EEF_POS_NAMES):
        return None
    idx = [names.index(n) for n in EEF_POS_NAMES]
    return view.column(episode, "observation.state")[:, idx]


def _episode_features(view: DatasetView, episode: int, overrides: Overrides) -> EpisodeFeatures:
    extras = view.extras(episode)
    fixture = (extras.ep_meta.get("fixture_refs") or {}).get("fxtr")
    return episode_features(
        episode, extras.model_path, extras.states, overrides, fixture, _recorded_eef(view, episode)
    )


_WORKER_VIEWS: dict[Path, DatasetView] = {}  # in pool workers only: files read once per pool


def _worker_episode(args: tuple[Path, int, Overrides]) -> EpisodeFeatures:
    root, episode, overrides = args
    view = _WORKER_VIEWS.get(root) or _WORKER_VIEWS.setdefault(root, open_dataset(root))
    return _episode_features(view, episode, overrides)


def compute_features(
    view: DatasetView,
    episodes: list[int],
    overrides: Overrides,
    workers: int,
    cache: Path | None = None,
    on_episode: Callable[[EpisodeFeatures], None] | None = None,
) -> list[EpisodeFeatures]:
    """Features of ``episodes`` in order, over ``workers`` processes; ``cache`` holds finished
    episodes so that a resumed run skips them."""
    done: dict[int, EpisodeFeatures] = {}
    if cache is not None:
        for ep in episodes:
            path = cache / f"episode_{ep:06d}.npz"
            if path.exists():
                with np.load(path, allow_pickle=False) as npz:
                    meta = json.loads(str(npz["meta"]))
                    arrays = {k: npz[k] for k in npz.files if k != "meta"}
                    done[ep] = EpisodeFeatures(**arrays, **meta)
    todo = [ep for ep in episodes if ep not in done]

    def finish(result: EpisodeFeatures) -> None:
        done[result.episode_index] = result
        if cache is not None:
            arrays = {k: v for k, v in vars(result).items() if isinstance(v, np.ndarray)}
            meta = {k: v for k, v in vars(result).items() if k not in arrays}
            path = cache / f"episode_{result.episode_index:06d}.npz"
            np.savez(path, meta=json.dumps(meta), **arrays)
        if on_episode:
            on_episode(result)

    for ep in done.values():
        if on_episode:
            on_episode(ep)
    if workers <= 1:  # in this process, with the view already open
        for ep in todo:
            finish(_episode_features(view, ep, overrides))
    else:
        jobs = [(view.root, ep, overrides) for ep in todo]
        for result in map_ordered(_worker_episode, jobs, workers):
            finish(result)
    return [done[ep] for ep in episodes]


def _check_consistent_doors(results: list[EpisodeFeatures]) -> list[str]:
    names = results[0].door_names
    for r in results[1:]:
        if r.door_names != names:
            raise DatasetError(
                f"episode {r.episode_index} has doors {r.door_names}, episode "
                f"{results[0].episode_index} has {names}: door_openness_all needs the same doors"
            )
    return names


def _convert_v21(view: DatasetView, dst: Path) -> Path:
    """Convert a v2.1 dataset to v3.0 in ``dst`` with lerobot's converter steps (reading the
    input in place; videos are concatenated, not re-encoded)."""
    from lerobot.scripts import convert_dataset_v21_to_v30 as conv

    src = view.root
    conv.convert_info(
        src, dst, conv.DEFAULT_DATA_FILE_SIZE_IN_MB, conv.DEFAULT_VIDEO_FILE_SIZE_IN_MB
    )
    conv.convert_tasks(src, dst)
    episodes_meta = conv.convert_data(src, dst, conv.DEFAULT_DATA_FILE_SIZE_IN_MB)
    videos_meta = (
        conv.convert_videos(src, dst, conv.DEFAULT_VIDEO_FILE_SIZE_IN_MB)
        if view.video_keys
        else None
    )
    conv.convert_episodes_metadata(src, dst, episodes_meta, videos_meta)
    return dst


def _feature_columns(
    results: list[EpisodeFeatures], door_names: list[str]
) -> dict[str, tuple[np.ndarray, dict]]:
    """New features as lerobot ``add_features`` arguments, rows in episode order."""
    handle = np.concatenate([r.handle for r in results])
    columns: dict[str, tuple[np.ndarray, dict]] = {}
    for key, values in split_handle_features(handle).items():
        names = HANDLE_FEATURE_NAMES[key]
        columns[key] = (values, {"dtype": "float32", "shape": (len(names),), "names": names})
    if len(door_names) > 1:
        openness = np.concatenate([r.openness_all for r in results]).astype(np.float32)
        names = [f"door_openness_{n}" for n in door_names]
        columns[OPENNESS_ALL] = (
            openness,
            {"dtype": "float32", "shape": (len(names),), "names": names},
        )
    return columns


def _rows_in_file_order(root: Path, episodes: list[int], lengths: list[int]) -> np.ndarray:
    """For every data row of the dataset at ``root``, in file order, its position in the
    concatenation of ``episodes`` (with ``lengths`` frames each) in that order."""
    offsets = dict(zip(episodes, np.cumsum([0, *lengths[:-1]]), strict=True))
    order = []
    for path in sorted((root / "data").glob("*/*.parquet")):
        table = pq.read_table(path, columns=["episode_index", "frame_index"])
        start = np.array([offsets[e] for e in table["episode_index"].to_pylist()], dtype=np.int64)
        order.append(start + table["frame_index"].to_numpy())
    return np.concatenate(order)


def _write_stats(
    root: Path, arrays: dict[str, np.ndarray], episode_index: np.ndarray, features: dict
) -> None:
    """Stats of ``arrays`` (N, d) (rows in file order, ``episode_index`` (N,)) computed with
    lerobot's own functions: per episode into the ``stats/KEY/STAT`` columns of
    meta/episodes, aggregated into meta/stats.json."""
    from lerobot.datasets.compute_stats import aggregate_stats, compute_episode_stats

    specs = {k: features[k] for k in arrays}
    all_episode_stats = []
    for path in sorted((root / "meta" / "episodes").glob("*/*.parquet")):
        table = pq.read_table(path)
        per_episode = [
            compute_episode_stats({k: v[episode_index == ep] for k, v in arrays.items()}, specs)
            for ep in table["episode_index"].to_pylist()
        ]
        all_episode_stats += per_episode
        for key in arrays:
            for stat in per_episode[0][key]:
                name = f"stats/{key}/{stat}"
                column = pa.array(
                    [
                        np.asarray(s[key][stat], dtype=np.float64).reshape(-1).tolist()
                        for s in per_episode
                    ]
                )
                if name in table.column_names:
                    table = table.set_column(table.column_names.index(name), name, column)
                else:
                    table = table.append_column(name, column)
        pq.write_table(table, path)
    stats_path = root / "meta" / "stats.json"
    global_stats = json.loads(stats_path.read_text()) if stats_path.exists() else {}
    for key, value in aggregate_stats(all_episode_stats).items():
        global_stats[key] = {s: np.asarray(v).tolist() for s, v in value.items()}
    stats_path.write_text(json.dumps(global_stats, indent=4))


def _concat_state(root: Path, handle_file_order: np.ndarray) -> np.ndarray:
    """Append the 11 target-door values to ``observation.state`` in every data file and in
    info.json; returns the new state (N, d+11) in file order."""
    info_path = root / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    spec = info["features"]["observation.state"]
    new_names = list(spec["names"]) + [n for names in HANDLE_FEATURE_NAMES.values() for n in names]
    spec["shape"] = [len(new_names)]
    spec["names"] = new_names
    info_path.write_text(json.dumps(info, indent=4))
    states, start = [], 0
    for path in sorted((root / "data").glob("*/*.parquet")):
        table = pq.read_table(path)
        state = np.asarray(table["observation.state"].to_pylist(), dtype=np.float32)
        extra = handle_file_order[start : start + len(state)].astype(np.float32)
        start += len(state)
        merged = np.concatenate([state, extra], axis=1)
        states.append(merged)
        column = pa.array(list(merged), type=pa.list_(pa.float32()))
        table = table.set_column(
            table.column_names.index("observation.state"), "observation.state", column
        )
        pq.write_table(table, path)
    return np.concatenate(states)


def card_for(
    source_meta: CardMeta | None,
    cfg: AugmentConfig,
    results: list[EpisodeFeatures],
    door_names: list[str],
    input_print: str,
) -> CardMeta:
    meta = source_meta or CardMeta(title=cfg.source.name, description="")
    meta.title = f"{meta.title} + handle features"
    meta.description += (
        "\n\nAugmented by `demoforge augment`: each episode's saved MuJoCo states were replayed "
        "(positions only, `mj_kinematics`) to add per-frame handle features of the episode's target door."
    )
    for key, unit in HANDLE_FEATURE_UNITS.items():
        meta.feature_docs[key] = FeatureDoc(unit, HANDLE_DEFINITIONS[key])
    if len(door_names) > 1:
        meta.feature_docs[OPENNESS_ALL] = FeatureDoc(
            "fraction of hinge range", "openness of every door, one named entry per door"
        )
    if cfg.concat_state:
        doc = meta.feature_docs.get("observation.state", FeatureDoc())
        meta.feature_docs["observation.state"] = FeatureDoc(
            doc.units + "; then the 11 handle features",
            doc.definition + ", then handle features (--concat-state)",
        )
    errors = [r.eef_error for r in results if r.eef_error is not None]
    rules = sorted({r.target_rule for r in results})
    meta.conventions += [
        "Handle features: world-frame metres; handle_to_eef_pos = handle_pos - eef_pos; door_openness in [0, 1] "
        "(0 closed, 1 at the hinge limit away from closed); hinge_direction +1 when the door opens "
        "counter-clockwise about world +z.",
        "Target door per episode: " + "; ".join(rules) + ". It stays fixed for the whole episode.",
    ]
    meta.summary_extra["target doors"] = ", ".join(
        sorted({f"{r.target_door} ({r.handle_name})" for r in results})
    )
    if errors:
        meta.summary_extra["replay fidelity (max eef error)"] = f"{max(errors):.2e} m"
    figures = {"episodes augmented": len(results)}
    if errors:
        figures["max eef replay error (m)"] = float(f"{max(errors):.3e}")
        figures["per-episode eef replay error (m)"] = {
            str(r.episode_index): float(f"{r.eef_error:.3e}")
            for r in results
            if r.eef_error is not None
        }
    figures["target door per episode"] = {
        str(r.episode_index): f"{r.target_door}: {r.target_rule}" for r in results
    }
    meta.provenance.append(
        ProvenanceStep(
            step="augment",
            command=command_line(),
            parameters={
                "concat_state": cfg.concat_state,
                "episodes": cfg.episodes,
                "door_joint": cfg.overrides.door_joint,
                "handle": cfg.overrides.handle,
                "eef": cfg.overrides.eef,
            },
            input_fingerprint=input_print,
            figures=figures,
        )
    )
    return meta


def augment(
    cfg: AugmentConfig, on_episode: Callable[[EpisodeFeatures], None] | None = None
) -> AugmentReport:
    """Write ``cfg.out``: the source dataset plus handle features (see module docstring)."""
    from lerobot.datasets.dataset_tools import add_features, delete_episodes

    source, out = Path(cfg.source), Path(cfg.out)
    if out.exists() and cfg.resume and (out / "meta" / "info.json").exists():
        return AugmentReport(out=out, episodes=[], warnings=[], skipped=True)
    if out.exists():
        raise OutputExistsError(f"{out} already exists; choose another output")
    view = open_dataset(source)
    all_episodes = [e.index for e in view.episodes]
    episodes = sorted(set(cfg.episodes)) if cfg.episodes else all_episodes
    missing = sorted(set(episodes) - set(all_episodes))
    if missing:
        raise DatasetError(
            f"{source}: episodes {missing} do not exist (the dataset has {len(all_episodes)})"
        )
    if not view.extras_dir.is_dir():
        raise DatasetError(
            f"{view.extras_dir}: no extras/ folder: the dataset has no saved simulator states to replay"
        )
    cache = out.parent / f".{out.name}.partial"
    if cache.exists() and not cfg.resume:
        shutil.rmtree(cache)
    cache.mkdir(parents=True, exist_ok=True)
    try:
        results = compute_features(view, episodes, cfg.overrides, cfg.workers, cache, on_episode)
    except KeyboardInterrupt:
        raise  # keep finished episodes for --resume
    except BaseException:
        shutil.rmtree(cache, ignore_errors=True)
        raise
    door_names = _check_consistent_doors(results)
    warnings = [
        f"episode {r.episode_index}: replayed eef position differs from the recorded state by "
        f"{r.eef_error:.2e} m (> {FIDELITY_WARN_M:.0e} m)"
        for r in results
        if r.eef_error is not None and r.eef_error > FIDELITY_WARN_M
    ]
    for w in warnings:
        log.warning(w)

    with (
        tempfile.TemporaryDirectory(dir=out.parent, prefix=f".{out.name}.work-") as work,
        atomic_output_dir(out) as tmp,
    ):
        work = Path(work)
        v3_root = source if view.version.startswith("v3") else _convert_v21(view, work / "v30")
        dataset = load_lerobot(v3_root)
        subset = set(episodes) != set(all_episodes)
        if subset:  # lerobot renumbers the kept episodes 0..n-1, in order
            dataset = delete_episodes(
                dataset, sorted(set(all_episodes) - set(episodes)), output_dir=work / "subset"
            )
        dataset_episodes = list(range(len(episodes))) if subset else episodes
        columns = _feature_columns(results, door_names)
        file_order = _rows_in_file_order(
            dataset.root, dataset_episodes, [len(r.handle) for r in results]
        )
        ordered = {k: (v[file_order], spec) for k, (v, spec) in columns.items()}
        add_features(dataset, ordered, output_dir=tmp, repo_id=f"local/{out.name}")
        episode_index = np.concatenate(
            [
                pq.read_table(p, columns=["episode_index"])["episode_index"].to_numpy()
                for p in sorted((tmp / "data").glob("*/*.parquet"))
            ]
        )
        features = {k: spec for k, (_, spec) in ordered.items()}
        arrays = {k: v for k, (v, _) in ordered.items()}
        if cfg.concat_state:
            handle_file_order = np.concatenate([r.handle for r in results])[file_order]
            state = _concat_state(tmp, handle_file_order)
            info = json.loads((tmp / "meta" / "info.json").read_text())
            features["observation.state"] = info["features"]["observation.state"]
            arrays["observation.state"] = state
        _write_stats(tmp, arrays, episode_index, features)
        extras_dst = tmp / "extras"
        shutil.copytree(view.extras_dir, extras_dst)
        if subset:
            _renumber_extras(extras_dst, episodes)
        write_card(
            tmp, card_for(read_card_meta(source), cfg, results, door_names, fingerprint(source))
        )
    shutil.rmtree(cache, ignore_errors=True)
    return AugmentReport(out=out, episodes=results, warnings=warnings)


def _renumber_extras(extras: Path, kept: list[int]) -> None:
    """Keep only ``kept`` episodes' extras, renumbered 0..n-1 as lerobot renumbers episodes."""
    folders = {int(p.name.split("_")[1]): p for p in extras.glob("episode_*")}
    staging = extras / ".renumber"
    staging.mkdir()
    for new, old in enumerate(kept):
        folders[old].rename(staging / f"episode_{new:06d}")
    for p in extras.glob("episode_*"):
        shutil.rmtree(p)
    for p in staging.iterdir():
        p.rename(extras / p.name)
    staging.rmdir()
