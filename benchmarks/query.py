"""An aggregation over a synthetic >= 1M-frame dataset in the v3.0 layout: DuckDB (through
``demoforge query``'s views) against pandas after reading the same parquet files, in the same
run. The aggregation: per episode, the frame count, the mean eef height and the first frame
at which the door is 90% open.

    python benchmarks/query.py [--frames 1000000]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
import pyarrow as pa  # noqa: E402
import pyarrow.parquet as pq  # noqa: E402

from pipelines.query import query  # noqa: E402

EPISODE_LENGTH = 250
SQL = (
    'SELECT episode_index, count(*) AS frames, avg("observation.state"[3]) AS mean_z, '
    'min(CASE WHEN "observation.door_openness" >= 0.9 THEN frame_index END) AS first_open '
    "FROM frames GROUP BY episode_index ORDER BY episode_index"
)


def make_dataset(root: Path, frames: int, files: int = 8) -> None:
    """Data parquet files and a minimal meta/ in lerobot's v3.0 layout."""
    rng = np.random.default_rng(0)
    episodes = frames // EPISODE_LENGTH
    per_file = int(np.ceil(episodes / files))
    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    index = 0
    for f in range(files):
        eps = np.arange(f * per_file, min((f + 1) * per_file, episodes))
        if len(eps) == 0:
            break
        n = len(eps) * EPISODE_LENGTH
        frame = np.tile(np.arange(EPISODE_LENGTH), len(eps))
        state = rng.normal(size=(n, 16)).astype(np.float32)
        table = pa.table(
            {
                "observation.state": pa.FixedSizeListArray.from_arrays(state.reshape(-1), 16),
                "observation.door_openness": (frame / EPISODE_LENGTH).astype(np.float32),
                "timestamp": (frame / 20).astype(np.float32),
                "frame_index": frame,
                "episode_index": np.repeat(eps, EPISODE_LENGTH),
                "index": np.arange(index, index + n),
                "task_index": np.zeros(n, dtype=np.int64),
            }
        )
        index += n
        path = root / "data" / "chunk-000" / f"file-{f:03d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, path)
    pq.write_table(
        pa.table(
            {
                "episode_index": np.arange(episodes),
                "length": np.full(episodes, EPISODE_LENGTH),
                "tasks": [["open the door"]] * episodes,
            }
        ),
        root / "meta" / "episodes" / "chunk-000" / "file-000.parquet",
    )
    pq.write_table(
        pa.table({"task_index": [0], "task": ["open the door"]}), root / "meta" / "tasks.parquet"
    )
    info = {
        "codebase_version": "v3.0",
        "fps": 20,
        "total_episodes": episodes,
        "total_frames": index,
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": None,
        "features": {
            "observation.state": {
                "dtype": "float32",
                "shape": [16],
                "names": [f"s{i}" for i in range(16)],
            },
            "observation.door_openness": {
                "dtype": "float32",
                "shape": [1],
                "names": ["door_openness"],
            },
        },
    }
    (root / "meta" / "info.json").write_text(json.dumps(info))


def pandas_aggregation(root: Path) -> pd.DataFrame:
    df = pd.concat(pd.read_parquet(p) for p in sorted((root / "data").glob("*/*.parquet")))
    df["z"] = np.stack(df["observation.state"].to_numpy())[:, 2].astype(np.float64)
    opened = (
        df[df["observation.door_openness"] >= 0.9].groupby("episode_index")["frame_index"].min()
    )
    out = df.groupby("episode_index").agg(frames=("frame_index", "size"), mean_z=("z", "mean"))
    out["first_open"] = opened
    return out.reset_index()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--frames", type=int, default=1_000_000)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "synthetic"
        make_dataset(root, args.frames)
        start = time.perf_counter()
        duck = query([root], SQL).to_pandas()
        duck_s = time.perf_counter() - start
        start = time.perf_counter()
        ref = pandas_aggregation(root)
        pandas_s = time.perf_counter() - start
    np.testing.assert_allclose(duck["mean_z"], ref["mean_z"], atol=1e-6)
    assert (duck["frames"].to_numpy() == ref["frames"].to_numpy()).all()
    assert (duck["first_open"].to_numpy() == ref["first_open"].to_numpy()).all()
    print(f"frames: {args.frames}, episodes: {len(duck)}")
    print(f"duckdb  {duck_s:7.3f} s")
    print(f"pandas  {pandas_s:7.3f} s (read parquet + groupby)")
    print(f"ratio   {pandas_s / duck_s:7.2f}x faster with DuckDB")


if __name__ == "__main__":
    main()
