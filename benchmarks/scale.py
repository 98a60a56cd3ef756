"""``augment`` at the size users have, on each executor, against the I/O + compute limit
measured in the same run, for datasets whose episodes share models and for datasets whose
episodes each have their own.

Inputs are laid out as lerobot lays out real datasets: copies of a collected dataset
aggregated by lerobot's own ``aggregate_datasets`` (data files of up to ~100 MB; ten copies
at a time, so that no growing file is rewritten a thousand times), extras copied.

- ``shared``: the copies keep their episodes' models (16 distinct models, as robosuite /
  robomimic / LIBERO episodes share one per task): the model cache compiles each once per
  worker;
- ``distinct``: one geom size perturbed per episode copy (as RoboCasa's kitchens differ), so
  that no cache can hide the compile cost.

Each row is ``augment`` in a fresh driver process: seconds, frames/s, scaling over the same
variant's local-1, peak driver RSS, and the ratio of the limit to the run's time. The limit
is serial: a bare pyarrow read + write of the data files, plus reading every episode's extras,
compiling each distinct model once (``load_model``, uncached) and a bare ``mj_kinematics``
over its states. Worker start-up (a fresh interpreter importing what a shard worker imports)
is printed against importing lerobot's stats module, which workers imported before.

    python benchmarks/scale.py [--frames 100000] [--variants shared,distinct]
        [--runs local-1,local-2,ray-2] [--source DIR] [--compare-with CHECKOUT] [--repeat N]

``--compare-with /path/to/other/checkout`` adds rows (``--compare-runs``, default local-1)
run by that checkout's code on the same input, in the same run. ``--repeat N`` runs every row
N times, interleaved, and prints the median: on a shared 2-core machine single runs of the
same code move by ±20%.
"""

from __future__ import annotations

import argparse
import gzip
import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import mujoco  # noqa: E402
import pyarrow.parquet as pq  # noqa: E402

from demoforge.extractors.scene import read_model_xml  # noqa: E402
from demoforge.pipelines.machinery.dataset_io import data_files, open_dataset  # noqa: E402
from demoforge.pipelines.machinery.merge import copy_extras  # noqa: E402

DRIVER = """
import json, resource, sys, time
from pathlib import Path
from demoforge.pipelines.augment import AugmentConfig, augment
from demoforge.pipelines.machinery.shards import ExecutorConfig
kind, workers, src, out = sys.argv[1], int(sys.argv[2]), Path(sys.argv[3]), Path(sys.argv[4])
start = time.perf_counter()
report = augment(AugmentConfig(source=src, out=out, executor=ExecutorConfig(kind=kind, workers=workers)))
seconds = time.perf_counter() - start
# VmHWM, not ru_maxrss: on Linux ru_maxrss survives exec, so a child would report the peak
# of the benchmark process that started it
hwm = [l for l in open("/proc/self/status") if l.startswith("VmHWM")]
peak = int(hwm[0].split()[1]) / 1024 if hwm else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
cpu = sum(getattr(resource.getrusage(who), f) for who in (resource.RUSAGE_SELF,
          resource.RUSAGE_CHILDREN) for f in ("ru_utime", "ru_stime"))
print(json.dumps({"seconds": seconds, "episodes": report.episodes, "peak_rss_mb": peak,
                  "cpu_s": cpu}))
"""

WORKER_START = """
import sys, time
start = time.perf_counter()
{imports}
print(time.perf_counter() - start, int("torch" in sys.modules), int("lerobot" in sys.modules))
"""
WORKER_IMPORTS = (
    "import demoforge.pipelines.augment, demoforge.pipelines.machinery.shards\n"
    "import demoforge.pipelines.sources.handles\n"
    "from demoforge.pipelines.machinery.lerobot_stats import compute_stats; compute_stats()\n"
    "import pyarrow; pyarrow.array([0])  # pyarrow's first conversion imports pandas"
)
FORMER_WORKER_IMPORTS = (
    "import demoforge.pipelines.augment, demoforge.pipelines.sources.handles\n"
    + ("import lerobot.datasets.compute_stats, lerobot.datasets.io_utils")
)


def collect_source(tmp: Path, episodes: int) -> Path:
    from demoforge.evaluators.sim_env import DoorEnvConfig
    from demoforge.pipelines.collect import CollectConfig, collect
    from demoforge.pipelines.machinery.shards import ExecutorConfig

    src = tmp / "src"
    env = DoorEnvConfig(cameras=())
    collect(CollectConfig(out=src, episodes=episodes, env=env, executor=ExecutorConfig(workers=2)))
    return src


def aggregate_copies(src: Path, out: Path, copies: int, work: Path) -> None:
    """``copies`` copies of ``src`` (data and meta, no extras) as one dataset at ``out`` by
    lerobot's ``aggregate_datasets``: ten copies of ``src``, ten of those, and so on, then the
    powers of ten that ``copies`` is made of (101 = 100 + 1), largest first. lerobot loads
    each input's metadata (seconds each), so this takes a few dozen loads, not ``copies``."""
    from lerobot.datasets.aggregate import aggregate_datasets

    def aggregate(roots: list[Path], target: Path) -> Path:
        ids = [f"local/{r.name}" for r in roots]
        aggregate_datasets(ids, f"local/{target.name}", roots=roots, aggr_root=target)
        return target

    digits = [int(d) for d in reversed(str(copies))]  # ones, tens, hundreds, ...
    powers = [src]
    for k in range(1, len(digits)):
        powers.append(aggregate([powers[-1]] * 10, work / f"copies-{10**k}"))
    parts = [powers[k] for k in reversed(range(len(digits))) for _ in range(digits[k])]
    aggregate(parts, out)


def perturbed_model(xml: str, delta: float) -> str:
    """``xml`` with the first size of its first sized geom grown by ``delta`` (metres)."""
    at = xml.index('size="', xml.index("<geom ")) + len('size="')
    end = xml.index('"', at)
    values = xml[at:end].split()
    values[0] = repr(float(values[0]) + delta)
    return xml[:at] + " ".join(values) + xml[end:]


def build_inputs(src: Path, tmp: Path, frames: int, variants: list[str]) -> dict[str, Path]:
    """The ``shared`` and/or ``distinct`` input datasets of about ``frames`` frames."""
    view = open_dataset(src)
    copies = max(1, -(-frames // view.info["total_frames"]))
    base = tmp / "aggregated"
    aggregate_copies(src, base, copies, tmp)
    for leftover in tmp.glob("copies-*"):
        shutil.rmtree(leftover)
    episodes = [e.index for e in view.episodes] * copies
    inputs = {}
    for variant in variants:
        inputs[variant] = tmp / variant
        shutil.copytree(base, inputs[variant])
        copy_extras(view, inputs[variant], episodes)
        if variant == "distinct":
            for path in sorted((inputs[variant] / "extras").glob("episode_*/model.xml.gz")):
                episode = int(path.parent.name.split("_")[1])
                xml = perturbed_model(read_model_xml(path), 1e-6 * (episode + 1))
                path.write_bytes(gzip.compress(xml.encode(), compresslevel=1))
    shutil.rmtree(base)
    return inputs


def io_limit_seconds(root: Path, tmp: Path) -> float:
    """Bare pyarrow read + write of every data file."""
    start = time.perf_counter()
    for i, path in enumerate(data_files(root)):
        pq.write_table(pq.read_table(path), tmp / f"io-{i}.parquet")
        (tmp / f"io-{i}.parquet").unlink()
    return time.perf_counter() - start


def replay_limit_seconds(root: Path) -> float:
    """Reading every episode's extras, compiling each distinct model once (uncached
    ``load_model``, one ``MjData`` each) and a bare ``mj_kinematics`` pass over every saved
    state."""
    from demoforge.extractors.scene import load_model

    view = open_dataset(root)
    models: dict[bytes, tuple[mujoco.MjModel, mujoco.MjData]] = {}
    start = time.perf_counter()
    for ep in view.episodes:
        extras = view.extras(ep.index)
        digest = hashlib.blake2b(read_model_xml(extras.model_path).encode()).digest()
        if digest not in models:
            model = load_model(extras.model_path, cache=None)
            models[digest] = model, mujoco.MjData(model)
        model, data = models[digest]
        for row in extras.states:
            data.qpos[:] = row[1 : 1 + model.nq]
            mujoco.mj_kinematics(model, data)
    return time.perf_counter() - start


def run_driver(kind: str, workers: int, src: Path, out: Path, checkout: Path = ROOT) -> dict:
    env = {**os.environ, "PYTHONPATH": str(checkout), "TQDM_DISABLE": "1"}
    result = subprocess.run(
        [sys.executable, "-c", DRIVER, kind, str(workers), str(src), str(out)],
        capture_output=True,
        text=True,
        env=env,
        cwd=checkout,
    )
    if result.returncode != 0:
        raise SystemExit(f"augment {kind} x{workers} failed:\n{result.stderr[-3000:]}")
    shutil.rmtree(out, ignore_errors=True)
    return json.loads(result.stdout.strip().splitlines()[-1])


def worker_start_seconds(imports: str, repeats: int = 3) -> tuple[float, bool, bool]:
    """Best of ``repeats`` fresh interpreters importing ``imports``: seconds, and whether
    torch and lerobot were imported."""
    runs = []
    for _ in range(repeats):
        result = subprocess.run(
            [sys.executable, "-c", WORKER_START.format(imports=imports)],
            capture_output=True,
            text=True,
            env={**os.environ, "PYTHONPATH": str(ROOT)},
            cwd=ROOT,
            check=True,
        )
        seconds, torch, lerobot = result.stdout.split()
        runs.append((float(seconds), torch == "1", lerobot == "1"))
    return min(runs)


def print_worker_start() -> None:
    now, torch, lerobot = worker_start_seconds(WORKER_IMPORTS)
    before, *_ = worker_start_seconds(FORMER_WORKER_IMPORTS)
    print(
        f"worker start-up (fresh interpreter, imports of an augment shard worker): {now:.2f} s "
        f"(torch imported: {torch}, lerobot imported: {lerobot}); with lerobot's stats and io "
        f"modules, as workers imported them before: {before:.2f} s ({before / now:.1f}x)"
    )


def print_limit(name: str, root: Path, tmp: Path) -> float:
    info = open_dataset(root).info
    io_s, replay_s = io_limit_seconds(root, tmp), replay_limit_seconds(root)
    limit_s = io_s + replay_s
    print(
        f"\n[{name}] {info['total_frames']} frames, {info['total_episodes']} episodes, "
        f"{len(data_files(root))} data file(s); limit (serial): pyarrow read+write {io_s:.1f} s"
        f" + extras, compile, mj_kinematics {replay_s:.1f} s = {limit_s:.1f} s"
    )
    return limit_s


def print_row(label: str, frames: int, rs: list[dict], base_fps: float, limit_s: float) -> None:
    """One row: the median of ``rs`` (repeats of one run; the upper one of an even count),
    with every repeat's seconds."""
    r = sorted(rs, key=lambda x: x["seconds"])[len(rs) // 2]
    fps = frames / r["seconds"]
    repeats = f"  runs {', '.join(f'{x["seconds"]:.1f}' for x in rs)} s" if len(rs) > 1 else ""
    print(
        f"  {label:16s} {r['seconds']:7.1f} s {fps:8.0f} frames/s  scaling {fps / base_fps:4.2f}x  "
        f"peak driver RSS {r['peak_rss_mb']:6.0f} MB  limit/time {limit_s / r['seconds']:4.2f}x  "
        f"CPU {r['cpu_s']:6.1f} s (driver + local workers; Ray's are not its children){repeats}"
    )


def bench_variant(
    name: str,
    root: Path,
    tmp: Path,
    runs: list[str],
    compare: Path | None,
    compare_runs: list[str],
    repeat: int = 1,
) -> None:
    """Every run (and compare run) ``repeat`` times, interleaved round by round, so that a
    drift in the machine's load falls on all of them alike; rows give the median."""
    limit_s = print_limit(name, root, tmp)
    frames = open_dataset(root).info["total_frames"]
    plan = [(run, run, ROOT) for run in runs]
    plan += [(f"{run} {compare.name}", run, compare) for run in compare_runs if compare]
    results: dict[str, list[dict]] = {label: [] for label, _, _ in plan}
    for _ in range(repeat):
        for label, run, checkout in plan:
            kind, workers = run.rsplit("-", 1)
            out = tmp / f"out-{name}-{len(results[label])}"
            results[label].append(run_driver(kind, int(workers), root, out, checkout))
    base_fps = None
    for label, rs in results.items():
        base_fps = base_fps or frames / sorted(r["seconds"] for r in rs)[len(rs) // 2]
        print_row(label, frames, rs, base_fps, limit_s)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--frames", type=int, default=100_000)
    parser.add_argument("--source-episodes", type=int, default=16)
    parser.add_argument("--source", type=Path, help="a collected dataset to copy (else collect)")
    parser.add_argument("--variants", default="shared,distinct")
    parser.add_argument("--runs", default="local-1,local-2,ray-2")
    parser.add_argument("--compare-with", type=Path, help="another checkout: rows by its code")
    parser.add_argument("--compare-runs", default="local-1", help="the runs of --compare-with")
    parser.add_argument("--repeat", type=int, default=1, help="runs of each row (median shown)")
    args = parser.parse_args()
    print(f"cores: {os.cpu_count()}; load average at start: {os.getloadavg()}")
    print_worker_start()
    runs_dir = ROOT / "runs" if (ROOT / "runs").is_dir() else None
    with tempfile.TemporaryDirectory(dir=runs_dir, prefix="scale-") as t:
        tmp = Path(t)
        src = args.source or collect_source(tmp, args.source_episodes)
        start = time.perf_counter()
        inputs = build_inputs(src, tmp, args.frames, args.variants.split(","))
        print(f"inputs built in {time.perf_counter() - start:.0f} s")
        for name, root in inputs.items():
            compare_runs = args.compare_runs.split(",")
            bench_variant(
                name, root, tmp, args.runs.split(","), args.compare_with, compare_runs, args.repeat
            )
    print(f"load average at end: {os.getloadavg()}")


if __name__ == "__main__":
    main()
