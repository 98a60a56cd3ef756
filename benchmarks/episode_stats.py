"""Per-episode stats as augment's shard workers compute them: lerobot's own
``compute_episode_stats`` against the light copy with ``ExactQuantileStats`` and against
``compute_episodes_stats`` (every episode of a shard at once, what workers call;
``pipelines.machinery.lerobot_stats``), on the same episodes in the same run. The results must
be identical; the ratios are the speed-ups.

    python benchmarks/episode_stats.py [--episodes 500] [--frames 62]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.results import write_result  # noqa: E402
from demoforge.pipelines.machinery.lerobot_stats import (  # noqa: E402
    compute_episodes_stats,
    light_compute_stats,
)

# the columns augment recomputes per episode of the demo's handle features
COLUMNS = {
    "observation.handle_pos": 3,
    "observation.handle_to_eef": 3,
    "observation.door_openness": 1,
    "observation.handle_x_axis": 3,
    "observation.hinge_direction": 3,
    "episode_index": 1,
    "index": 1,
}


def episodes(count: int, frames: int) -> list[tuple[dict, dict]]:
    rng = np.random.default_rng(0)
    out = []
    for e in range(count):
        data = {k: rng.normal(size=(frames, d)).astype(np.float32) for k, d in COLUMNS.items()}
        data["episode_index"] = np.full(frames, e, dtype=np.int64)
        data["index"] = np.arange(e * frames, (e + 1) * frames, dtype=np.int64)
        features = {
            k: {"dtype": "int64" if v.dtype == np.int64 else "float32"} for k, v in data.items()
        }
        out.append((data, features))
    return out


def timed(module, inputs: list[tuple[dict, dict]]) -> tuple[float, list[dict]]:
    start = time.perf_counter()
    stats = [module.compute_episode_stats(d, f) for d, f in inputs]
    return time.perf_counter() - start, stats


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--episodes", type=int, default=500)
    parser.add_argument("--frames", type=int, default=62)
    args = parser.parse_args()
    from lerobot.datasets import compute_stats as lerobot_stats

    inputs = episodes(args.episodes, args.frames)
    base_s, theirs = timed(lerobot_stats, inputs)
    ours_s, ours = timed(light_compute_stats(), inputs)
    laid = {k: np.concatenate([d[k] for d, _ in inputs]) for k in COLUMNS}
    start = time.perf_counter()
    at_once = compute_episodes_stats(laid, [args.frames] * args.episodes, inputs[0][1])
    once_s = time.perf_counter() - start
    rows = [
        {k: {s: v[e] for s, v in vs.items()} for k, vs in at_once.items()}
        for e in range(len(theirs))
    ]
    for results in (ours, rows):
        for a, b in zip(results, theirs, strict=True):
            for key in b:
                for stat in b[key]:
                    np.testing.assert_array_equal(a[key][stat], b[key][stat])
    per = 1e3 / args.episodes
    lines = [
        f"{args.episodes} episodes x {args.frames} frames, {len(COLUMNS)} columns",
        f"lerobot compute_episode_stats: {base_s:.2f} s ({base_s * per:.2f} ms/episode)",
        f"ExactQuantileStats copy:       {ours_s:.2f} s ({ours_s * per:.2f} ms/episode), "
        f"{base_s / ours_s:.2f}x",
        f"compute_episodes_stats:        {once_s:.2f} s ({once_s * per:.2f} ms/episode), "
        f"{base_s / once_s:.2f}x",
        "every stat identical",
    ]
    print("\n".join(lines))
    write_result("episode_stats", lines)


if __name__ == "__main__":
    main()
