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


def compute_episodes_stats(
    columns: dict[str, np.ndarray], lengths: list[int], features: dict
) -> dict[str, dict[str, np.ndarray]]:
    """``compute_episode_stats`` of each of several episodes laid end to end, with the same
    results, computed for all of them at once.

    columns: per feature, (N,) or (N, d) with N = sum(lengths), episode after episode.
    lengths: (E,) frames per episode. features: info.json's features (for their dtypes).
    Returns ``{feature: {stat: (E, ...)}}``: row e is what ``compute_episode_stats`` returns
    for episode e (its shape and dtype). A column with NaN or inf, or an episode of one
    frame, goes through ``compute_episode_stats`` itself."""
    bounds = np.concatenate(([0], np.cumsum(lengths, dtype=np.int64)))
    out: dict[str, dict[str, np.ndarray]] = {}
    for key, values in columns.items():
        if features[key]["dtype"] in ("string", "language"):
            continue
        stats = _column_episodes_stats(values, bounds) if min(lengths, default=0) > 1 else None
        if stats is None:
            rows = [
                compute_episode_stats({key: values[a:b]}, {key: features[key]})[key]
                for a, b in zip(bounds[:-1], bounds[1:], strict=True)
            ]
            stats = {stat: np.stack([row[stat] for row in rows]) for stat in rows[0]}
        out[key] = stats
    return out


def aggregate_stats_columns(stats: dict[str, dict[str, np.ndarray]]) -> dict:
    """lerobot's ``aggregate_stats`` over E episodes given as ``{feature: {stat: (E, ...)}}``
    (row e episode e's stat, every episode with every stat): lerobot's
    ``aggregate_feature_stats`` of each feature, fed the rows as they are (its stacking gives
    back these arrays, so the numbers are its own); the per-value shape checks of
    ``aggregate_stats`` are left out."""
    aggregate = compute_stats().aggregate_feature_stats
    out = {}
    for key, columns in stats.items():
        count = len(next(iter(columns.values())))
        out[key] = aggregate([{s: v[e] for s, v in columns.items()} for e in range(count)])
    return out


def _column_episodes_stats(values: np.ndarray, bounds: np.ndarray) -> dict | None:
    """lerobot's ``get_feature_stats(axis=0)`` of each episode ``values[bounds[e]:bounds[e+1]]``
    (every episode ≥ 2 frames): ``{stat: (E, d)}`` ((E, 1) for a (N,) column; count (E, 1)),
    or None where the shortcut cannot promise lerobot's numbers (NaN, inf, a bin step that
    underflows). Same arithmetic as ``RunningQuantileStats`` after one update: its mean is
    np.mean of the episode, its bin edges np.linspace(min - 1e-10, max + 1e-10, 5001)."""
    flat = values.reshape(len(values), -1)
    flat = flat.astype(np.result_type(flat.dtype, np.float32), copy=False)
    if not np.isfinite(flat).all():
        return None
    starts, lengths = bounds[:-1], np.diff(bounds)
    segments = list(zip(starts, bounds[1:], strict=True))
    squares = flat**2
    mean = np.stack([np.mean(flat[a:b], axis=0) for a, b in segments])
    mean_of_squares = np.stack([np.mean(squares[a:b], axis=0) for a, b in segments])
    low, high = np.minimum.reduceat(flat, starts, axis=0), np.maximum.reduceat(flat, starts, axis=0)
    running = compute_stats().RunningQuantileStats()  # lerobot's bin count and quantiles
    edges = _LinspaceEdges(low - 1e-10, high + 1e-10, running._num_quantile_bins)
    if edges.underflows:
        return None
    episode = np.repeat(np.arange(len(starts)), lengths)
    bins = edges.bins_of(flat, episode)
    if bins is None:
        return None
    stats = {
        "min": low,
        "max": high,
        "mean": mean,
        "std": np.sqrt(np.maximum(0, mean_of_squares - mean**2)),
        "count": lengths.reshape(-1, 1),
    }
    keyed = np.sort(episode[:, None] * edges.bins + bins, axis=0)  # sorted within episodes
    for q, key in zip(running._quantile_list, running._quantile_keys, strict=True):
        stats[key] = _episodes_quantile(keyed, starts, lengths, edges, q)
    return stats


class _LinspaceEdges:
    """Bin edge j (0..B) of each episode and dimension, as ``np.linspace(low, high, B + 1)``
    computes it (edge j = j * step + low with step = (high - low) / B, the last = high),
    without building the (B + 1)-long arrays. low, high: (E, d)."""

    def __init__(self, low: np.ndarray, high: np.ndarray, bins: int) -> None:
        self.low, self.high, self.bins = low, high, bins
        delta = high - low
        self.step = delta / bins
        self.underflows = bool(((self.step == 0) & (delta != 0)).any())

    def at(self, j: np.ndarray, episode: np.ndarray, dims: np.ndarray) -> np.ndarray:
        """Edge j[i] of episode[i] and dimension dims[i]."""
        at = (episode, dims)
        return self._edge(j, self.low[at], self.step[at], self.high[at])

    def _edge(
        self, j: np.ndarray, low: np.ndarray, step: np.ndarray, high: np.ndarray
    ) -> np.ndarray:
        return np.where(j == self.bins, high, j.astype(low.dtype) * step + low)

    def bins_of(self, flat: np.ndarray, episode: np.ndarray) -> np.ndarray | None:
        """The bin np.histogram counts each sample in (the last edge j with edge <= value,
        at most B - 1), (N, d); None if the estimate did not settle."""
        low, step, high = self.low[episode], self.step[episode], self.high[episode]

        def edge(j: np.ndarray) -> np.ndarray:
            return self._edge(j, low, step, high)

        with np.errstate(divide="ignore", invalid="ignore"):
            guess = np.floor((flat - low) / np.where(step > 0, step, 1))
        j = np.where(step > 0, np.clip(guess, 0, self.bins), self.bins).astype(np.int64)
        for _ in range(4):
            below = edge(j) > flat
            above = (j < self.bins) & (edge(np.minimum(j + 1, self.bins)) <= flat)
            if not (below.any() or above.any()):
                return np.minimum(j, self.bins - 1)
            j += above.astype(np.int64) - below
        return None


def _episodes_quantile(
    keyed: np.ndarray, starts: np.ndarray, lengths: np.ndarray, edges: _LinspaceEdges, q: float
) -> np.ndarray:
    """Quantile ``q`` of each episode and dimension, (E, d), as lerobot's
    ``_compute_single_quantile`` reads it from the histogram: its bin is that of the
    ceil(q * n)-th smallest sample, interpolated by the share of the bin's samples below the
    target count. keyed: (N, d) episode * B + bin, sorted per column."""
    target = q * lengths.astype(np.float64)  # (E,), q * count as lerobot computes it
    episode = np.arange(len(starts))
    keys = keyed[starts + np.ceil(target).astype(np.int64) - 1]  # (E, d)
    idx = keys - episode[:, None] * edges.bins
    before = np.empty(keys.shape, np.float64)
    in_bin = np.empty(keys.shape, np.float64)
    for i in range(keys.shape[1]):
        left = np.searchsorted(keyed[:, i], keys[:, i], side="left")
        before[:, i] = left - starts
        in_bin[:, i] = np.searchsorted(keyed[:, i], keys[:, i], side="right") - left
    fraction = (target[:, None] - before) / in_bin
    rows, dims = np.broadcast_arrays(episode[:, None], np.arange(keys.shape[1]))
    low = edges.at(idx, rows, dims)
    inside = low + fraction * (edges.at(idx + 1, rows, dims) - low)
    return np.where(idx == 0, edges.low, inside)
