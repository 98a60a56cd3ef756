"""Writing and checking the data card of a dataset on disk.

``card --check`` checks facts, not only the template: every figure the card states (episodes,
frames, feature shapes, success rate) is recomputed from the data files and compared.
"""

from __future__ import annotations

import gzip
import json
import zipfile
import zlib
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from demoforge.data_cards.card import (
    CARD_META,
    SUCCESS_OPENNESS,
    CardMeta,
    DataFacts,
    fact_problems,
    read_card_meta,
    render_card,
    write_card_meta,
)
from demoforge.errors import VideoDecodeError
from demoforge.pipelines.machinery.atomic import NotOursError, write_text_atomic
from demoforge.pipelines.machinery.dataset_io import (
    DatasetError,
    DatasetView,
    open_dataset,
)
from demoforge.pipelines.machinery.extras import episode_dir


def _read_facts_columns(path: Path) -> tuple[pa.Schema, pa.Table]:
    """The file's schema, and the columns whose values the facts need: the episode and frame
    indices, the success flags and the variable-length lists (the others' shapes are in
    their types)."""
    wanted = {"episode_index", "frame_index", *(key for _, key, _ in SUCCESS_SOURCES)}
    try:
        file = pq.ParquetFile(path)
        schema = file.schema_arrow
        columns = [f.name for f in schema if f.name in wanted or pa.types.is_list(f.type)]
        return schema, file.read(columns=columns)
    except (pa.ArrowException, OSError) as exc:
        raise DatasetError(f"{path}: cannot read parquet: {exc}") from exc


def _type_shape(column_type: pa.DataType) -> tuple[int, ...] | None:
    """(L,) of a fixed-size list type, (1,) of a number or bool, None for anything else."""
    if pa.types.is_fixed_size_list(column_type):
        return (column_type.list_size,)
    numeric = pa.types.is_integer(column_type) or pa.types.is_floating(column_type)
    return (1,) if numeric or pa.types.is_boolean(column_type) else None


def _column_shape(column: pa.ChunkedArray) -> tuple[int, ...] | None:
    """(L,) of a list column whose every row has length L; (1,) for a scalar column; None
    for anything else (mixed lengths give (-1,) so that no stated shape matches)."""
    if pa.types.is_list(column.type) or pa.types.is_fixed_size_list(column.type):
        lengths = pc.list_value_length(column)
        low, high = pc.min(lengths).as_py(), pc.max(lengths).as_py()
        return (int(low),) if low == high and low is not None else (-1,)
    if pa.types.is_integer(column.type) or pa.types.is_floating(column.type):
        return (1,)
    if pa.types.is_boolean(column.type):
        return (1,)
    return None


def _column_dtype(column_type: pa.DataType) -> str | None:
    """The element dtype of a scalar or list column as info.json names it, or None for
    anything not numeric."""
    if pa.types.is_list(column_type) or pa.types.is_fixed_size_list(column_type):
        column_type = column_type.value_type
    if pa.types.is_boolean(column_type):
        return "bool"
    if pa.types.is_integer(column_type) or pa.types.is_floating(column_type):
        return column_type.to_pandas_dtype().__name__
    return None


def _video_shape(view: DatasetView, key: str) -> tuple[int, ...] | None:
    import av

    path = view.episodes[0].videos[key][0] if view.episodes else None
    if path is None or not path.exists():
        return None
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            return (int(stream.codec_context.height), int(stream.codec_context.width), 3)
    except (av.FFmpegError, IndexError) as exc:
        reason = "no video stream" if isinstance(exc, IndexError) else exc.strerror or exc
        raise VideoDecodeError(
            f"cannot read the video ({reason})", file=path, episode=view.episodes[0].index
        ) from exc


def _update_last_frames(last: dict[int, tuple[int, object]], table: pa.Table, key: str) -> None:
    """Fold one data table into ``last``: ``{episode_index: (frame_index, value of key)}`` at
    the latest frame seen so far of each episode."""
    if key not in table.column_names:
        return
    episodes = table["episode_index"].to_pylist()
    frames = table["frame_index"].to_pylist()
    values = table[key].to_pylist()
    for ep, frame, value in zip(episodes, frames, values, strict=True):
        if ep not in last or frame > last[ep][0]:
            last[ep] = (frame, value)


def _first(value) -> float:
    return float(np.asarray(value, dtype=float).reshape(-1)[0])


def _flag(value) -> bool:
    return bool(_first(value))


def _ep_meta_successes(view: DatasetView, episodes: list[int]) -> tuple[int, int] | None:
    flags = []
    for ep in episodes:
        path = episode_dir(view.extras_dir, ep) / "ep_meta.json"
        if not path.exists():
            return None
        try:
            meta = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise DatasetError(f"{path}: episode {ep}: cannot read ep_meta.json: {exc}") from exc
        if "success" not in meta:
            return None
        flags.append(bool(meta["success"]))
    return sum(flags), len(flags)


SUCCESS_SOURCES = (
    ("openness", "observation.door_openness", lambda v: _first(v) >= SUCCESS_OPENNESS),
    ("next.success", "next.success", _flag),
)


def read_data_facts(root: Path) -> DataFacts:
    """Episodes, frames, feature shapes and success flags recomputed from the data files,
    read one file at a time."""
    view = open_dataset(root)
    files = sorted((Path(root) / "data").rglob("*.parquet"))
    if not files:
        raise DatasetError(f"{Path(root) / 'data'}: no data files")
    episodes: set[int] = set()
    frames = 0
    column_shapes: dict[str, set] = {}
    column_dtypes: dict[str, set] = {}
    last: dict[str, dict[int, tuple[int, object]]] = {key: {} for _, key, _ in SUCCESS_SOURCES}
    for path in files:
        schema, table = _read_facts_columns(path)
        for column in ("episode_index", "frame_index"):
            if column not in table.column_names:
                raise DatasetError(f"{path}: no {column} column")
        episodes.update(pc.unique(table["episode_index"]).to_pylist())
        frames += table.num_rows
        for field in schema:
            read = field.name in table.column_names
            shape = _column_shape(table[field.name]) if read else _type_shape(field.type)
            column_shapes.setdefault(field.name, set()).add(shape)
            column_dtypes.setdefault(field.name, set()).add(_column_dtype(field.type))
        for _, key, _ in SUCCESS_SOURCES:
            _update_last_frames(last[key], table, key)
    shapes: dict[str, tuple[int, ...]] = {}
    for key, spec in view.features.items():
        if spec.get("dtype") == "video":
            shape = _video_shape(view, key)
        elif key in column_shapes:
            found = column_shapes[key]
            shape = found.pop() if len(found) == 1 else (-1,)
        else:
            shape = (0,)  # a feature the info states and no data file holds
        if shape is not None:
            shapes[key] = shape
    successes: dict[str, tuple[int, int]] = {}
    if (ep_meta := _ep_meta_successes(view, sorted(episodes))) is not None:
        successes["ep_meta"] = ep_meta
    for source, key, test in SUCCESS_SOURCES:
        if last[key]:
            successes[source] = (sum(test(v) for _, v in last[key].values()), len(last[key]))
    dtypes = {k: "/".join(sorted(v)) for k, v in column_dtypes.items() if None not in v}
    return DataFacts(len(episodes), frames, shapes, successes, dtypes)


def card_text(root: Path, meta: CardMeta | None = None, facts: DataFacts | None = None) -> str:
    """Render the card of the dataset at ``root`` from its files (and ``meta`` if given)."""
    view = open_dataset(root)
    meta = meta or read_card_meta(root) or CardMeta(title=Path(root).name, description="")
    facts = facts or read_data_facts(root)
    return render_card(view.info, sorted(view.tasks.values()), meta, facts)


def write_card(root: Path, meta: CardMeta | None = None) -> Path:
    """Store ``meta`` (when given) and (re)write README.md at the dataset root. Without
    ``meta``, a README.md that demoforge did not write (no ``meta/demoforge.json``: a hub
    dataset's card, the user's notes) is refused, never replaced."""
    root = Path(root)
    path = root / "README.md"
    if meta is not None:
        write_card_meta(root, meta)
    else:
        open_dataset(root)  # "not a LeRobot dataset" before anything else
        if (path.exists() or path.is_symlink()) and read_card_meta(root) is None:
            raise NotOursError(
                f"{path}: demoforge did not write this card (no {CARD_META} beside it), so it "
                "is left as it is: move it away to write a card here"
            )
    write_text_atomic(path, card_text(root, meta))
    return path


def damaged_files(root: Path) -> list[str]:
    """``"<file>: not valid JSON (...)"`` for each JSON file of ``meta/`` and ``extras/`` (the
    stats, the environment, each episode's metadata) that does not parse, then
    ``"<file>: damaged (...)"`` for each episode's saved states (``.npz``) or model
    (``.xml.gz``) and each data file (``.parquet``) whose CRC-32 checks fail or that is cut
    short: these formats carry checksums of their contents, so a flipped byte is found too
    (in a parquet file, in the pages written with one)."""
    root = Path(root)
    problems = []
    for path in sorted([*(root / "meta").glob("*.json"), *(root / "extras").rglob("*.json")]):
        try:
            json.loads(path.read_text(encoding="utf-8"))
        except (ValueError, UnicodeDecodeError) as exc:
            problems.append(f"{path}: not valid JSON ({exc})")
    for path in sorted((root / "extras").rglob("*.npz")):
        problems += _crc_problem(path, _check_zip)
    for path in sorted((root / "extras").rglob("*.gz")):
        problems += _crc_problem(path, _check_gzip)
    for path in sorted((root / "data").rglob("*.parquet")):
        problems += _crc_problem(path, _check_parquet_pages)
    return problems


def _check_parquet_pages(path: Path) -> None:
    """Every page read, one row group at a time; pages written with a CRC-32
    (``write_table_by_episode`` writes one, lerobot's writer does not) are checked against it."""
    data = pq.ParquetFile(path, page_checksum_verification=True)
    for group in range(data.num_row_groups):
        data.read_row_group(group)


def _check_zip(path: Path) -> None:
    with zipfile.ZipFile(path) as archive:
        bad = archive.testzip()
    if bad is not None:
        raise zipfile.BadZipFile(f"member {bad} fails its CRC-32")


def _check_gzip(path: Path) -> None:
    with gzip.open(path, "rb") as stream:
        while stream.read(1 << 20):
            pass


def _crc_problem(path: Path, check) -> list[str]:
    try:
        check(path)
    except (OSError, EOFError, zipfile.BadZipFile, zlib.error, pa.ArrowException) as exc:
        return [f"{path}: damaged ({exc})"]
    return []


def check_card(root: Path) -> list[str]:
    """Problems with the card of the dataset at ``root``; empty when it matches.

    First the metadata files that do not parse; then the figures the card states, recomputed
    from the data (episodes, frames, feature shapes, success rate); then the lines where
    README.md differs from the card the data renders. A folder that is not a dataset raises
    ``DatasetError`` saying so.
    """
    import difflib

    view = open_dataset(root)  # "not a LeRobot dataset" before anything else
    facts = read_data_facts(root)
    problems = damaged_files(root) + fact_problems(view.info, read_card_meta(root), facts)
    path = Path(root) / "README.md"
    if not path.exists():
        return [*problems, f"{path}: no data card"]
    expected = card_text(root, facts=facts).splitlines()
    try:
        actual = path.read_text(encoding="utf-8").splitlines()
    except UnicodeDecodeError as exc:
        return [*problems, f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start})"]
    return problems + [
        line
        for line in difflib.unified_diff(
            actual, expected, "README.md", "rendered from data", lineterm="", n=0
        )
        if not line.startswith("@@")
    ]
