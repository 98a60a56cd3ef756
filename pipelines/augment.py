"""``demoforge augment``: add per-frame features from a feature source (handle features by
default) to a LeRobot dataset, as shards.

Each shard (a range of episodes) reads only its episodes' rows, asks the feature source for
their new columns, and writes a small video-less v3.0 dataset with lerobot's own writers and
per-episode stats (lerobot's ``compute_episode_stats``). The merge combines the shards with
lerobot's ``aggregate_datasets`` (stats re-aggregated by ``aggregate_stats``), puts the
source's videos back unchanged (copied, not re-encoded; v2.1 videos concatenated by lerobot's
converter), copies ``extras/`` and writes the card. The input is never modified.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from demoforge.cache import BoundedCache
from demoforge.data_cards.card import CardMeta, FeatureDoc, ProvenanceStep, read_card_meta
from demoforge.extractors.episode_features import Overrides
from demoforge.extractors.state_layout import RULE_NAMES
from demoforge.options import (
    EPISODES,
    command_line,
    input_path,
    option,
    options_fingerprint,
    output_path,
    render_episode_spec,
)
from demoforge.pipelines.cards import write_card
from demoforge.pipelines.machinery.dataset_io import (
    AUGMENT_EPISODES_PATH,
    SOURCE_STATS_PATH,
    DatasetError,
    DatasetView,
    EpisodeStats,
    column_values,
    files_digest,
    fingerprint_dataset,
    open_dataset,
    stored_columns,
    v3_info,
    write_frames_dataset,
)
from demoforge.pipelines.machinery.extras import episode_dir
from demoforge.pipelines.machinery.guard import guarded
from demoforge.pipelines.machinery.lerobot_stats import compute_episodes_stats
from demoforge.pipelines.machinery.merge import (
    FrameShardMerger,
    add_source_videos,
    copy_extras,
    copy_source_meta,
)
from demoforge.pipelines.machinery.shards import (
    ExecutorConfig,
    Shard,
    default_shard_size,
    plan_shards,
    resume_option,
    run_sharded,
    shard_size_option,
)
from demoforge.pipelines.sources import FEATURE_SOURCES, make_feature_source
from demoforge.pipelines.sources.base import EpisodeColumns, FeatureColumn, FeatureSource

ENVIRONMENT_STATE = "observation.environment_state"


@dataclass
class AugmentConfig:
    source: Path = input_path(
        help="Input LeRobot dataset (v3.0 or v2.1) with extras/.", positional=True
    )
    out: Path = output_path(help="Output dataset folder (v3.0; must not exist).", positional=True)
    feature_source: str = option(
        "handles",
        f"Feature source: {FEATURE_SOURCES.describe()}.",
        flag="features",
        choices=lambda: tuple(FEATURE_SOURCES),
    )
    concat_state: bool = option(False, "Also append the 11 handle values to observation.state.")
    as_environment_state: bool = option(
        False,
        "Write the 11 handle values as observation.environment_state (LeRobot's slot for "
        "privileged object state, read by ACT and diffusion) instead of separate keys.",
    )
    episodes: list[int] | None = option(None, "Episodes to augment, e.g. 0,3,5-9.", codec=EPISODES)
    executor: ExecutorConfig = field(default_factory=ExecutorConfig)
    resume: bool = resume_option()
    shard_size: int | None = shard_size_option()
    overrides: Overrides = field(default_factory=Overrides)
    allow_fidelity_error: bool = option(
        False,
        "Write episodes whose replayed eef is more than 1 cm from the recorded one (by default "
        "that is an error naming the episode and frame).",
    )
    videos: bool = option(True, "Copy the source's videos (--no-videos: a state-only copy).")
    # options of the feature sources other than handles (labels, tracks): set by code; the
    # source's parameters() stand for them in the fingerprint
    feature_options: dict = option(default_factory=dict, cli=False, fingerprinted=False)

    def source_options(self) -> dict:
        if self.feature_source != "handles":
            return dict(self.feature_options)
        return {"overrides": self.overrides, "allow_fidelity_error": self.allow_fidelity_error}


@dataclass
class AugmentReport:
    out: Path
    records: list[dict]
    skipped: bool = False
    resumed_shards: int = 0

    @property
    def episodes(self) -> int:
        return len(self.records)

    @property
    def max_eef_error(self) -> float | None:
        errors = [
            r["eef_replay_error_m"] for r in self.records if r.get("eef_replay_error_m") is not None
        ]
        return max(errors) if errors else None

    @property
    def fidelity_not_checked(self) -> str | None:
        """Why the replay was not checked against the recording, when no episode was."""
        if self.max_eef_error is not None:
            return None
        reasons = sorted(
            {r["fidelity_not_checked"] for r in self.records if r.get("fidelity_not_checked")}
        )
        return "; ".join(reasons) or None


@dataclass(frozen=True)
class AugmentJob:
    """What a worker needs to run a shard (picklable): the config, the source's info.json in
    v3.0 form (``v3_info``) and where each shard starts in the output (``shard_starts``)."""

    cfg: AugmentConfig
    info: dict = field(default_factory=dict)
    starts: dict[int, tuple[int, int]] = field(default_factory=dict)

    @property
    def source(self) -> Path:
        return Path(self.cfg.source)


_VIEWS: BoundedCache[Path, DatasetView] = BoundedCache(4)  # each worker reads meta/ once


def _view(root: Path) -> DatasetView:
    return _VIEWS.get(Path(root), lambda: open_dataset(root))


def _arrow(values: np.ndarray, dtype: str = "float32") -> pa.Array:
    """(T, d) values as lerobot stores them, in ``dtype`` (``float32`` or ``float64``):
    fixed-size lists, or a scalar column when d == 1."""
    values = np.ascontiguousarray(values, dtype=np.dtype(dtype))
    if values.shape[1] == 1:
        return pa.array(values[:, 0])
    return pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1)), values.shape[1])


def new_columns(
    job: AugmentJob,
    state_keys: tuple[str, ...],
    result: EpisodeColumns,
    frames: pa.Table,
    features: dict,
    state_names: list[str] | None = None,
) -> dict[str, FeatureColumn]:
    """The columns to write for one episode: the source's, with its ``state_keys`` also
    appended to ``observation.state`` (``concat_state``) and/or written as one
    ``observation.environment_state`` instead of separate keys (``as_environment_state``).

    The concatenated state keeps the source state's dtype (float32 or float64; other dtypes
    become float32) and is named ``state_names`` (the source state's element names, see
    ``DatasetView.feature_names``), then the appended features' names."""
    columns = dict(result.columns)
    parts = [columns[k] for k in state_keys if k in columns]
    if job.cfg.as_environment_state:
        for key in state_keys:
            columns.pop(key, None)
        columns[ENVIRONMENT_STATE] = FeatureColumn(
            np.concatenate([c.values for c in parts], axis=1),
            [n for c in parts for n in c.names],
            FeatureDoc(
                "; ".join(c.doc.units for c in parts),
                "LeRobot's slot for privileged object state: "
                + ", ".join(
                    k.removeprefix("observation.") for k in state_keys if k in result.columns
                ),
            ),
        )
    if job.cfg.concat_state:
        if "observation.state" not in frames.column_names:
            raise DatasetError("--concat-state: the dataset has no observation.state")
        state = column_values(frames["observation.state"])
        if state_names is None or len(state_names) != state.shape[1]:
            state_names = [f"state_{i}" for i in range(state.shape[1])]
        dtype = features["observation.state"]["dtype"]
        columns["observation.state"] = FeatureColumn(
            np.concatenate([state, *[c.values for c in parts]], axis=1),
            list(state_names) + [n for c in parts for n in c.names],
            FeatureDoc(),
            dtype if dtype in ("float32", "float64") else "float32",
        )
    return columns


def named_features(view: DatasetView, features: dict) -> tuple[dict, dict[str, str]]:
    """``features`` (info.json's) with element names filled in for every unnamed 1-d vector
    feature (see ``DatasetView.feature_names``), and ``{key: rule}`` of those filled in."""
    out, rules = json.loads(json.dumps(features)), {}
    for key, spec in out.items():
        names = view.feature_names(key)
        if names is not None and names.rule != RULE_NAMES:
            spec["names"] = names.names
            rules[key] = names.rule
    return out, rules


def augment_shard(job: AugmentJob, shard: Shard, shard_dir: Path) -> dict:
    """Worker: the shard's episodes with their new columns, as a small v3.0 dataset."""
    view = _view(job.source)
    source = make_feature_source(job.cfg.feature_source, **job.cfg.source_options())
    info = job.info or v3_info(view)
    features, named = named_features(view, info["features"])
    features = {k: v for k, v in features.items() if v["dtype"] not in ("video", "image")}
    state_names = view.feature_names("observation.state")
    frames_of, columns_of, episodes, records, docs = [], [], [], [], {}
    for episode, frames in sorted(view.episodes_frames(shard.items).items()):
        result = source.episode(view, episode, frames)
        columns = new_columns(
            job,
            source.state_keys,
            result,
            frames,
            features,
            state_names.names if state_names else None,
        )
        if columns_of and list(columns) != list(columns_of[0]):
            raise DatasetError(
                f"{view.root}: episode {episode} gets the columns {sorted(columns)}, episode "
                f"{records[0]['episode_index']} got {sorted(columns_of[0])}: every episode "
                "needs the same new columns"
            )
        frames_of.append(frames.select([k for k in frames.column_names if k in features]))
        columns_of.append(columns)
        episodes.append({"tasks": view.episode(episode).tasks, "length": frames.num_rows})
        records.append({"episode_index": episode, "frames": frames.num_rows, **result.record})
        docs.update({k: asdict(c.doc) for k, c in columns.items()})
    first = job.starts.get(shard.index, (0, 0))  # (episode_index, index) in the output
    frames_table = _shard_table(frames_of, columns_of, first)
    features.update({k: c.spec for k, c in columns_of[-1].items()})
    changed = {"episode_index", "index", *columns_of[-1]}
    lengths = [e["length"] for e in episodes]
    copied = [k for k in frames_table.column_names if k not in changed]
    source_stats = view.episodes_stats(shard.items, copied)
    stats = _episodes_stats(frames_table, lengths, features, source_stats, changed)
    info = {**info, "features": {k: features[k] for k in frames_table.column_names}}
    write_frames_dataset(shard_dir, info, view.tasks, frames_table, episodes, stats, first)
    return {"records": records, "docs": docs, "named": named}


def _shard_table(
    frames_of: list[pa.Table], columns_of: list[dict[str, FeatureColumn]], first: tuple[int, int]
) -> pa.Table:
    """A shard's rows: each episode's source rows (``frames_of``, one table per episode, in
    ``frame_index`` order) one after another, with its new columns (``columns_of``; the same
    keys for every episode: a source column they name is replaced in place, the others are
    appended), ``episode_index`` from ``first[0]`` and ``index`` from ``first[1]``: numbered
    as in the output, so that the merge takes the file unchanged."""
    table = pa.concat_tables(frames_of, promote_options="permissive")
    lengths = [t.num_rows for t in frames_of]
    renumbered = {
        "episode_index": np.repeat(np.arange(first[0], first[0] + len(lengths)), lengths),
        "index": np.arange(first[1], first[1] + table.num_rows, dtype=np.int64),
    }
    for key, values in renumbered.items():
        table = table.set_column(table.column_names.index(key), key, pa.array(values, pa.int64()))
    for key, column in columns_of[0].items():
        values = np.concatenate([columns[key].values for columns in columns_of])
        array = _arrow(values, column.dtype)
        if key in table.column_names:
            table = table.set_column(table.column_names.index(key), key, array)
        else:
            table = table.append_column(key, array)
    return table


def _episodes_stats(
    frames: pa.Table, lengths: list[int], features: dict, source: EpisodeStats, changed: set[str]
) -> EpisodeStats:
    """lerobot's per-episode stats of a shard's episodes (``frames``: ``lengths`` frames of
    each, one after another; ``source``: the source's stats of them): recomputed
    (``compute_episodes_stats``) for ``changed`` columns and for those ``source`` lacks,
    copied otherwise."""
    numeric = [k for k in frames.column_names if features[k]["dtype"] not in ("string", "language")]
    todo = [k for k in numeric if k in changed or k not in source]
    computed = compute_episodes_stats(
        {k: column_values(frames[k]) for k in todo}, lengths, features
    )
    return {**stored_columns(computed), **{k: source[k] for k in numeric if k not in todo}}


def shard_starts(shards: list[Shard], view: DatasetView) -> dict[int, tuple[int, int]]:
    """Each shard's first (episode_index, index) in the output: episodes are renumbered from 0
    in plan order and keep every frame."""
    starts, episode, frame = {}, 0, 0
    for shard in shards:
        starts[shard.index] = (episode, frame)
        episode += len(shard.items)
        frame += sum(view.episode(e).length for e in shard.items)
    return starts


def augment_shard_input(job: AugmentJob, shard: Shard) -> str:
    """The files a shard reads: its episodes' data files and extras folders."""
    view = _view(job.source)
    paths = [view.episode(e).data_path for e in shard.items]
    paths += [episode_dir(view.extras_dir, e) for e in shard.items]
    return files_digest(paths)


def fingerprint_of(
    cfg: AugmentConfig,
    source: FeatureSource,
    view: DatasetView,
    episodes: list[int],
    shard_size: int,
) -> dict:
    return {
        "step": "augment",
        **options_fingerprint(cfg),
        "input": fingerprint_dataset(view),
        **source.parameters(),
        "episodes": episodes,
        "shard_size": shard_size,
    }


def selected_episodes(
    view: DatasetView, wanted: list[int] | None, needs_extras: bool = True
) -> list[int]:
    all_episodes = [e.index for e in view.episodes]
    episodes = sorted(set(wanted)) if wanted else all_episodes
    missing = sorted(set(episodes) - set(all_episodes))
    if missing:
        raise DatasetError(
            f"{view.root}: episodes {render_episode_spec(missing)} do not exist (the dataset "
            f"has episodes {all_episodes[0]}-{all_episodes[-1]})"
        )
    if needs_extras and not view.extras_dir.is_dir():
        raise DatasetError(
            f"{view.extras_dir}: no extras/ folder: the dataset has no saved simulator states to replay"
        )
    return episodes


@guarded
def augment(cfg: AugmentConfig, on_episodes: Callable[[int], None] | None = None) -> AugmentReport:
    """Write ``cfg.out``: the source dataset plus the feature source's columns."""
    view = open_dataset(cfg.source)
    source = make_feature_source(cfg.feature_source, **cfg.source_options())
    episodes = selected_episodes(view, cfg.episodes, source.needs_extras)
    shard_size = cfg.shard_size or default_shard_size(len(episodes))
    shards = plan_shards(episodes, shard_size)
    job = AugmentJob(cfg, v3_info(view), shard_starts(shards, view))
    fingerprint = fingerprint_of(cfg, source, view, episodes, shard_size)
    resumed = [0]

    def on_shard(shard: Shard, _summary: dict, was_resumed: bool) -> None:
        resumed[0] += int(was_resumed)
        if on_episodes:
            on_episodes(len(shard.items))

    summaries = run_sharded(
        Path(cfg.out),
        fingerprint,
        shards,
        augment_shard,
        job,
        AugmentMerge(cfg, source, view, episodes, fingerprint, time.perf_counter()),
        executor=cfg.executor,
        resume=cfg.resume,
        on_shard=on_shard,
        noun="episodes",
        inputs=[Path(cfg.source)],
        shard_input=augment_shard_input,
    )
    if not summaries:
        return AugmentReport(Path(cfg.out), [], skipped=True)
    records = [r for s in summaries for r in s["records"]]
    return AugmentReport(Path(cfg.out), records, resumed_shards=resumed[0])


@dataclass
class AugmentMerge:
    """augment's ``StreamingMerge``: each shard's frames and its episodes' ``extras/`` go into
    the output as soon as the shards before it are merged; ``finish`` checks the records of
    every episode, then adds the source's videos and meta files, the per-episode records and
    the card."""

    cfg: AugmentConfig
    source: FeatureSource
    view: DatasetView
    episodes: list[int]
    fingerprint: dict
    started: float
    frames: FrameShardMerger | None = None
    merged_episodes: int = 0

    def add(self, shard: Shard, shard_dir: Path, _summary: dict, tmp: Path) -> None:
        self.frames = self.frames or FrameShardMerger(tmp, shard_stats=True)
        self.frames.add(shard_dir)
        copy_extras(self.view, tmp, list(shard.items), first=self.merged_episodes)
        self.merged_episodes += len(shard.items)

    def finish(self, done: list, tmp: Path) -> None:
        cfg, view = self.cfg, self.view
        records = [r for _, _, summary in done for r in summary["records"]]
        self.source.check(records)
        if self.frames is None:
            raise DatasetError(f"{cfg.source}: no episodes to augment")
        self.frames.finish()
        if cfg.videos:
            add_source_videos(view, tmp, self.episodes)
        kept = copy_source_meta(view, tmp)
        table = pa.Table.from_pylist(
            [{"output_episode_index": i, **r} for i, r in enumerate(records)]
        )
        pq.write_table(table, tmp / AUGMENT_EPISODES_PATH)
        docs = {k: FeatureDoc(**v) for k, v in done[-1][2]["docs"].items()}
        seconds = time.perf_counter() - self.started
        meta = card_for(
            read_card_meta(view.root),
            cfg,
            self.source.card(records),
            docs,
            self.fingerprint,
            seconds,
        )
        if "expert success rate" in meta.summary_extra:  # restated for the episodes kept
            meta.summary_extra["expert success rate"] = _success_rate(view, self.episodes)
        lines = layout_conventions(view, cfg, done[-1][2].get("named", {}), kept)
        meta.conventions += [line for line in lines if line not in meta.conventions]
        write_card(tmp, meta)


def layout_conventions(
    view: DatasetView, cfg: AugmentConfig, named: dict[str, str], kept: list[str]
) -> list[str]:
    """What the card says about the input's layout: element names filled in (and from
    where), the dtype of a concatenated state, and the input's meta files kept unchanged."""
    lines = []
    if named:
        lines.append(
            "Element names filled in for features the input left unnamed: "
            + "; ".join(f"{k} from {rule}" for k, rule in sorted(named.items()))
            + "."
        )
    names = view.feature_names("observation.state")
    if names is not None and "base_quat_w" in names.names:
        lines.append(
            "observation.state's quaternions are (x, y, z, w), as robosuite's T.mat2quat "
            "writes them; base_to_eef_pos is in the base frame: "
            "eef_pos = base_pos + R(base_quat) @ base_to_eef_pos (world metres)."
        )
    if cfg.concat_state:
        dtype = view.features.get("observation.state", {}).get("dtype")
        kept_dtype = dtype if dtype in ("float32", "float64") else "float32"
        lines.append(
            f"observation.state keeps the input's dtype ({kept_dtype}) in info.json and in the "
            "data; the appended features are their float32 values"
            + (" widened to float64." if kept_dtype == "float64" else ".")
        )
    if kept:
        lines.append(
            "Kept from the input unchanged, not read by demoforge: "
            + ", ".join(kept)
            + (
                " (the input's GR00T-style stats, mean/std/min/max/q01/q99 over all its "
                "frames; meta/stats.json is lerobot's, recomputed over this dataset's frames, "
                "q01/q99 included)"
                if SOURCE_STATS_PATH.as_posix() in kept
                else ""
            )
            + ". meta/modality.json describes the input's columns"
            + (
                ": observation.state has the appended features after its ranges."
                if cfg.concat_state and "meta/modality.json" in kept
                else "."
            )
        )
    return lines


def _success_rate(view: DatasetView, episodes: list[int]) -> str:
    """``"87.5% (14/16)"`` from the ``success`` of each episode's ep_meta.json."""
    flags = []
    for episode in episodes:
        path = episode_dir(view.extras_dir, episode) / "ep_meta.json"
        flags.append(bool(json.loads(path.read_text()).get("success")) if path.exists() else False)
    return f"{sum(flags) / max(len(flags), 1):.1%} ({sum(flags)}/{len(flags)})"


def card_for(
    source_meta: CardMeta | None,
    cfg: AugmentConfig,
    section,
    docs: dict[str, FeatureDoc],
    fingerprint: dict,
    seconds: float | None = None,
) -> CardMeta:
    meta = source_meta or CardMeta(title=Path(cfg.source).name, description="")
    meta.title = f"{meta.title} + {cfg.feature_source} features"
    meta.description += f"\n\nAugmented by `demoforge augment`: {section.description}."
    for key, doc in docs.items():
        if key == "observation.state":
            old = meta.feature_docs.get(key, FeatureDoc())
            doc = FeatureDoc(
                (old.units or "the input's, per element name") + "; then the appended features'",
                (old.definition or "the input's observation.state")
                + ", then the features appended by --concat-state",
            )
        meta.feature_docs[key] = doc
    meta.conventions += section.conventions
    meta.summary_extra.update(section.summary)
    meta.provenance.append(
        ProvenanceStep(
            step="augment",
            command=command_line("augment", cfg),
            seconds=seconds,
            parameters={k: v for k, v in fingerprint.items() if k not in ("step", "input")},
            input_fingerprint=fingerprint["input"],
            figures=section.figures,
        )
    )
    return meta
