"""Configs of the commands that read and show rather than make a dataset: ``card``, ``view``,
``query``, ``eval compare`` and ``demo``. Their options are declared as every other command's
are (next to its pipeline: ``pipelines.collect.CollectConfig``, ...); these share one light
module because importing DuckDB or Rerun to read a signature would slow every ``--help``."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from demoforge.errors import OptionError
from demoforge.options import input_path, option, output_path
from demoforge.pipelines.machinery.memory import MEMORY

QUERY_FORMATS = ("table", "csv", "json", "parquet")
COMPARE_FORMATS = ("table", "json")


@dataclass
class CardConfig:
    path: Path = option(help="Dataset folder.", positional=True)
    check: bool = option(False, "Only verify that README.md matches the data.")


@dataclass
class ViewConfig:
    path: Path = input_path(
        help="A dataset folder (v3.0 or v2.1) or an eval run folder.", positional=True
    )
    episode: int = option(0, "Episode to show (datasets).")
    rrd: Path | None = output_path(
        None, "Write a .rrd recording here (must not exist; never inside PATH)."
    )
    spawn: bool = option(False, "Open a local Rerun viewer.")
    serve: int | None = option(
        None, "Serve the recording over gRPC on this port (127.0.0.1 unless --host)."
    )
    web: bool = option(
        False,
        "Serve Rerun's web viewer with the recording (open the printed URL); runs until Ctrl-C.",
    )
    port: int = option(9090, "HTTP port of the --web viewer page.")
    grpc_port: int = option(9876, "gRPC port the --web page reads the recording from.")
    host: str = option(
        "127.0.0.1", "Address --serve and --web listen on; anything but 127.0.0.1 exposes the data."
    )
    ground_truth: Path | None = input_path(
        None, "Labeled dataset: overlay these true actions on the predicted ones."
    )
    clip: str | None = option(None, "Clip id to show (track outputs; default the first).")
    backend: str | None = option(None, "Tracker backend to show (track outputs).")

    def __post_init__(self) -> None:
        if sum([self.rrd is not None, self.spawn, self.serve is not None, self.web]) != 1:
            raise OptionError("choose exactly one of --rrd OUT, --spawn, --serve PORT, --web")


@dataclass
class QueryConfig:
    paths: list[Path] = input_path(
        help="Datasets (v3.0 or v2.1) and/or eval run folders.", positional=True
    )
    sql: str = option(help="SQL over the views frames, episodes, tasks, evals.", short="q")
    format: str = option(
        "table", "table, csv (lists as JSON text), json or parquet.", choices=lambda: QUERY_FORMATS
    )
    out: Path | None = output_path(
        None, "Write the result to this file (required for parquet; not inside PATH)."
    )
    allow_external_access: bool = option(
        False, "Let the SQL read and write files other than the views (read_csv, COPY TO...)."
    )
    max_memory: int = option(
        2**30,
        "DuckDB's memory limit, e.g. 4G: larger aggregations and sorts spill to its temporary "
        "directory (.tmp in the working directory).",
        codec=MEMORY,
        execution=True,
    )

    def __post_init__(self) -> None:
        if self.format == "parquet" and self.out is None:
            raise OptionError("--format parquet needs --out FILE")


@dataclass
class CompareConfig:
    run_a: Path = input_path(help="First eval run folder.", positional=True)
    run_b: Path = input_path(help="Second eval run folder.", positional=True)
    format: str = option("table", "table or json.", choices=lambda: COMPARE_FORMATS)


@dataclass
class DemoConfig:
    out: Path = output_path(Path("runs/demo"), "Folder for everything the demo writes.")
    episodes: int = option(6, "Episodes of the demo dataset (the last 4 are held out).", minimum=6)
    workers: int = option(2, "Worker processes for simulation.", minimum=1, execution=True)
    overwrite: bool = option(
        True, "Replace a folder an earlier demo wrote (any other existing folder is refused)."
    )
