"""``demoforge demo``: every pipeline on the embedded Door dataset, ending with a table."""

from __future__ import annotations

import shutil
import time
from dataclasses import dataclass
from pathlib import Path

from rich.table import Table

from evaluators.sim_env import DoorEnvConfig
from pipelines.augment import AugmentConfig, augment
from pipelines.collect import CollectConfig, collect
from pipelines.progress import console
from pipelines.query import query
from pipelines.view import view_dataset


@dataclass
class StageResult:
    stage: str
    path: Path
    figure: str
    seconds: float


def run_demo(
    out: Path, episodes: int = 20, workers: int = 2, overwrite: bool = True
) -> list[StageResult]:
    from pipelines.cli import augment_with_progress, collect_with_progress

    out = Path(out)
    if out.exists() and overwrite:
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    results: list[StageResult] = []

    start = time.perf_counter()
    cfg = CollectConfig(
        out=out / "door_demo", episodes=episodes, seed=0, workers=workers, env=DoorEnvConfig()
    )
    report = collect_with_progress(cfg, collect)
    results.append(
        StageResult(
            "collect",
            report.out,
            f"expert success {report.success_rate:.0%} ({report.successes}/{report.episodes}), {report.frames} frames",
            time.perf_counter() - start,
        )
    )

    start = time.perf_counter()
    augmented = augment_with_progress(
        AugmentConfig(
            source=report.out, out=out / "door_demo_handles", concat_state=True, workers=workers
        ),
        augment,
    )
    error = augmented.max_eef_error
    results.append(
        StageResult(
            "augment",
            augmented.out,
            f"+11 handle dims (state 16 -> 27), max eef replay error {error:.1e} m"
            + (f", {len(augmented.warnings)} warnings" if augmented.warnings else ""),
            time.perf_counter() - start,
        )
    )

    start = time.perf_counter()
    rrd = out / "door_demo_handles_episode0.rrd"
    rows = view_dataset(augmented.out, 0, rrd=rrd)
    results.append(
        StageResult(
            "view",
            rrd,
            f"{len(rows)} Rerun entities, {max(rows.values())} frames",
            time.perf_counter() - start,
        )
    )

    start = time.perf_counter()
    table = query(
        [augmented.out],
        "SELECT count(*) AS episodes FROM (SELECT episode_index FROM frames GROUP BY ALL "
        'HAVING max("observation.door_openness") >= 0.9)',
    )
    opened = table.column("episodes")[0].as_py()
    results.append(
        StageResult(
            "query",
            augmented.out,
            f"{opened}/{report.episodes} episodes reach 90% openness (DuckDB)",
            time.perf_counter() - start,
        )
    )
    print_summary(results)
    return results


def print_summary(results: list[StageResult]) -> None:
    table = Table(title="demoforge demo")
    for column in ("stage", "wrote", "key figure", "time"):
        table.add_column(column)
    for r in results:
        table.add_row(r.stage, str(r.path), r.figure, f"{r.seconds:.0f} s")
    console.print(table)
