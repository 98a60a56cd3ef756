"""One output guard for every command that writes.

Configs declare their paths: ``source: Path = input_path()``, ``out: Path = output_path()``.
Before any work, ``output_guard(cfg)`` derives the inputs and outputs from that metadata and

- refuses an output that is an input, lies inside one or contains one, and an input that
  is one of the output's own working folders (``OUT.partial``, ``.OUT.tmp-*``);
- refuses an existing output unless the run resumes it (``resume``; the shard machinery
  then checks it is the same work) or replaces it (``overwrite``, where a command has it);
- holds an exclusive lock on each output for the run (``.OUT.lock`` beside it, removed at
  the end): a second run writing the same output fails at once naming the holder's pid.

``guarded`` applies it to a pipeline entry function ``fn(cfg, ...)``.
"""

from __future__ import annotations

import fcntl
import functools
import os
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import ExitStack, contextmanager
from dataclasses import fields, is_dataclass
from pathlib import Path
from typing import Any

from demoforge.errors import DemoforgeError, os_error_message
from demoforge.options import INPUT, OUTPUT, ROLE
from demoforge.options import input_path as input_path
from demoforge.options import output_path as output_path
from demoforge.pipelines.machinery.atomic import (
    LEFTOVER_KINDS,
    OWNER_FILE,
    NotOursError,
    OutputExistsError,
    OverlapError,
    check_disjoint,
    leftovers,
    owner,
)


class OutputPathError(DemoforgeError, NotADirectoryError):
    """The output cannot be created where it is asked for (a file where a folder must be)."""


class OutputWriteError(DemoforgeError):
    """Writing an output failed for a reason of the machine (disk full, file-size limit)."""


class OutputLockedError(DemoforgeError, FileExistsError):
    """Another run holds the lock of the output."""


def declared_paths(cfg: Any) -> tuple[list[Path], list[Path]]:
    """``(inputs, outputs)`` of a config, from its fields' metadata (nested configs too)."""
    found: dict[str, list[Path]] = {INPUT: [], OUTPUT: []}
    for f in fields(cfg):
        value, role = getattr(cfg, f.name), f.metadata.get(ROLE)
        if role is None:
            if is_dataclass(value) and not isinstance(value, type):
                inputs, outputs = declared_paths(value)
                found[INPUT] += inputs
                found[OUTPUT] += outputs
            continue
        if value is None:
            continue
        parse = f.metadata.get("parse")
        values = parse(value) if parse else value if isinstance(value, list | tuple) else [value]
        found[role] += [Path(v) for v in values]
    return found[INPUT], found[OUTPUT]


def _working_folder_of(source: Path, out: Path) -> bool:
    """Whether ``source`` is (or lies inside) a folder a run of ``out`` makes and deletes."""
    out = out.resolve()
    for path in (source.resolve(), *source.resolve().parents):
        if path.parent != out.parent:
            continue
        name = path.name
        if name == f"{out.name}.partial" or any(
            name.startswith(f".{out.name}.{kind}-") for kind in LEFTOVER_KINDS
        ):
            return True
    return False


def check_outputs(outputs: Iterable[Path], inputs: Sequence[Path], may_exist: bool = False) -> None:
    """Refuse (before any work) outputs that overlap an input or, unless ``may_exist``, exist."""
    inputs, outputs = [Path(p) for p in inputs], [Path(p) for p in outputs]
    for i, out in enumerate(outputs):
        check_parent_folders(out)
        check_disjoint(out, inputs)
        check_disjoint(out, outputs[:i] + outputs[i + 1 :], "other output")
        for source in inputs:
            if _working_folder_of(source, out):
                raise OverlapError(
                    f"{out}: the input {source} is a working folder of this output (a run "
                    "deletes it); choose another output"
                )
        if not may_exist and (out.exists() or out.is_symlink()):
            raise OutputExistsError(f"{out} already exists; choose another output")
        check_working_folders(out)


def check_parent_folders(out: Path) -> None:
    """Refuse an output whose nearest existing parent is not a folder (``FILE/out``)."""
    for parent in Path(out).absolute().parents:
        if parent.exists():
            if not parent.is_dir():
                raise OutputPathError(
                    f"{out}: {parent} is a file, not a folder; the output cannot be made there"
                )
            return


def check_working_folders(out: Path) -> None:
    """Refuse an ``OUT.partial`` or temporary sibling folder that this tool did not create (a
    run would otherwise delete it)."""
    partial = out.with_name(f"{out.name}.partial")
    present = [partial] if partial.exists() or partial.is_symlink() else []
    for path in present + leftovers(out):
        if owner(path) is None:
            raise NotOursError(
                f"{path}: a run of {out} keeps its work there, but demoforge did not create it "
                f"(no {OWNER_FILE}); it is left as it is: move or remove it yourself"
            )


def lock_path(out: Path) -> Path:
    return Path(out).parent / f".{Path(out).name}.lock"


def _acquire(out: Path) -> int:
    lock = lock_path(out)
    while True:
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 32).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise OutputLockedError(
                f"{out}: another run is writing this output (pid {holder}, lock {lock}); "
                "wait for it to finish or choose another output"
            ) from None
        try:
            current = os.stat(lock).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            current = False
        if current:  # else the holder removed the file as it finished: lock the new one
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()}\n".encode())
            return fd
        os.close(fd)


@contextmanager
def output_lock(out: Path) -> Iterator[None]:
    """Hold the exclusive lock of ``out`` (non-blocking: ``OutputLockedError`` if held)."""
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    fd = _acquire(Path(out))
    try:
        yield
    finally:
        lock_path(out).unlink(missing_ok=True)
        os.close(fd)


@contextmanager
def guard_paths(
    outputs: Sequence[Path], inputs: Sequence[Path], may_exist: bool = False
) -> Iterator[None]:
    """``check_outputs``, then hold every output's lock for the block."""
    outputs = [Path(p) for p in outputs]
    check_outputs(outputs, inputs, may_exist)
    with ExitStack() as stack:
        for out in outputs:
            stack.enter_context(output_lock(out))
        check_outputs(outputs, inputs, may_exist)  # again: another run may have just finished
        try:
            yield
        except OSError as exc:  # a write that names no file (disk full, file-size limit)
            message = None if exc.filename else os_error_message(exc, ", ".join(map(str, outputs)))
            if message is None:
                raise
            raise OutputWriteError(f"writing {message}") from exc


def check_config(cfg: Any) -> None:
    """``check_outputs`` for the paths ``cfg`` declares, without taking the locks (a command
    line checks before it starts its progress bar)."""
    inputs, outputs = declared_paths(cfg)
    check_outputs(outputs, inputs, _may_exist(cfg))
    for out in outputs:
        with output_lock(out):  # fails now, naming the holder, if another run writes it
            pass


def _may_exist(cfg: Any) -> bool:
    return bool(getattr(cfg, "resume", False) or getattr(cfg, "overwrite", False))


def output_guard(cfg: Any, inputs: Sequence[Path] = ()) -> Any:
    """``guard_paths`` for the paths ``cfg`` declares (plus ``inputs``); an existing output
    is accepted when ``cfg.resume`` or ``cfg.overwrite`` is set."""
    declared_inputs, outputs = declared_paths(cfg)
    return guard_paths(outputs, [*declared_inputs, *inputs], _may_exist(cfg))


def guarded[F: Callable[..., Any]](fn: F) -> F:
    """Run the entry function ``fn(cfg, ...)`` under ``output_guard(cfg)``."""

    @functools.wraps(fn)
    def run(cfg: Any, *args: Any, **kwargs: Any) -> Any:
        with output_guard(cfg):
            return fn(cfg, *args, **kwargs)

    return run  # type: ignore[return-value]
