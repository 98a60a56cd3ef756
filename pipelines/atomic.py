"""Outputs are written to a temporary sibling and renamed into place when complete."""

from __future__ import annotations

import glob
import shutil
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


class OutputExistsError(FileExistsError):
    """The output path exists and we were not asked to overwrite or resume it."""


@contextmanager
def atomic_output_dir(out: Path, overwrite: bool = False) -> Iterator[Path]:
    """Yield a fresh temporary sibling of ``out``; on success it replaces ``out``, on any
    error it is removed and ``out`` is left as it was."""
    out = Path(out)
    if out.exists() and not overwrite:
        raise OutputExistsError(f"{out} already exists; choose another output or pass --overwrite")
    out.parent.mkdir(parents=True, exist_ok=True)
    remove_leftovers(out)
    tmp = out.parent / f".{out.name}.tmp-{uuid.uuid4().hex[:8]}"
    try:
        yield tmp
        if out.exists():
            old = out.parent / f".{out.name}.old-{uuid.uuid4().hex[:8]}"
            out.rename(old)
            tmp.rename(out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            tmp.rename(out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


class OverlapError(ValueError):
    """An output would be written inside an input, or an input lies inside the output."""


def check_disjoint(out: Path, inputs: list[Path]) -> None:
    """Refuse an ``out`` that is an input, lies inside one, or contains one (before any work:
    a run writes ``out``'s temporary siblings next to it, so inside means inside)."""
    out_resolved = Path(out).resolve()
    for source in inputs:
        source_resolved = Path(source).resolve()
        if out_resolved == source_resolved:
            raise OverlapError(f"{out}: the output is the input {source}; choose another output")
        if out_resolved.is_relative_to(source_resolved):
            raise OverlapError(
                f"{out}: the output lies inside the input {source}; choose a folder outside it"
            )
        if source_resolved.is_relative_to(out_resolved):
            raise OverlapError(
                f"{out}: the output would contain the input {source}; choose another output"
            )


def remove_leftovers(out: Path) -> None:
    """Remove the temporary siblings (``.OUT.tmp-*``, ``.OUT.work-*``, ``.OUT.old-*``) that a
    killed run of ``out`` left behind."""
    out = Path(out)
    if not out.parent.is_dir():
        return
    for kind in ("tmp", "work", "old"):
        for leftover in out.parent.glob(f".{glob.escape(out.name)}.{kind}-*"):
            if leftover.is_dir():
                shutil.rmtree(leftover, ignore_errors=True)
            else:
                leftover.unlink(missing_ok=True)


def write_text_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary sibling file."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex[:8]}")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(path)
