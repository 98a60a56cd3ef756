"""lerobot's own stats code (``lerobot.datasets.compute_stats``) without lerobot's import cost.

Importing any lerobot module runs ``lerobot/__init__`` and ``lerobot/datasets/__init__``,
which import torch, torchvision and HF ``datasets``: about 5 s of start-up in every spawned
shard worker that only needs ``compute_episode_stats`` and ``aggregate_stats`` on numeric
columns. ``compute_stats()`` executes the installed ``compute_stats.py`` as a private module,
with its three lerobot imports replaced: the two feature-key constants by their values, and the
relative-action processor and image loader (torch-based, not used for numeric features) by
stand-ins that raise. If the installed source no longer has those import lines, the real
module is imported instead.

The private copy's ``RunningQuantileStats`` does lerobot's arithmetic with less overhead
(``ExactQuantileStats``): it was 40% of a shard worker's time on short episodes.
``tests/test_worker_imports.py`` checks that the copy and lerobot's module give identical
stats and that a shard worker imports neither torch nor lerobot.
"""

from __future__ import annotations

import functools
import importlib.util
from pathlib import Path
from types import ModuleType

import numpy as np

_MODULE = "lerobot.datasets.compute_stats"
_STAND_INS = {
    "from lerobot.processor import RelativeActionsProcessorStep\n": (
        "RelativeActionsProcessorStep = _unavailable('lerobot.processor')\n"
    ),
    "from lerobot.utils.constants import ACTION, OBS_STATE\n": (
        'ACTION, OBS_STATE = "action", "observation.state"\n'
    ),
    "from .io_utils import load_image_as_numpy\n": (
        "load_image_as_numpy = _unavailable('lerobot.datasets.io_utils')\n"
    ),
}
_PRELUDE = """
def _unavailable(where):
    def fail(*args, **kwargs):
        raise RuntimeError(f"{where} is not loaded in this light copy of compute_stats")
    return fail
"""


def _source_path() -> Path | None:
    spec = importlib.util.find_spec("lerobot")  # finds the package without importing it
    if spec is None or not spec.submodule_search_locations:
        return None
    return Path(next(iter(spec.submodule_search_locations))) / "datasets" / "compute_stats.py"


@functools.cache
def compute_stats() -> ModuleType:
    """lerobot's ``compute_stats``: the light copy described in the module docstring (built
    once per process)."""
    return light_compute_stats()


def light_compute_stats() -> ModuleType:
    """A fresh light copy of lerobot's ``compute_stats`` (the real module if the installed
    source lacks the import lines it replaces)."""
    path = _source_path()
    source = path.read_text(encoding="utf-8") if path is not None else ""
    if not source or not all(line in source for line in _STAND_INS):
        return importlib.import_module(_MODULE)
    head, future, body = source.partition("from __future__ import annotations\n")
    for line, stand_in in _STAND_INS.items():
        body = body.replace(line, stand_in)
    module = ModuleType("demoforge_light_compute_stats")
    module.__file__ = str(path)
    exec(compile(head + future + _PRELUDE + body, str(path), "exec"), module.__dict__)  # noqa: S102
    module.RunningQuantileStats = exact_quantile_stats(module.RunningQuantileStats)
    return module


def exact_quantile_stats(base: type) -> type:
    """``base`` (lerobot's ``RunningQuantileStats``) with the same results from less work.

    lerobot counts every sample into a 5,000-bin histogram per dimension and walks its
    cumulative sum once per quantile. After a single ``update`` (all that
    ``get_feature_stats`` does) the cumulative count up to bin j is the number of samples whose
    bin is <= j, so the sorted bins of the samples give every quantile's bin and counts
    directly: the same float64 values go into lerobot's interpolation. A second ``update``
    builds the histogram lerobot would hold and goes on as lerobot does."""

    class ExactQuantileStats(base):
        _sorted_bins: list[np.ndarray] | None = None  # per dimension, after one update

        def _update_histograms(self, batch: np.ndarray) -> None:
            first = self._sorted_bins is None and self._count == len(batch)
            if first and np.isfinite(batch).all():  # np.histogram counts no NaN
                self._sorted_bins = [
                    np.sort(_histogram_bins(batch[:, i], self._bin_edges[i]))
                    for i in range(batch.shape[1])
                ]
                return
            self._materialise()
            super()._update_histograms(batch)

        def _adjust_histograms(self) -> None:
            self._materialise()
            super()._adjust_histograms()

        def _materialise(self) -> None:
            if self._sorted_bins is not None:
                for i, bins in enumerate(self._sorted_bins):
                    self._histograms[i] += np.bincount(bins, minlength=self._num_quantile_bins)
                self._sorted_bins = None

        def _compute_quantiles(self) -> list[np.ndarray]:
            if self._sorted_bins is None:
                return super()._compute_quantiles()
            return [
                np.array(
                    [
                        _sorted_bins_quantile(bins, edges, q * self._count)
                        for bins, edges in zip(self._sorted_bins, self._bin_edges, strict=True)
                    ]
                )
                for q in self._quantile_list
            ]

    return ExactQuantileStats


def _histogram_bins(values: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """values: (N,); edges: (B + 1,) ascending. The bin (0..B-1) ``np.histogram`` counts each
    value in: edges[j] <= v < edges[j + 1], the last bin closed; every value lies within."""
    return np.minimum(np.searchsorted(edges, values, side="right") - 1, len(edges) - 2)


def _sorted_bins_quantile(bins: np.ndarray, edges: np.ndarray, target_count: float) -> float:
    """lerobot's ``_compute_single_quantile`` from the samples' sorted bins (N,) instead of the
    histogram: its bin ``idx`` is the first whose cumulative count reaches ``target_count``,
    i.e. the bin of the ceil(target)-th smallest sample."""
    if target_count <= 0:
        return edges[0]
    if target_count > len(bins):
        return edges[-1]
    idx = int(bins[int(np.ceil(target_count)) - 1])
    if idx == 0:
        return edges[0]
    count_before = np.float64(np.searchsorted(bins, idx, side="left"))
    count_in_bin = np.float64(np.searchsorted(bins, idx, side="right")) - count_before
    fraction = (target_count - count_before) / count_in_bin
    return edges[idx] + fraction * (edges[idx + 1] - edges[idx])


def compute_episode_stats(episode_data: dict, features: dict) -> dict:
    """lerobot's ``compute_episode_stats`` (numeric features: arrays (T,) or (T, d))."""
    return compute_stats().compute_episode_stats(episode_data, features)


def aggregate_stats(stats_list: list[dict]) -> dict:
    """lerobot's ``aggregate_stats`` over per-episode (or per-shard) stats."""
    return compute_stats().aggregate_stats(stats_list)
