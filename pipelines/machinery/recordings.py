"""Rerun recordings written by shards, merged with the ``rerun`` binary's own ``rrd merge``."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

from demoforge.errors import DemoforgeError


def rerun_binary() -> str:
    """The ``rerun`` executable of this environment (shipped in the rerun-sdk wheel)."""
    beside = Path(sys.executable).parent / "rerun"
    found = str(beside) if beside.exists() else shutil.which("rerun")
    if not found:
        raise DemoforgeError("the rerun executable (from rerun-sdk) is not on PATH")
    return found


def merge_recordings(parts: list[Path], out: Path) -> None:
    """One ``.rrd`` with the contents of ``parts`` (one recording id: shards of one run)."""
    if len(parts) == 1:
        shutil.copyfile(parts[0], out)
        return
    result = subprocess.run(
        [rerun_binary(), "rrd", "merge", "-o", str(out), *map(str, parts)],
        capture_output=True,
        text=True,
    )
    if result.returncode != 0:
        raise RuntimeError(f"rerun rrd merge failed for {out}: {result.stderr.strip()[-500:]}")
