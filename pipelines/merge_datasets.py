"""``demoforge merge``: several LeRobot v3.0 datasets as one, with their ``extras/``.

lerobot's ``aggregate_datasets`` (the code behind ``lerobot-edit-dataset merge``) merges data,
videos, tasks and stats, and drops what it does not know: the saved simulator states. Here it
does the merge, into a folder written aside, and each input's ``extras/`` episodes are copied
after it, renumbered as lerobot renumbers the episodes (input order, then episode order). The
inputs must agree on what their episodes mean: fps, features, and the environment their
states were saved from (``extras/dataset_meta.json`` without its tool versions).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from demoforge.data_cards.card import CardMeta, ProvenanceStep, command_line, read_card_meta
from demoforge.errors import OptionError
from demoforge.options import input_path, output_path
from demoforge.pipelines.cards import damaged_files, write_card
from demoforge.pipelines.machinery.atomic import atomic_output_dir
from demoforge.pipelines.machinery.dataset_io import (
    DatasetError,
    DatasetView,
    dataset_fingerprint,
    open_dataset,
)
from demoforge.pipelines.machinery.guard import guarded
from demoforge.pipelines.machinery.merge import copy_extras

# dataset_meta.json keys that may differ between inputs recorded from the same environment
TOOL_KEYS = frozenset({"versions"})


@dataclass
class MergeConfig:
    sources: list[Path] = input_path(
        help="Datasets to merge (v3.0), in the order their episodes follow.", positional=True
    )
    out: Path = output_path(help="Output dataset folder (must not exist).")

    def __post_init__(self) -> None:
        if len(self.sources) < 2:
            raise OptionError("merge needs at least two datasets")


@dataclass
class MergeReport:
    out: Path
    episodes: int
    frames: int
    extras: bool  # whether the merged dataset has extras/ (every input had)


def check_readable(view: DatasetView) -> None:
    """Every file ``cards.damaged_files`` checks is whole (JSON, saved states and models, every
    page of the data files), every metadata parquet file's footer reads and every video opens,
    so that damage is named here, by file, rather than deep inside lerobot."""
    import av
    import pyarrow as pa
    import pyarrow.parquet as pq

    root = Path(view.root)
    damaged = damaged_files(root)
    if damaged:
        raise DatasetError(damaged[0])
    for path in sorted((root / "meta").rglob("*.parquet")):  # data/ was read page by page
        try:
            pq.read_metadata(path)
        except (pa.ArrowException, OSError) as exc:
            raise DatasetError(f"{path}: not a readable parquet file ({exc})") from exc
    for path in sorted((root / "videos").rglob("*.mp4")):
        try:
            with av.open(str(path)) as container:
                container.streams.video[0]  # noqa: B018 (raises IndexError without one)
        except (av.error.FFmpegError, IndexError) as exc:
            raise DatasetError(f"{path}: not a readable video ({exc})") from exc


CONCAT_UNSAFE = ("'", "\n", "\r")  # lerobot writes paths into ffmpeg concat lists unquoted


def check_concat_safe(paths: list[Path]) -> None:
    """lerobot's video merge lists each file as ``file '<absolute path>'`` in an ffmpeg
    concat file without escaping: a quote or a line break in a path breaks the list (or adds
    entries to it), so such a path is refused, naming it."""
    for path in paths:
        full = str(Path(path).absolute())
        if any(c in full for c in CONCAT_UNSAFE):
            raise DatasetError(
                f"{full}: merge cannot handle a path with a quote (') or a line break (lerobot "
                "lists videos for ffmpeg unescaped): rename or link it elsewhere"
            )


def check_mergeable(views: list[DatasetView]) -> bool:
    """Refuse inputs whose episodes cannot share one dataset, naming the input that differs
    from the first; returns whether they have ``extras/`` (all of them or none)."""
    first = views[0]
    for view in views:
        if not view.version.startswith("v3"):
            raise DatasetError(f"{view.root}: merge reads v3.0 datasets (this is {view.version})")
    for view in views[1:]:
        if view.fps != first.fps:
            raise DatasetError(f"{view.root}: fps {view.fps}, but {first.root} has {first.fps}")
        mine, theirs = _feature_shapes(view), _feature_shapes(first)
        if mine != theirs:
            differ = sorted(k for k in mine.keys() | theirs.keys() if mine.get(k) != theirs.get(k))
            raise DatasetError(
                f"{view.root}: features differ from {first.root}'s: {', '.join(differ)}"
            )
    with_extras = [v.extras_dir.is_dir() for v in views]
    if any(with_extras) and not all(with_extras):
        missing = next(v.root for v, has in zip(views, with_extras, strict=True) if not has)
        raise DatasetError(
            f"{missing}: has no extras/ where other inputs have saved states: merged, its "
            "episodes would have none"
        )
    environment = _environment(first)
    for view in views[1:] if with_extras[0] else []:
        if _environment(view) != environment:
            raise DatasetError(
                f"{view.extras_dir / 'dataset_meta.json'}: recorded from another environment "
                f"than {first.extras_dir / 'dataset_meta.json'} (env name, kwargs or controller)"
            )
    return all(with_extras)


def _feature_shapes(view: DatasetView) -> dict[str, tuple]:
    """Per feature: (dtype, shape, names), what an episode's frames must agree on."""
    return {
        key: (f.get("dtype"), tuple(f.get("shape") or ()), json.dumps(f.get("names")))
        for key, f in view.features.items()
    }


def _environment(view: DatasetView) -> dict:
    return {k: v for k, v in view.dataset_meta.items() if k not in TOOL_KEYS}


@guarded
def merge_datasets(cfg: MergeConfig) -> MergeReport:
    """Write ``cfg.out``: the inputs' episodes in order, merged by lerobot's
    ``aggregate_datasets``, with every input's ``extras/`` renumbered alongside and a card
    whose provenance names every input."""
    from lerobot.datasets.aggregate import aggregate_datasets

    sources = [Path(s) for s in cfg.sources]
    views = [open_dataset(s) for s in sources]
    for view in views:
        check_readable(view)
    with_extras = check_mergeable(views)
    if any(view.video_keys for view in views):
        check_concat_safe([*sources, Path(cfg.out)])
    with atomic_output_dir(Path(cfg.out)) as tmp:
        aggregate_datasets(
            repo_ids=[f"local/{s.name}" for s in sources],
            aggr_repo_id=f"local/{Path(cfg.out).name}",
            roots=sources,
            aggr_root=tmp,
        )
        first = 0
        for view in views:
            episodes = [e.index for e in view.episodes]
            copy_extras(view, tmp, episodes, first)
            first += len(episodes)
        write_card(tmp, _card_meta(sources))
    episodes = [e for view in views for e in view.episodes]
    return MergeReport(Path(cfg.out), len(episodes), sum(e.length for e in episodes), with_extras)


def _card_meta(sources: list[Path]) -> CardMeta | None:
    """The first input's card text, with a ``merge`` step naming every input."""
    meta = read_card_meta(sources[0])
    if meta is None:
        return None
    meta.title = f"{meta.title} (merged with {len(sources) - 1} more)"
    meta.provenance.append(
        ProvenanceStep(
            step="merge",
            command=command_line(),
            parameters={
                "inputs": [str(s) for s in sources],
                "input_fingerprints": [dataset_fingerprint(s) for s in sources],
            },
        )
    )
    return meta
