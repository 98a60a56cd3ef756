"""Mapping a function over jobs in worker processes, results in job order."""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor


def map_ordered[Job, Result](
    fn: Callable[[Job], Result], jobs: Iterable[Job], workers: int
) -> Iterator[Result]:
    """``fn`` over ``jobs`` in this process (``workers <= 1``) or in ``workers`` spawned
    processes (spawn, not fork: MuJoCo's EGL contexts and torch do not survive a fork).
    ``fn`` must be a module-level function; results come in job order."""
    jobs = list(jobs)
    if workers <= 1 or len(jobs) <= 1:
        yield from map(fn, jobs)
        return
    with ProcessPoolExecutor(min(workers, len(jobs)), mp_context=mp.get_context("spawn")) as pool:
        yield from pool.map(fn, jobs)
