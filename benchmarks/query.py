"""A per-episode aggregation over a dataset of ``--frames`` frames (10M for issue 19), laid out
as lerobot lays out real datasets: copies of a collected dataset aggregated by lerobot's own
``aggregate_datasets`` (data files of up to ~100 MB, one row group per episode, meta/episodes
with per-episode stats, info.json, stats.json). ``demoforge query`` (the CLI, in a fresh
process) against pandas reading the same parquet files (only the columns it needs) in a
process capped at ``--pandas-cap`` of address space (RLIMIT_AS), in the same run. Each
process reports its wall time and its peak RSS (VmHWM, read in the process itself).

The aggregation: per episode, the frame count, the mean eef height and the first frame at
which the door is 90% open.

    python benchmarks/query.py --source DATASET [--frames 10000000] [--dataset DIR]
        [--max-memory 1G] [--pandas-cap 6G] [--write-result]

``--source`` is any v3.0 dataset with ``observation.state`` (eef z third) and a door openness
(``observation.door_openness``, or named ``door_openness`` in ``observation.environment_state``),
e.g. an ``augment`` output. ``--dataset DIR`` keeps the aggregated input there (built when
absent, reused when present); without it the input is built in a temporary folder under
``runs/`` and deleted.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import pyarrow.parquet as pq  # noqa: E402

from benchmarks.results import write_result  # noqa: E402
from demoforge.pipelines.machinery.dataset_io import data_files, open_dataset  # noqa: E402
from demoforge.pipelines.machinery.memory import format_bytes, parse_memory  # noqa: E402

SQL = (
    'SELECT episode_index, count(*) AS frames, avg("observation.state"[3]) AS mean_z, '
    "min(CASE WHEN {openness} >= 0.9 THEN frame_index END) AS first_open "
    "FROM frames GROUP BY episode_index ORDER BY episode_index"
)

# Runs in a fresh interpreter: argv = report path, address-space cap in bytes (0: none),
# then the body's own arguments; the body is one of the two below.
CHILD = r"""
import json, resource, sys, time, traceback
report, cap, argv = sys.argv[1], int(sys.argv[2]), sys.argv[3:]
if cap:
    resource.setrlimit(resource.RLIMIT_AS, (cap, cap))
start, status = time.perf_counter(), "ok"
try:
{body}
except MemoryError:
    status = "MemoryError"
except SystemExit as exc:
    status = "ok" if not exc.code else f"exit {{exc.code}}"
except Exception as exc:
    status = f"{{type(exc).__name__}}: {{str(exc)[:200]}}"
    traceback.print_exc()
seconds = time.perf_counter() - start
hwm = [l for l in open("/proc/self/status") if l.startswith("VmHWM")]
usage = resource.getrusage(resource.RUSAGE_SELF)
with open(report, "w") as f:
    json.dump({{"seconds": seconds, "peak_rss_mb": int(hwm[0].split()[1]) / 1024,
               "cpu_s": usage.ru_utime + usage.ru_stime, "status": status}}, f)
"""
CLI_BODY = """
    from demoforge.pipelines.cli import app
    app(argv, standalone_mode=False)
"""
PANDAS_BODY = """
    import numpy as np, pandas as pd
    root, out, openness, index = argv[0], argv[1], argv[2], int(argv[3])
    from pathlib import Path
    files = sorted(Path(root).glob("data/*/*.parquet"))
    columns = ["episode_index", "frame_index", "observation.state", openness]
    df = pd.concat([pd.read_parquet(p, columns=columns) for p in files], ignore_index=True)
    df["z"] = np.stack(df["observation.state"].to_numpy())[:, 2].astype(np.float64)
    door = df[openness]
    if index >= 0:
        door = pd.Series(np.stack(door.to_numpy())[:, index], index=df.index)
    opened = df[door >= 0.9].groupby("episode_index")["frame_index"].min()
    result = df.groupby("episode_index").agg(frames=("frame_index", "size"), mean_z=("z", "mean"))
    result["first_open"] = opened
    result.reset_index().to_parquet(out)
"""


class BenchmarkError(RuntimeError):
    """An input without the columns the aggregation needs, or a DuckDB run that failed."""


@dataclass(frozen=True)
class Measured:
    """One process's run: wall seconds (imports included, interpreter start-up not), peak RSS
    in MB, CPU seconds (user + system, all threads), and ``ok`` or the error that ended it
    (``MemoryError`` when the address-space cap was hit)."""

    seconds: float
    peak_rss_mb: float
    cpu_s: float
    status: str


def openness_column(root: Path) -> tuple[str, str, int]:
    """The door openness as (SQL expression for the frames view, parquet column, element index
    in that column or -1 for a scalar column)."""
    features = open_dataset(root).info["features"]
    if "observation.door_openness" in features:
        return '"observation.door_openness"', "observation.door_openness", -1
    names = features.get("observation.environment_state", {}).get("names") or []
    if "door_openness" in names:
        i = names.index("door_openness")
        return f'"observation.environment_state"[{i + 1}]', "observation.environment_state", i
    raise BenchmarkError(f"{root}: no door openness feature to aggregate")


def build_dataset(source: Path, out: Path, frames: int, work: Path) -> None:
    """``out``: copies of ``source`` totalling at least ``frames`` frames, aggregated by
    lerobot's ``aggregate_datasets`` (``benchmarks/scale.aggregate_copies``). A source with
    several data files is first aggregated alone into one (as lerobot would pack it), so
    that the copies append whole files rather than rewrite a growing one per episode file."""
    from lerobot.datasets.aggregate import aggregate_datasets

    from benchmarks.scale import aggregate_copies

    if len(data_files(source)) > 1:
        packed = work / "source-packed"
        aggregate_datasets(["local/source"], "local/packed", roots=[source], aggr_root=packed)
        source = packed
    copies = max(1, -(-frames // open_dataset(source).info["total_frames"]))
    aggregate_copies(source, out, copies, work)


def run_child(body: str, args: list[str], cap: int, timeout: float) -> Measured:
    """``body`` in a fresh interpreter (cwd: the repository, ``PYTHONPATH`` this checkout),
    under an address-space cap of ``cap`` bytes (0: none)."""
    nan = float("nan")
    with tempfile.TemporaryDirectory() as tmp:
        report = Path(tmp) / "report.json"
        env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
        code = CHILD.format(body=body)
        cmd = [sys.executable, "-c", code, str(report), str(cap), *args]
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=timeout)
        except subprocess.TimeoutExpired:
            return Measured(timeout, nan, nan, f"timed out after {timeout:.0f} s")
        if not report.exists():
            return Measured(nan, nan, nan, f"killed (rc {proc.returncode})")
        result = json.loads(report.read_text())
        if result["status"] != "ok":
            sys.stderr.write(proc.stderr[-2000:])
        return Measured(**result)


def describe_input(root: Path) -> list[str]:
    """Frames, episodes, data files with their sizes and row groups."""
    info = open_dataset(root).info
    files = data_files(root)
    sizes = [p.stat().st_size for p in files]
    groups = sum(pq.ParquetFile(p).metadata.num_row_groups for p in files)
    return [
        f"{info['total_frames']:,} frames, {info['total_episodes']:,} episodes; "
        f"{len(files)} data files, {format_bytes(sum(sizes))} in all (largest "
        f"{format_bytes(max(sizes))}), {groups:,} row groups (one per episode, as lerobot "
        f"writes them); meta/episodes {format_bytes(_tree_bytes(root / 'meta' / 'episodes'))}",
    ]


def _tree_bytes(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())


def check_same(duck: Path, ref: Path) -> str:
    """Whether the two result files agree (counts and first frames exactly, means to 1e-6)."""
    import numpy as np

    a, b = pq.read_table(duck).to_pandas(), pq.read_table(ref).to_pandas()
    same = (
        len(a) == len(b)
        and (a["frames"].to_numpy() == b["frames"].to_numpy()).all()
        and np.allclose(a["mean_z"], b["mean_z"], atol=1e-6)
        and a["first_open"].fillna(-1).astype(int).eq(b["first_open"].fillna(-1).astype(int)).all()
    )
    return "results equal" if same else "RESULTS DIFFER"


def measure(root: Path, tmp: Path, max_memory: str, pandas_cap: int) -> list[str]:
    """The two runs on ``root`` and the lines of the result table."""
    expr, column, index = openness_column(root)
    sql = SQL.format(openness=expr)
    duck_out, pandas_out = tmp / "duckdb.parquet", tmp / "pandas.parquet"
    cli = ["query", str(root), "-q", sql, "--format", "parquet", "--out", str(duck_out)]
    load = [f"load average before DuckDB: {_load()}"]
    duck = run_child(CLI_BODY, [*cli, "--max-memory", max_memory], 0, 600)
    if duck.status != "ok":
        raise BenchmarkError(f"demoforge query failed: {duck.status}")
    load.append(f"before pandas: {_load()}")
    args = [str(root), str(pandas_out), column, str(index)]
    pandas = run_child(PANDAS_BODY, args, pandas_cap, 1200)
    load.append(f"after: {_load()}")
    cap = format_bytes(pandas_cap)
    pandas_result = (
        check_same(duck_out, pandas_out)
        if pandas.status == "ok"
        else f"could not within {cap} ({pandas.status})"
    )
    frames = pq.read_table(duck_out, columns=["frames"])["frames"].to_numpy().sum()
    return [
        f"SQL: `{sql}`",
        "",
        "| engine | s | CPU s | peak RSS | result |",
        "|---|---|---|---|---|",
        f"| `demoforge query --max-memory {max_memory}` (the CLI process) | {duck.seconds:.1f} | "
        f"{duck.cpu_s:.1f} | {duck.peak_rss_mb:,.0f} MB | {frames:,} frames counted |",
        f"| pandas (read_parquet of 4 columns + groupby), address space capped at {cap} | "
        f"{pandas.seconds:.1f} | {pandas.cpu_s:.1f} | {pandas.peak_rss_mb:,.0f} MB | "
        f"{pandas_result} |",
        "",
        "; ".join(load),
    ]


def _load() -> str:
    return ", ".join(f"{x:.2f}" for x in os.getloadavg())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--source", type=Path, required=True, help="a v3.0 dataset to copy")
    parser.add_argument("--frames", type=int, default=10_000_000)
    parser.add_argument("--dataset", type=Path, help="build the input here, or reuse it")
    parser.add_argument("--max-memory", default="1G", help="demoforge query --max-memory")
    parser.add_argument("--pandas-cap", default="6G", help="pandas' address-space cap")
    parser.add_argument("--write-result", action="store_true", help="docs/results/query.md")
    args = parser.parse_args()
    runs = ROOT / "runs" if (ROOT / "runs").is_dir() else None
    with tempfile.TemporaryDirectory(dir=runs, prefix="query-") as t:
        tmp = Path(t)
        root = args.dataset or tmp / "dataset"
        if not (root / "meta" / "info.json").exists():
            start = time.perf_counter()
            build_dataset(args.source, root, args.frames, tmp)
            print(f"input built in {time.perf_counter() - start:.0f} s by lerobot's aggregate")
        lines = describe_input(root) + [""]
        lines += measure(root, tmp, args.max_memory, parse_memory(args.pandas_cap))
    print("\n".join(lines))
    if args.write_result:
        print(f"written to {write_result('query', lines)}")


if __name__ == "__main__":
    main()
