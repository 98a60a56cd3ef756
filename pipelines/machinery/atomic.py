"""Outputs are written to a temporary sibling and renamed into place when complete.

Every folder this tool creates beside an output (``OUT.partial``, ``.OUT.tmp-*``,
``.OUT.work-*``) holds an owner marker, ``.demoforge-owner.json``; only folders with that
marker are ever deleted, so a folder of the same name that someone else made is refused,
never removed."""

from __future__ import annotations

import glob
import json
import os
import shutil
import socket
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from demoforge.errors import DemoforgeError

OWNER_FILE = ".demoforge-owner.json"
TOOL = "demoforge"


class OutputExistsError(DemoforgeError, FileExistsError):
    """The output path exists and we were not asked to overwrite or resume it."""


class NotOursError(DemoforgeError, FileExistsError):
    """A folder in the way of a run was not created by this tool, so it is not deleted."""


def claim(folder: Path, fingerprint: str = "") -> Path:
    """Create ``folder`` (if needed) and write the owner marker in it."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    owner = {"tool": TOOL, "fingerprint": fingerprint, "pid": os.getpid()}
    owner["host"] = socket.gethostname()
    (folder / OWNER_FILE).write_text(json.dumps(owner), encoding="utf-8")
    return folder


def owner(folder: Path) -> dict | None:
    """The owner marker of ``folder``: None unless it is a real folder this tool created."""
    marker = Path(folder) / OWNER_FILE
    if Path(folder).is_symlink() or not marker.is_file():
        return None
    try:
        found = json.loads(marker.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    return found if isinstance(found, dict) and found.get("tool") == TOOL else None


def remove_owned(path: Path, what: str = "a leftover of an earlier run") -> None:
    """Delete ``path`` if this tool created it; refuse (``NotOursError``) otherwise."""
    path = Path(path)
    if not path.exists() and not path.is_symlink():
        return
    if owner(path) is None:
        raise NotOursError(
            f"{path}: looks like {what}, but demoforge did not create it (no {OWNER_FILE}); "
            "it is left as it is: move or remove it yourself"
        )
    shutil.rmtree(path)


@contextmanager
def atomic_output_dir(out: Path, overwrite: bool = False) -> Iterator[Path]:
    """Yield a path (not yet existing) inside a fresh owned sibling of ``out``; on success it
    replaces ``out``, on any error it is removed and ``out`` is left as it was."""
    out = Path(out)
    if out.exists() and not overwrite:
        raise OutputExistsError(f"{out} already exists; choose another output")
    out.parent.mkdir(parents=True, exist_ok=True)
    remove_leftovers(out)
    work = claim(out.parent / f".{out.name}.tmp-{uuid.uuid4().hex[:8]}")
    tmp = work / out.name
    try:
        yield tmp
        if out.exists():
            out.rename(work / f".{out.name}.old")
        tmp.rename(out)
    finally:
        shutil.rmtree(work, ignore_errors=True)


class OverlapError(DemoforgeError, ValueError):
    """An output would be written inside an input, or an input lies inside the output."""


def check_disjoint(out: Path, inputs: list[Path], kind: str = "input") -> None:
    """Refuse an ``out`` that is an input, lies inside one, or contains one (before any work:
    a run writes ``out``'s temporary siblings next to it, so inside means inside). ``kind``
    names what the other paths are in the message (``"input"``, ``"other output"``)."""
    out_resolved = Path(out).resolve()
    for source in inputs:
        source_resolved = Path(source).resolve()
        if out_resolved == source_resolved:
            raise OverlapError(f"{out}: the output is the {kind} {source}; choose another output")
        if out_resolved.is_relative_to(source_resolved):
            raise OverlapError(
                f"{out}: the output lies inside the {kind} {source}; choose a folder outside it"
            )
        if source_resolved.is_relative_to(out_resolved):
            raise OverlapError(
                f"{out}: the output would contain the {kind} {source}; choose another output"
            )


LEFTOVER_KINDS = ("tmp", "work", "old")


def leftovers(out: Path) -> list[Path]:
    """The temporary sibling folders (``.OUT.tmp-*``, ``.OUT.work-*``, ``.OUT.old-*``) of
    ``out`` (files of those names are never touched)."""
    out = Path(out)
    if not out.parent.is_dir():
        return []
    pattern = f".{glob.escape(out.name)}.{{}}-*"
    found = [p for kind in LEFTOVER_KINDS for p in out.parent.glob(pattern.format(kind))]
    return sorted(p for p in found if p.is_dir() or p.is_symlink())


def remove_leftovers(out: Path) -> None:
    """Remove the temporary siblings that a killed run of ``out`` left behind; one this tool
    did not create is refused."""
    for leftover in leftovers(out):
        remove_owned(leftover, f"a leftover of an earlier run of {out}")


def write_text_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary sibling file."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex[:8]}")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(path)
