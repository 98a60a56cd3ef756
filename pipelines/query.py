"""SQL over datasets and evaluation runs with DuckDB, reading the files in place.

Views, each with a ``dataset`` column naming the folder it came from:

- ``frames``: one row per frame (v3.0 ``data/*/*.parquet`` or v2.1 per-episode parquet);
  vector features are DuckDB lists (``"observation.state"[1]``, 1-based) and every named
  element is also a scalar column ``"<feature>.<name>"`` (``"action.gripper"``);
- ``episodes``: one row per episode (``episode_index``, ``length``, ``tasks``), joined with
  ``extras/episode_*/ep_meta.json`` when present (``success``, ``seed``, door openness...);
- ``tasks``: ``task_index``, ``task``;
- ``evals``: one row per evaluated episode of ``eval`` run folders (``episodes.parquet``);
- ``clips``, ``tracks``, ``track_metrics``: ``demoforge track`` output folders
  (``clips.parquet``, ``tracks/*.parquet``, ``metrics.parquet``), with a ``run`` column.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import duckdb
import pyarrow as pa

from pipelines.dataset_io import DatasetView


class QueryError(ValueError):
    """A path that is neither a dataset nor an eval run, or SQL that DuckDB rejects."""


@dataclass(frozen=True)
class Source:
    kind: str  # "dataset" | "eval" | "track"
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


def _sql_str(value: str | Path) -> str:
    return "'" + str(value).replace("'", "''") + "'"


def _named_columns(info: dict) -> list[str]:
    """``"feature"[i] AS "feature.name"`` for every named element of list-valued features."""
    out = []
    for key, spec in info["features"].items():
        names = spec.get("names")
        if spec["dtype"] in ("video", "image", "string") or not isinstance(names, list):
            continue
        if len(spec["shape"]) != 1 or spec["shape"][0] <= 1:
            continue
        for i, name in enumerate(names):
            out.append(f'"{key}"[{i + 1}] AS "{key}.{name}"')
    return out


def _frames_sql(view: DatasetView) -> str:
    files = _sql_str(view.root / "data" / "*" / "*.parquet")
    extra = ", ".join(_named_columns(view.info))
    return f"SELECT {_sql_str(view.root.name)} AS dataset, *{', ' + extra if extra else ''} FROM read_parquet({files})"


def _episodes_sql(view: DatasetView) -> str:
    name = _sql_str(view.root.name)
    if view.version.startswith("v3"):
        files = _sql_str(view.root / "meta" / "episodes" / "*" / "*.parquet")
        base = f"SELECT episode_index, length, tasks FROM read_parquet({files})"
    else:
        base = f"SELECT episode_index, length, tasks FROM read_json_auto({_sql_str(view.root / 'meta' / 'episodes.jsonl')})"
    metas = sorted(view.extras_dir.glob("episode_*/ep_meta.json"))
    if not metas:
        return f"SELECT {name} AS dataset, * FROM ({base})"
    meta = _sql_str(view.extras_dir / "episode_*" / "ep_meta.json")
    return (
        f"SELECT {name} AS dataset, e.*, m.* EXCLUDE (episode_index) FROM ({base}) e "
        f"LEFT JOIN read_json_auto({meta}, union_by_name = true) m USING (episode_index)"
    )


def _tasks_sql(view: DatasetView) -> str:
    name = _sql_str(view.root.name)
    rows = [(int(i), t) for i, t in view.tasks.items()]
    values = ", ".join(f"({i}, {_sql_str(t)})" for i, t in rows) or "(NULL, NULL)"
    return f"SELECT {name} AS dataset, * FROM (VALUES {values}) AS t(task_index, task)"


def _evals_sql(path: Path) -> str:
    summary = (
        json.loads((path / "summary.json").read_text()) if (path / "summary.json").exists() else {}
    )
    policy = _sql_str(summary.get("policy", ""))
    return f"SELECT {_sql_str(path.name)} AS run, {policy} AS policy, * FROM read_parquet({_sql_str(path / 'episodes.parquet')})"


def _track_sql(path: Path) -> dict[str, str]:
    """The ``clips``, ``tracks`` and ``track_metrics`` selects of a track output folder."""
    run = _sql_str(path.name)
    files = {
        "clips": path / "clips.parquet",
        "tracks": path / "tracks" / "*.parquet",
        "track_metrics": path / "metrics.parquet",
    }
    return {
        name: f"SELECT {run} AS run, * FROM read_parquet({_sql_str(file)})"
        for name, file in files.items()
        if name == "tracks" or file.exists()
    }


def connect(paths: list[Path | str]) -> duckdb.DuckDBPyConnection:
    """An in-memory DuckDB connection with the views above over ``paths``."""
    sources = [classify(Path(p)) for p in paths]
    if not sources:
        raise QueryError("no dataset or eval run given")
    con = duckdb.connect()
    parts: dict[str, list[str]] = {"frames": [], "episodes": [], "tasks": [], "evals": []}
    parts |= {"clips": [], "tracks": [], "track_metrics": []}
    for source in sources:
        if source.kind == "dataset":
            view = DatasetView(source.path)
            parts["frames"].append(_frames_sql(view))
            parts["episodes"].append(_episodes_sql(view))
            parts["tasks"].append(_tasks_sql(view))
        elif source.kind == "track":
            for name, select in _track_sql(source.path).items():
                parts[name].append(select)
        else:
            parts["evals"].append(_evals_sql(source.path))
    for name, selects in parts.items():
        if selects:
            con.execute(
                f"CREATE VIEW {name} AS " + " UNION ALL BY NAME ".join(f"({s})" for s in selects)
            )
    return con


def query(paths: list[Path | str], sql: str) -> pa.Table:
    """Run ``sql`` over the views of ``paths``; DuckDB's errors come back as ``QueryError``."""
    con = connect(paths)
    try:
        return con.sql(sql).to_arrow_table()
    except duckdb.Error as exc:
        raise QueryError(f"SQL error: {exc}") from exc
    finally:
        con.close()


def format_table(table: pa.Table, fmt: str, out: Path | None = None) -> str:
    """Render ``table`` as ``table`` (aligned text), ``csv`` or ``json`` text, or write it to
    ``out`` (parquet, or any format); returns the text to print ('' when written)."""
    import io

    import pyarrow.csv as pacsv
    import pyarrow.parquet as pq

    if fmt == "parquet":
        pq.write_table(table, out)
        return ""
    if fmt == "csv":
        buffer = io.BytesIO()
        pacsv.write_csv(table, buffer)
        text = buffer.getvalue().decode()
    elif fmt == "json":
        text = json.dumps(table.to_pylist(), indent=2, default=str)
    else:
        text = table.to_pandas().to_string(index=False, max_colwidth=60)
    if out is not None:
        Path(out).write_text(text, encoding="utf-8")
        return ""
    return text
