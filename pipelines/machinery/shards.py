"""Shards: how every pipeline runs, resumes and scales out.

A pipeline is ``plan -> shards``, ``run_shard(job, shard, shard_dir) -> summary`` and
``merge(done shards, tmp_out)``. ``run_sharded`` runs the shards on an executor (local
spawned processes or Ray), each worker writing its own small output under
``OUT.partial/shards/<shard_id>/`` with a done marker that holds the config fingerprint,
and then merges them into a temporary sibling of ``OUT`` that is renamed into place.

```
OUT.partial/run.json                   {"fingerprint": {...}}: the work this folder holds
OUT.partial/.demoforge-owner.json      this tool made the folder (else it is never deleted)
OUT.partial/shards/shard-00003/        one finished shard: its files + done.json (which
                                       lists every file with its size and blake2b digest)
OUT.partial/shards/.shard-00003.tmp-*  a shard being written (removed on the next run)
OUT/.demoforge-run.json                the fingerprint of a finished output
```

The fingerprint holds every option and the identity of the input (its metadata); each done
marker also holds a digest of the files its shard read, so that fixing one episode of the
input redoes that episode's shard and keeps the others.

``resume=True`` skips shards whose marker matches the current fingerprint and whose files
are those the marker lists (a changed or missing file redoes the shard, and says so), and
refuses a partial or finished output of other work, naming the parameters that differ. A
failed shard fails the run with its items named; every finished shard stays for the next
``--resume``. ``OUT.partial`` is deleted only when it holds this tool's owner marker
(``pipelines.machinery.atomic``)."""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import uuid
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from demoforge.errors import DemoforgeError, OptionError, os_error_message, user_error_message
from demoforge.options import option
from demoforge.pipelines.machinery.atomic import (
    OWNER_FILE,
    NotOursError,
    OutputExistsError,
    atomic_output_dir,
    claim,
    owner,
    remove_leftovers,
    remove_owned,
    write_text_atomic,
)
from demoforge.pipelines.machinery.guard import check_outputs
from demoforge.pipelines.machinery.ray_address import (
    check_ray_address,
    check_ray_reachable,
    init_ray,
)
from demoforge.registry import Registry

LOG = logging.getLogger(__name__)

RUN_FILE = "run.json"
DONE_FILE = "done.json"
FINISHED_FILE = ".demoforge-run.json"


class ShardError(DemoforgeError, ValueError):
    """A shard failed. The message names the shard and its items (episodes, seeds, clips)."""


class ShardBugError(RuntimeError):
    """A shard failed with an exception that is no user error (a bug); ``__cause__`` holds
    the first such exception, with the worker's traceback."""


class ResumeError(DemoforgeError, ValueError):
    """``--resume`` found work of another configuration or input."""


@dataclass(frozen=True)
class Shard:
    """One unit of work: ``items`` are episode indices, seeds or clip numbers, ascending."""

    index: int
    items: tuple[int, ...]

    @property
    def id(self) -> str:
        return f"shard-{self.index:05d}"

    def describe(self, noun: str = "items") -> str:
        if not self.items:
            return f"{self.id} (no {noun})"
        lo, hi = self.items[0], self.items[-1]
        span = f"{lo}" if lo == hi else f"{lo}-{hi}"
        return f"{self.id} ({noun} {span})"


def plan_shards(items: Sequence[int], size: int) -> list[Shard]:
    """Consecutive groups of ``size`` items; depends only on ``items`` and ``size``."""
    if size < 1:
        raise OptionError(f"shard size must be >= 1, got {size}")
    items = list(items)
    return [
        Shard(i, tuple(items[start : start + size]))
        for i, start in enumerate(range(0, len(items), size))
    ]


def default_shard_size(n_items: int, target_shards: int = 64, max_size: int = 200) -> int:
    """Items per shard: about ``target_shards`` shards, at most ``max_size`` items each, so
    that small inputs still spread over workers and big ones keep shards memory-bounded."""
    return max(1, min(max_size, -(-n_items // target_shards)))


@dataclass(frozen=True)
class ExecutorConfig:
    """Where shards run. ``local``: this process (``workers == 1``) or ``workers`` spawned
    processes; ``ray``: a Ray cluster at ``ray_address``, or a local one with ``workers`` CPUs."""

    kind: str = option(
        "local",
        "Where shards run: local (spawned processes) or ray.",  # EXECUTORS.describe() reads long
        flag="executor",
        choices=lambda: EXECUTORS,
        execution=True,
    )
    workers: int = option(
        1, "Worker processes (local) or CPUs of a local Ray.", minimum=1, execution=True
    )
    ray_address: str | None = option(
        None,
        "Ray cluster to connect to: HOST:PORT (its GCS, e.g. head:6379), auto (the one this "
        "machine runs) or ray://HOST:10001 (Ray Client: needs ray[client], not installed by "
        "demoforge); without it, --executor ray starts a local Ray with --workers CPUs.",
        execution=True,
    )
    gpus_per_shard: float = option(0.0, cli=False, execution=True)

    def __post_init__(self) -> None:
        EXECUTORS.get(self.kind)  # an unknown executor: the error lists them
        if self.workers < 1:
            raise OptionError(f"workers must be >= 1, got {self.workers}")
        if self.ray_address is not None and self.kind != "ray":
            raise OptionError(f"--ray-address {self.ray_address}: add --executor ray")
        check_ray_address(self.ray_address)


RESUME_HELP = (
    "Continue an interrupted run: finished shards of the same input and options are kept; "
    "other work is refused, naming what differs."
)
SHARD_SIZE_HELP = "Items (episodes, seeds) per shard; default: about 64 shards."


def resume_option() -> bool:
    """The ``resume`` field of a sharded command's config."""
    return option(False, RESUME_HELP, execution=True)


def shard_size_option(default: int | None = None, help: str = SHARD_SIZE_HELP) -> int | None:
    """The ``shard_size`` field of a sharded command's config."""
    return option(default, help, minimum=1)


def fingerprint_digest(fingerprint: dict) -> str:
    """A stable hash of a JSON-able fingerprint."""
    text = json.dumps(fingerprint, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def fingerprint_differences(old: dict, new: dict) -> list[str]:
    """``"name: old -> new"`` for every top-level key whose value differs."""
    keys = sorted(set(old) | set(new))
    canon = lambda v: json.dumps(v, sort_keys=True, default=str)  # noqa: E731
    return [
        f"{k}: {canon(old.get(k))} -> {canon(new.get(k))}"
        for k in keys
        if canon(old.get(k)) != canon(new.get(k))
    ]


def _json_roundtrip(fingerprint: dict) -> dict:
    return json.loads(json.dumps(fingerprint, sort_keys=True, default=str))


def _check_resumable(where: Path, recorded: dict, current: dict, what: str) -> None:
    diff = fingerprint_differences(recorded, current)
    if diff:
        raise ResumeError(
            f"{where}: cannot resume: {what} was made with other parameters or input "
            f"({'; '.join(diff)}); remove it or run without --resume"
        )


def _prepare_partial(partial: Path, fingerprint: dict, resume: bool) -> None:
    run_file = partial / RUN_FILE
    if partial.exists() and resume and run_file.exists():
        if owner(partial) is None:
            raise NotOursError(
                f"{partial}: has a run.json but no {OWNER_FILE}: demoforge did not create it, "
                "so it is neither resumed nor deleted: move or remove it yourself"
            )
        _check_resumable(
            partial,
            json.loads(run_file.read_text())["fingerprint"],
            fingerprint,
            "the unfinished run",
        )
    else:
        remove_owned(partial)
        claim(partial, fingerprint_digest(fingerprint))
    (partial / "shards").mkdir(parents=True, exist_ok=True)
    for leftover in (partial / "shards").glob(".*.tmp-*"):
        shutil.rmtree(leftover, ignore_errors=True)
    if not run_file.exists():
        _write_json(run_file, {"fingerprint": fingerprint})


def _write_json(path: Path, value: dict) -> None:
    write_text_atomic(path, json.dumps(value, indent=2, sort_keys=True, default=str))


def shard_files(shard_dir: Path) -> dict[str, list]:
    """``{relative path: [size, blake2b hex digest]}`` of every file of a shard but its marker."""
    files = {}
    for path in sorted(Path(shard_dir).rglob("*")):
        if path.is_file() and path.name != DONE_FILE:
            digest = hashlib.blake2b(digest_size=16)
            with open(path, "rb") as f:
                for block in iter(lambda: f.read(1 << 20), b""):
                    digest.update(block)
            files[path.relative_to(shard_dir).as_posix()] = [
                path.stat().st_size,
                digest.hexdigest(),
            ]
    return files


def files_problem(shard_dir: Path, recorded: dict[str, list] | None) -> str | None:
    """What differs between a shard's files and those its done marker lists, else None."""
    if recorded is None:
        return "its done marker lists no files"
    current = shard_files(shard_dir)
    for name, (size, digest) in recorded.items():
        if name not in current:
            return f"{name} is missing"
        if current[name] != [size, digest]:
            return f"{name} changed since the shard finished"
    extra = sorted(set(current) - set(recorded))
    return f"{extra[0]} was added since the shard finished" if extra else None


def read_done(shard_dir: Path, digest: str, input_digest: str | None) -> dict | None:
    """The summary of a finished shard of the same fingerprint and shard input whose files are
    those its marker lists, else None (a changed file is logged, naming the shard)."""
    marker = shard_dir / DONE_FILE
    if not marker.exists():
        return None
    try:
        done = json.loads(marker.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    if done.get("fingerprint") != digest or done.get("input") != input_digest:
        return None
    problem = files_problem(shard_dir, done.get("files"))
    if problem is not None:
        LOG.warning("%s: %s: redoing the shard", shard_dir.name, problem)
        return None
    return done["summary"]


def execute_shard(
    run_shard: Callable[[Any, Shard, Path], dict],
    job: Any,
    shard: Shard,
    shards_dir: Path,
    digest: str,
    shard_input: Callable[[Any, Shard], str] | None = None,
) -> dict:
    """Worker side: run one shard into a temporary folder, mark it done (with the digest of
    the shard's own input files), rename it into place."""
    final = shards_dir / shard.id
    tmp = shards_dir / f".{shard.id}.tmp-{uuid.uuid4().hex[:8]}"
    tmp.mkdir(parents=True)
    try:
        input_digest = shard_input(job, shard) if shard_input else None
        summary = run_shard(job, shard, tmp)
        marker = {
            "fingerprint": digest,
            "input": input_digest,
            "shard": shard.id,
            "summary": summary,
            "files": shard_files(tmp),
        }
        _write_json(tmp / DONE_FILE, marker)
        if final.exists():
            shutil.rmtree(final)
        tmp.rename(final)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return summary


class StreamingMerge(Protocol):
    """A merge that takes shards one at a time, in plan order, as soon as every shard before
    each is done (``add``), and completes the output once all are (``finish``): the merge is
    no serial tail after the last shard. Both write into ``tmp``, the output's temporary path."""

    def add(self, shard: Shard, shard_dir: Path, summary: dict, tmp: Path) -> None: ...

    def finish(self, done: list[tuple[Shard, Path, dict]], tmp: Path) -> None: ...


Merge = Callable[[list[tuple[Shard, Path, dict]], Path], None] | StreamingMerge


class _InOrder:
    """Feeds finished shards to a ``StreamingMerge`` in plan order, each checked against the
    files its done marker lists just before it is merged."""

    def __init__(self, shards: list[Shard], shards_dir: Path, merge: StreamingMerge, tmp: Path):
        self.shards, self.shards_dir, self.merge, self.tmp = shards, shards_dir, merge, tmp
        self.position = 0

    def feed(self, summaries: dict[int, dict]) -> None:
        while self.position < len(self.shards):
            shard = self.shards[self.position]
            if shard.index not in summaries:
                return
            done = (shard, self.shards_dir / shard.id, summaries[shard.index])
            _check_shard_files([done])
            self.merge.add(*done, self.tmp)
            self.position += 1


def run_sharded(
    out: Path,
    fingerprint: dict,
    shards: list[Shard],
    run_shard: Callable[[Any, Shard, Path], dict],
    job: Any,
    merge: Merge,
    *,
    executor: ExecutorConfig,
    resume: bool,
    on_shard: Callable[[Shard, dict, bool], None] | None = None,
    noun: str = "items",
    inputs: Sequence[Path] = (),
    shard_input: Callable[[Any, Shard], str] | None = None,
) -> list[dict]:
    """Run ``shards`` (see the module docstring) and merge them into ``out``; returns the
    shard summaries in plan order (empty when a resume finds ``out`` complete already).
    ``run_shard`` must be a module-level function; ``out`` may not overlap ``inputs``.
    ``shard_input(job, shard)`` (module-level) digests the input files a shard reads (names,
    sizes, times): a resumed shard whose input changed since (a fixed episode) is redone.
    ``merge`` is a ``StreamingMerge`` (shards merged as they finish) or a function of every
    done shard called once they all are."""
    out = Path(out)
    check_outputs([out], list(inputs), may_exist=True)
    fingerprint = _json_roundtrip(fingerprint)
    partial = out.with_name(out.name + ".partial")
    remove_leftovers(out)
    if out.exists():
        finished = out / FINISHED_FILE
        if resume and finished.exists():
            _check_resumable(out, json.loads(finished.read_text()), fingerprint, "the output")
            return []
        raise OutputExistsError(f"{out} already exists; choose another output")
    digest = fingerprint_digest(fingerprint)
    if executor.kind == "ray":  # a dead address fails now, before OUT.partial exists
        check_ray_reachable(executor.ray_address)
    _prepare_partial(partial, fingerprint, resume)
    shards_dir = partial / "shards"
    summaries: dict[int, dict] = {}
    todo = []
    for shard in shards:
        input_digest = shard_input(job, shard) if (resume and shard_input) else None
        done = read_done(shards_dir / shard.id, digest, input_digest) if resume else None
        if done is None:
            todo.append(shard)
            continue
        summaries[shard.index] = done
        if on_shard:
            on_shard(shard, done, True)
    with atomic_output_dir(out) as tmp:
        stream = _InOrder(shards, shards_dir, merge, tmp) if hasattr(merge, "add") else None
        jobs = [(run_shard, job, shard, shards_dir, digest, shard_input) for shard in todo]
        errors, bugs = _run_jobs(executor, jobs, todo, summaries, stream, on_shard, noun)
        if errors:
            message = _failure_message(errors, len(summaries), partial)
            if bugs:  # not the input's fault: the traceback of the first goes with it
                raise ShardBugError(message) from bugs[0]
            raise ShardError(message)
        done_shards = [(s, shards_dir / s.id, summaries[s.index]) for s in shards]
        if stream:
            merge.finish(done_shards, tmp)
        else:
            _check_shard_files(done_shards)
            merge(done_shards, tmp)
        _write_json(tmp / FINISHED_FILE, fingerprint)
    remove_owned(partial)
    return [summaries[s.index] for s in shards]


def _run_jobs(
    executor: ExecutorConfig,
    jobs: list[tuple],
    todo: list[Shard],
    summaries: dict[int, dict],
    stream: _InOrder | None,
    on_shard: Callable[[Shard, dict, bool], None] | None,
    noun: str,
) -> tuple[list[str], list[BaseException]]:
    """Run ``jobs`` (one per shard of ``todo``) on the executor, filling ``summaries`` and
    feeding ``stream`` as shards finish (not after a failure); returns the failures' messages
    and the exceptions among them that are bugs (no user error)."""
    errors: list[str] = []
    bugs: list[BaseException] = []
    if stream:
        stream.feed(summaries)
    for position, result in make_executor(executor).imap_unordered(_execute_job, jobs):
        shard = todo[position]
        if isinstance(result, BaseException):
            message = user_error_message(result) if not isinstance(result, OSError) else None
            shard_dir = jobs[position][3] / shard.id  # (run_shard, job, shard, shards_dir, ...)
            message = message or os_error_message(result, shard_dir)
            if message is None:
                bugs.append(result)
                message = f"{type(result).__name__}: {result}"
            errors.append(f"{shard.describe(noun)}: {message}")
            continue
        summaries[shard.index] = result
        if on_shard:
            on_shard(shard, result, False)
        if stream and not errors:
            stream.feed(summaries)
    return errors, bugs


def _failure_message(errors: list[str], kept: int, partial: Path) -> str:
    shown = " | ".join(errors[:3]) + (f" | and {len(errors) - 3} more" if len(errors) > 3 else "")
    if not kept:  # nothing to resume
        remove_owned(partial)
        return f"{len(errors)} shard(s) failed: {shown}"
    return (
        f"{len(errors)} shard(s) failed: {shown}. {kept} finished shard(s) are kept in "
        f"{partial}; fix the input and rerun with --resume"
    )


def _check_shard_files(done_shards: list[tuple[Shard, Path, dict]]) -> None:
    for shard, shard_dir, _ in done_shards:
        done = json.loads((shard_dir / DONE_FILE).read_text())
        problem = files_problem(shard_dir, done.get("files"))
        if problem is not None:
            raise ShardError(
                f"{shard.id}: {problem} ({shard_dir}); nothing was merged: rerun with --resume "
                "to redo the shard"
            )


def _execute_job(args: tuple) -> dict:
    return execute_shard(*args)


# --- executors --------------------------------------------------------------------------


def die_with_parent(parent: int) -> None:
    """Worker initializer: the kernel sends SIGTERM to this worker when the driver ``parent``
    dies, even by SIGKILL (Linux ``PR_SET_PDEATHSIG``), so no worker outlives its run; a
    worker whose driver is already gone exits at once."""
    import ctypes
    import signal

    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # 1: PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # not Linux: the pool's own shutdown remains
        pass
    if os.getppid() != parent:
        os._exit(1)


class LocalExecutor:
    """This process for one worker, else spawned processes (MuJoCo's EGL contexts and torch
    do not survive a fork). Results stream back as jobs finish."""

    def __init__(self, workers: int) -> None:
        self.workers = workers

    def imap_unordered(self, fn: Callable, jobs: list) -> Iterator[tuple[int, Any]]:
        if self.workers <= 1 or len(jobs) <= 1:
            for i, job in enumerate(jobs):
                try:
                    yield i, fn(job)
                except Exception as exc:  # reported per shard by the caller
                    yield i, exc
            return
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        context = mp.get_context("spawn")
        with ProcessPoolExecutor(
            min(self.workers, len(jobs)),
            mp_context=context,
            initializer=die_with_parent,
            initargs=(os.getpid(),),
        ) as pool:
            futures = {pool.submit(fn, job): i for i, job in enumerate(jobs)}
            for future in as_completed(futures):
                exc = future.exception()
                yield futures[future], (exc if exc is not None else future.result())


class RayExecutor:
    """Shards as Ray tasks (one CPU each, ``gpus`` GPUs each when asked). Connects to
    ``address``, or starts a local Ray with ``workers`` CPUs and shuts it down after."""

    def __init__(self, address: str | None, workers: int, gpus: float = 0.0) -> None:
        self.address, self.workers, self.gpus = address, workers, gpus

    def imap_unordered(self, fn: Callable, jobs: list) -> Iterator[tuple[int, Any]]:
        import os

        import ray

        started = not ray.is_initialized()
        if started:
            env = {k: os.environ[k] for k in _RAY_ENV if k in os.environ}
            init_ray(
                self.address,
                num_cpus=None if self.address else self.workers,
                include_dashboard=False,
                log_to_driver=False,
                runtime_env={"env_vars": env},
            )
        try:
            task = ray.remote(fn).options(num_cpus=1, num_gpus=self.gpus, max_retries=0)
            pending = {task.remote(job): i for i, job in enumerate(jobs)}
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1)
                i = pending.pop(ready[0])
                try:
                    yield i, ray.get(ready[0])
                except ray.exceptions.RayTaskError as exc:
                    yield i, exc.as_instanceof_cause()
        finally:
            if started:
                ray.shutdown()


_RAY_ENV = ("MUJOCO_GL", "PYOPENGL_PLATFORM", "HF_HUB_OFFLINE", "TQDM_DISABLE", "PYTHONPATH")
EXECUTORS: Registry[Callable[[ExecutorConfig], LocalExecutor | RayExecutor]] = Registry("executor")
EXECUTORS.add(
    "local",
    lambda cfg: LocalExecutor(cfg.workers),
    "this process (one worker) or spawned worker processes on this machine",
)
EXECUTORS.add(
    "ray",
    lambda cfg: RayExecutor(cfg.ray_address, cfg.workers, cfg.gpus_per_shard),
    "a Ray cluster (--ray-address), or a local Ray with --workers CPUs",
)


def make_executor(cfg: ExecutorConfig) -> LocalExecutor | RayExecutor:
    return EXECUTORS.get(cfg.kind)(cfg)
