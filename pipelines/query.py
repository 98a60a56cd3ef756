"""SQL over datasets and evaluation runs with DuckDB, reading the files in place.

Views, each with a ``dataset`` (or ``run``) column naming the folder it came from:

- ``frames``: one row per frame (v3.0 ``data/*/*.parquet`` or v2.1 per-episode parquet);
  vector features are DuckDB lists (``"observation.state"[1]``, 1-based) and every named
  element is also a scalar column ``"<feature>.<name>"`` (``"action.gripper"``), unnamed
  RoboCasa state and action by their known layout (``"observation.state.base_pos_x"``);
- ``episodes``: one row per episode (``episode_index``, ``length``, ``tasks``), joined with
  ``extras/episode_*/ep_meta.json`` when present (``success``, ``seed``, door openness...);
  the episode of an ``ep_meta.json`` is its folder's name (RoboCasa's ep_meta has no
  ``episode_index``), never a field inside it;
- ``tasks``: ``task_index``, ``task``;
- ``evals``: one row per evaluated episode of ``eval`` run folders (``episodes.parquet``);
- ``clips``, ``tracks``, ``track_metrics``: ``demoforge track`` output folders
  (``clips.parquet``, ``tracks/*.parquet``, ``metrics.parquet``), with a ``run`` column.

Datasets are untrusted input: nothing read from one is spliced into SQL unquoted. The
``frames`` data files are read by DuckDB's ``read_parquet`` over an explicit list of absolute
paths, which is also ``allowed_paths``; metadata and the other views are opened by pyarrow and
handed to DuckDB as Arrow relations (so are data files whose path holds glob characters).
DuckDB runs with ``enable_external_access = false`` and a locked configuration, and statements
that could write a file (COPY, EXPORT, ATTACH, ...) are refused: SQL can neither read other
files (``read_csv('/etc/passwd')``) nor write any, the data files included.
``allow_external_access=True`` lifts that for SQL the user trusts. A new view is one
function plus one entry in ``DATASET_VIEWS`` or ``EVAL_VIEWS``.
"""

from __future__ import annotations

import io
import json
import re
import uuid
from collections.abc import Callable, Collection
from dataclasses import dataclass, field
from pathlib import Path

import duckdb
import pyarrow as pa
import pyarrow.dataset as pads
import pyarrow.parquet as pq

from demoforge.errors import DemoforgeError
from demoforge.extractors.state_layout import RULE_MODALITY, RULE_ROBOCASA, declared_names
from demoforge.pipelines.commands import QUERY_FORMATS
from demoforge.pipelines.machinery.dataset_io import DatasetError, DatasetView

FORMATS = QUERY_FORMATS
# DuckDB's memory limit (its buffer manager: hash tables, sorts; it spills beyond it). The
# Arrow scans that feed it hold a few row groups per thread on top.
DEFAULT_MEMORY_LIMIT = 2**30
EPISODE_FOLDER = re.compile(r"episode_(\d+)")
_GLOB_CHARS = re.compile(r"[*?\[\]{}]")
# Statements that read or compute in memory. DuckDB may open the data files of the views
# (``allowed_paths``), so COPY, EXPORT, ATTACH, LOAD... could write over them: refused unless
# external access is allowed.
_IN_MEMORY_STATEMENTS = frozenset(
    getattr(duckdb.StatementType, name)
    for name in (
        "SELECT",
        "EXPLAIN",
        "CREATE",
        "INSERT",
        "UPDATE",
        "DELETE",
        "DROP",
        "ALTER",
        "PREPARE",
        "EXECUTE",
        "SET",
        "VARIABLE_SET",
        "PRAGMA",
        "TRANSACTION",
        "ANALYZE",
    )
)


class QueryError(DemoforgeError, ValueError):
    """A path that is neither a dataset nor an eval run, unreadable metadata, an output that
    would overwrite an input, or SQL that DuckDB rejects."""


@dataclass(frozen=True)
class Source:
    kind: str  # "dataset" | "eval"
    path: Path


def classify(path: Path) -> Source:
    path = Path(path)
    if (path / "meta" / "info.json").exists():
        return Source("dataset", path)
    if (path / "episodes.parquet").exists():
        return Source("eval", path)
    if (path / "clips.parquet").exists() and (path / "tracks").is_dir():
        return Source("track", path)
    raise QueryError(
        f"{path}: neither a LeRobot dataset (meta/info.json) nor an eval run (episodes.parquet)"
    )


def quote_ident(name: str) -> str:
    """``name`` as a DuckDB identifier: double-quoted, inner quotes doubled."""
    return '"' + str(name).replace('"', '""') + '"'


def sql_literal(value: str | Path) -> str:
    """``value`` as a DuckDB string literal: single-quoted, inner quotes doubled."""
    return "'" + str(value).replace("'", "''") + "'"


@dataclass(frozen=True)
class Relation:
    """One source's part of a view: the Arrow objects DuckDB scans, by key, and the SELECT
    over them, given each key's registered name as a quoted identifier. (A function rather
    than a template: dataset names and feature names may contain any character.) ``files``:
    the absolute paths the SELECT reads itself (``read_parquet``), the only files DuckDB may
    then open."""

    tables: dict[str, pa.Table | pads.Dataset]
    select: Callable[[dict[str, str]], str]
    files: tuple[str, ...] = ()


# --- dataset views ---------------------------------------------------------------------


def _parquet_dataset(files: list[Path], what: str) -> pads.Dataset:
    """A lazily read Arrow dataset over ``files`` whose schemas are unified by name."""
    schemas = []
    for path in files:
        try:
            schemas.append(pq.read_schema(path))
        except (pa.ArrowException, OSError) as exc:
            raise QueryError(f"{path}: {what}: cannot read parquet: {exc}") from exc
    try:
        schema = pa.unify_schemas(schemas)
    except pa.ArrowException as exc:
        raise QueryError(f"{files[0].parent}: {what}: files disagree on columns: {exc}") from exc
    return pads.dataset([str(p) for p in files], schema=schema, format="parquet")


def _named_columns(info: dict, columns: set[str]) -> list[str]:
    """``"feature"[i] AS "feature.name"`` for every named element of 1-d vector features,
    identifiers quoted (names come from the dataset); names that would collide are skipped."""
    out, taken = [], set(columns)
    for key, spec in info.get("features", {}).items():
        names = declared_names(spec)
        shape = spec.get("shape") or []
        if key not in columns or spec.get("dtype") in ("video", "image", "string"):
            continue
        if not isinstance(names, list) or len(shape) != 1 or shape[0] <= 1:
            continue
        for i, name in enumerate(names[: shape[0]]):
            alias = f"{key}.{name}"
            if alias not in taken:
                taken.add(alias)
                out.append(f"{quote_ident(key)}[{i + 1}] AS {quote_ident(alias)}")
    return out


def _layout_named_info(view: DatasetView) -> dict:
    """info.json with element names for unnamed vector features whose layout is known
    (RoboCasa's state and action, from meta/modality.json or the robot type); generic
    ``state_i`` names are not made up here."""
    info = {**view.info, "features": {k: dict(v) for k, v in view.features.items()}}
    for key, spec in info["features"].items():
        names = view.feature_names(key)
        if names is not None and names.rule in (RULE_MODALITY, RULE_ROBOCASA):
            spec["names"] = names.names
    return info


def _parquet_scan(files: list[Path]) -> tuple[str, tuple[str, ...]] | None:
    """DuckDB's own ``read_parquet`` over exactly ``files`` (absolute paths, schemas unified by
    name, no hive columns from folder names) and the paths it reads; None when a path holds
    a character DuckDB would read as a glob, so that the Arrow route reads it instead."""
    paths = tuple(str(Path(f).resolve()) for f in files)
    if any(_GLOB_CHARS.search(p) for p in paths):
        return None
    listed = ", ".join(sql_literal(p) for p in paths)
    scan = f"read_parquet([{listed}], union_by_name = true, hive_partitioning = false)"
    return scan, paths


def frames_relation(view: DatasetView) -> Relation:
    """Every data file's rows. DuckDB reads the files itself (``read_parquet``: parallel over
    row groups, only the columns the SQL names, in bounded memory), or through a lazily read
    Arrow dataset when a path holds glob characters."""
    files = sorted(view.root.glob("data/*/*.parquet"))
    if not files:
        raise QueryError(f"{view.root / 'data'}: no data parquet files")
    dataset = _parquet_dataset(files, "frames")
    named = _named_columns(_layout_named_info(view), set(dataset.schema.names))
    extra = "".join(f", {c}" for c in named)
    head = f"SELECT {sql_literal(view.root.name)} AS dataset, *{extra} FROM "
    native = _parquet_scan(files)
    if native is None:
        return Relation({"rel": dataset}, lambda rel: head + rel["rel"])
    scan, paths = native
    return Relation({}, lambda rel: head + scan, files=paths)


def _without_empty_dicts(value: object) -> object:
    """``value`` with every empty JSON object (``{}``, at any depth) replaced by None: an
    empty dict has no Arrow struct type DuckDB reads, and as JSON text it would be the
    string ``"{}"`` rather than NULL."""
    if isinstance(value, dict):
        return {k: _without_empty_dicts(v) for k, v in value.items()} or None
    if isinstance(value, list):
        return [_without_empty_dicts(v) for v in value]
    return value


def _json_safe_column(values: list) -> pa.Array:
    """``values`` as an Arrow column DuckDB can read: empty objects as NULL, mixed values as
    JSON text."""
    values = [_without_empty_dicts(v) for v in values]

    def has_empty_struct(t: pa.DataType) -> bool:
        if pa.types.is_struct(t):
            return t.num_fields == 0 or any(has_empty_struct(f.type) for f in t)
        if pa.types.is_list(t) or pa.types.is_large_list(t):
            return has_empty_struct(t.value_type)
        return False

    try:
        array = pa.array(values)
        if not has_empty_struct(array.type):
            return array
    except (pa.ArrowException, TypeError, ValueError, OverflowError):
        pass
    return pa.array([None if v is None else json.dumps(v) for v in values], pa.string())


def ep_meta_table(extras_dir: Path, reserved: set[str]) -> pa.Table | None:
    """One row per ``extras/episode_NNNNNN/ep_meta.json``: ``episode_index`` from the folder
    name, then every top-level field (a field named like a column in ``reserved`` becomes
    ``ep_meta.<field>``; an ``episode_index`` field inside the JSON is ignored)."""
    rows: dict[int, dict] = {}
    for folder in sorted(Path(extras_dir).glob("episode_*")):
        match = EPISODE_FOLDER.fullmatch(folder.name)
        path = folder / "ep_meta.json"
        if not match or not path.is_file():
            continue
        episode = int(match[1])
        try:
            meta = json.loads(path.read_text(encoding="utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise QueryError(f"{path}: episode {episode}: invalid JSON: {exc}") from exc
        if not isinstance(meta, dict):
            raise QueryError(f"{path}: episode {episode}: expected a JSON object")
        rows[episode] = meta
    if not rows:
        return None
    keys: list[str] = []
    for meta in rows.values():
        keys += [k for k in meta if k not in keys and k != "episode_index"]
    columns = {"episode_index": pa.array(list(rows), pa.int64())}
    for key in keys:
        name = f"ep_meta.{key}" if key in reserved else key
        columns[name] = _json_safe_column([meta.get(key) for meta in rows.values()])
    return pa.table(columns)


def _episode_table(view: DatasetView) -> pa.Table:
    """``episode_index``, ``length``, ``tasks`` of every episode (v3.0 episode parquet files,
    only those columns; v2.1 ``episodes.jsonl``)."""
    if view.version.startswith("v3"):
        files = sorted((view.root / "meta" / "episodes").glob("*/*.parquet"))
        if not files:
            raise QueryError(f"{view.root / 'meta' / 'episodes'}: no episode metadata files")
        columns = ["episode_index", "length", "tasks"]
        dataset = _parquet_dataset(files, "episode metadata")
        missing = [c for c in columns if c not in dataset.schema.names]
        if missing:
            raise QueryError(f"{files[0].parent}: episode metadata lacks columns {missing}")
        return dataset.to_table(columns=columns).sort_by("episode_index")
    episodes = view.episodes
    return pa.table(
        {
            "episode_index": pa.array([e.index for e in episodes], pa.int64()),
            "length": pa.array([e.length for e in episodes], pa.int64()),
            "tasks": pa.array([e.tasks for e in episodes], pa.list_(pa.string())),
        }
    )


def episodes_relation(view: DatasetView) -> Relation:
    base = _episode_table(view)
    name = sql_literal(view.root.name)
    meta = ep_meta_table(view.extras_dir, {"dataset", "length", "tasks"})
    if meta is None:
        return Relation({"rel": base}, lambda rel: f"SELECT {name} AS dataset, * FROM {rel['rel']}")
    return Relation(
        {"e": base, "m": meta},
        lambda rel: (
            f"SELECT {name} AS dataset, e.*, m.* EXCLUDE (episode_index) "
            f"FROM {rel['e']} e LEFT JOIN {rel['m']} m USING (episode_index) ORDER BY e.episode_index"
        ),
    )


def tasks_relation(view: DatasetView) -> Relation:
    tasks = view.tasks
    table = pa.table(
        {
            "task_index": pa.array(list(tasks), pa.int64()),
            "task": pa.array(list(tasks.values()), pa.string()),
        }
    )
    head = f"SELECT {sql_literal(view.root.name)} AS dataset, * FROM "
    return Relation({"rel": table}, lambda rel: head + rel["rel"])


def evals_relation(path: Path) -> Relation:
    summary_path = path / "summary.json"
    summary = {}
    if summary_path.exists():
        try:
            summary = json.loads(summary_path.read_text(encoding="utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise QueryError(f"{summary_path}: invalid JSON: {exc}") from exc
    policy = sql_literal(str(summary.get("policy", "")) if isinstance(summary, dict) else "")
    dataset = _parquet_dataset([path / "episodes.parquet"], "eval episodes")
    head = f"SELECT {sql_literal(path.name)} AS run, {policy} AS policy, * FROM "
    return Relation({"rel": dataset}, lambda rel: head + rel["rel"])


DATASET_VIEWS: dict[str, Callable[[DatasetView], Relation | None]] = {
    "frames": frames_relation,
    "episodes": episodes_relation,
    "tasks": tasks_relation,
}
EVAL_VIEWS: dict[str, Callable[[Path], Relation | None]] = {"evals": evals_relation}


def _track_relation(path: Path, files: list[Path], what: str) -> Relation | None:
    files = [f for f in files if f.exists()]
    if not files:
        return None
    head = f"SELECT {sql_literal(path.name)} AS run, * FROM "
    dataset = _parquet_dataset(files, what)
    return Relation({"rel": dataset}, lambda rel: head + rel["rel"])


TRACK_VIEWS: dict[str, Callable[[Path], Relation | None]] = {
    "clips": lambda p: _track_relation(p, [p / "clips.parquet"], "clips"),
    "tracks": lambda p: _track_relation(p, sorted((p / "tracks").glob("*.parquet")), "tracks"),
    "track_metrics": lambda p: _track_relation(p, [p / "metrics.parquet"], "track metrics"),
}


# --- connection -------------------------------------------------------------------------


@dataclass
class _Views:
    relations: dict[str, list[Relation]] = field(default_factory=dict)

    def add(self, name: str, relation: Relation | None) -> None:
        if relation is not None:
            self.relations.setdefault(name, []).append(relation)


def referenced_views(sql: str) -> set[str]:
    """The view names that occur in ``sql`` as words (case-insensitive, quoted or not): the
    views a query may read. A name in a string or an alias also counts, which only costs
    building a view the query does not read."""
    names = {*DATASET_VIEWS, *EVAL_VIEWS, *TRACK_VIEWS}
    return {n for n in names if re.search(rf"(?<![\w$]){n}(?![\w$])", sql, re.IGNORECASE)}


def _collect_views(sources: list[Source], wanted: Collection[str] | None = None) -> _Views:
    """The relations of every view over ``sources``, or only of the views in ``wanted``
    (each dataset's info.json is read either way)."""
    views = _Views()
    for source in sources:
        if source.kind == "dataset":
            info = source.path / "meta" / "info.json"
            try:
                dataset = DatasetView(source.path)
                for name, build in DATASET_VIEWS.items():
                    if wanted is None or name in wanted:
                        views.add(name, build(dataset))
            except QueryError:
                raise
            except KeyError as exc:
                raise QueryError(f"{info}: missing field {exc}") from exc
            except DatasetError as exc:
                raise QueryError(str(exc)) from exc
        else:
            builders = TRACK_VIEWS if source.kind == "track" else EVAL_VIEWS
            for name, build in builders.items():
                if wanted is None or name in wanted:
                    views.add(name, build(source.path))
    return views


def connect(
    paths: list[Path | str],
    allow_external_access: bool = False,
    memory_limit: int = DEFAULT_MEMORY_LIMIT,
    views: Collection[str] | None = None,
) -> duckdb.DuckDBPyConnection:
    """An in-memory DuckDB connection with the views above over ``paths`` (only those named in
    ``views``, None: all), DuckDB's memory held to ``memory_limit`` bytes (larger aggregations
    and sorts spill to its temporary directory), parquet footers parsed once per connection
    (lerobot writes one row group per episode: a 100 MB file's footer is ~7 MB), no parquet
    prefetching and no progress bar. Unless ``allow_external_access``, DuckDB may touch no file and its
    configuration is locked."""
    sources = [classify(Path(p)) for p in paths]
    if not sources:
        raise QueryError("no dataset or eval run given")
    if memory_limit < 1:
        raise QueryError(f"memory limit {memory_limit} bytes: expected a positive size")
    relations = _collect_views(sources, views)
    con = duckdb.connect(
        config={"python_enable_replacements": False, "memory_limit": f"{int(memory_limit)}B"}
    )
    con.execute("SET enable_progress_bar = false")
    con.execute("SET parquet_metadata_cache = true")
    # prefetching costs ~4x the CPU on lerobot's files of ~80-row row groups (measured on 3
    # files of 10M frames: 3.5 s user+sys -> 1.1 s)
    con.execute("SET disable_parquet_prefetching = true")
    for name, parts in relations.relations.items():
        selects = []
        for i, relation in enumerate(parts):
            names = {}
            for key, arrow in relation.tables.items():
                names[key] = quote_ident(f"_{name}_{i}_{key}")
                con.register(f"_{name}_{i}_{key}", arrow)
            selects.append(f"({relation.select(names)})")
        con.execute(f"CREATE VIEW {quote_ident(name)} AS " + " UNION ALL BY NAME ".join(selects))
    if not allow_external_access:
        files = sorted({f for rels in relations.relations.values() for r in rels for f in r.files})
        if files:
            con.execute(f"SET allowed_paths = [{', '.join(sql_literal(f) for f in files)}]")
        con.execute("SET enable_external_access = false")
        con.execute("SET lock_configuration = true")
    return con


def check_statements(con: duckdb.DuckDBPyConnection, sql: str) -> None:
    """Refuse ``sql`` holding a statement that could write a file (COPY, EXPORT, ATTACH,
    LOAD, INSTALL, CALL...): the views' data files are open to DuckDB."""
    for statement in con.extract_statements(sql):
        if statement.type not in _IN_MEMORY_STATEMENTS:
            kind = statement.type.name
            raise QueryError(
                f"SQL error: {kind} statements are refused (demoforge query reads only the "
                "views over the given paths and writes nothing; pass --allow-external-access "
                "to let SQL read or write other files)"
            )


def query(
    paths: list[Path | str],
    sql: str,
    allow_external_access: bool = False,
    memory_limit: int = DEFAULT_MEMORY_LIMIT,
) -> pa.Table:
    """Run ``sql`` over the views of ``paths`` that it names (DuckDB streams the parquet files;
    only the result is held whole; a frames-only query reads no ep_meta.json); DuckDB's errors
    come back as ``QueryError``."""
    views = referenced_views(sql) or None  # none named (SHOW TABLES...): all of them
    con = connect(paths, allow_external_access, memory_limit, views)
    try:
        if not allow_external_access:
            check_statements(con, sql)
        return con.sql(sql).to_arrow_table()
    except duckdb.PermissionException as exc:
        raise QueryError(
            f"SQL error: {exc} (demoforge query reads only the views over the given paths; "
            "pass --allow-external-access to let SQL read or write other files)"
        ) from exc
    except duckdb.Error as exc:
        raise QueryError(f"SQL error: {exc}") from exc
    finally:
        con.close()


# --- output -----------------------------------------------------------------------------


def check_output_path(out: Path, inputs: list[Path | str]) -> None:
    """Refuse an ``out`` that is, or lies inside, one of the queried ``inputs``, or exists."""
    target = Path(out).resolve()
    for path in inputs:
        root = Path(path).resolve()
        if target == root or target.is_relative_to(root):
            raise QueryError(
                f"--out {out} is inside the queried {path}: write the result elsewhere"
            )
    if Path(out).exists() or Path(out).is_symlink():
        raise QueryError(f"--out {out} already exists; choose another file")


def _nested(t: pa.DataType) -> bool:
    return (
        pa.types.is_list(t)
        or pa.types.is_large_list(t)
        or pa.types.is_fixed_size_list(t)
        or pa.types.is_struct(t)
        or pa.types.is_map(t)
    )


def lists_as_json(table: pa.Table) -> pa.Table:
    """``table`` with every list/struct/map column as JSON text (CSV has no nested types);
    binary columns are refused, as CSV cannot hold them faithfully."""
    for i, column_field in enumerate(table.schema):
        if pa.types.is_binary(column_field.type) or pa.types.is_large_binary(column_field.type):
            raise QueryError(
                f"column {column_field.name!r} holds binary data, which CSV cannot hold: "
                "select other columns or use --format parquet"
            )
        if _nested(column_field.type):
            try:
                text = [None if v is None else json.dumps(v) for v in table.column(i).to_pylist()]
            except TypeError as exc:
                raise QueryError(
                    f"column {column_field.name!r} cannot be written as JSON text: {exc}; "
                    "use --format parquet"
                ) from exc
            table = table.set_column(i, column_field.name, pa.array(text, pa.string()))
    return table


def format_table(
    table: pa.Table, fmt: str, out: Path | None = None, inputs: list[Path | str] = ()
) -> str:
    """Render ``table`` as ``table`` (aligned text), ``csv`` (lists as JSON text) or ``json``
    text, or write it to ``out`` (parquet, or any format) through a temporary sibling;
    returns the text to print ('' when written). ``out`` may not lie inside ``inputs``."""
    import pyarrow.csv as pacsv

    if fmt not in FORMATS:
        raise QueryError(f"unknown format {fmt!r}; use {', '.join(FORMATS)}")
    if out is not None:
        check_output_path(out, list(inputs))
    if fmt == "parquet":
        if out is None:
            raise QueryError("--format parquet needs --out FILE")
        _write_atomic(Path(out), lambda tmp: pq.write_table(table, tmp))
        return ""
    if fmt == "csv":
        buffer = io.BytesIO()
        pacsv.write_csv(lists_as_json(table), buffer)
        text = buffer.getvalue().decode()
    elif fmt == "json":
        text = json.dumps(table.to_pylist(), indent=2, default=str)
    else:
        text = table.to_pandas().to_string(index=False, max_colwidth=60)
    if out is not None:
        _write_atomic(Path(out), lambda tmp: tmp.write_text(text, encoding="utf-8"))
        return ""
    return text


def _write_atomic(out: Path, write: Callable[[Path], None]) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp-{uuid.uuid4().hex[:8]}")
    try:
        write(tmp)
        tmp.replace(out)
    finally:
        tmp.unlink(missing_ok=True)
