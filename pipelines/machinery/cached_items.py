"""lerobot-train with the items of a state-only dataset kept in memory.

LeRobot's ``LeRobotDataset`` fetches every item, and each delta-timestamp window in it, through
the Hugging Face ``datasets`` Arrow path, which builds a new ``datasets.Dataset`` (and deep-copies
its features) on every query: 6-9 ms an item, some 85% of a small ACT's training step on one
CPU thread. A state-only dataset (no video, no image columns) fits in memory as one tensor per
key, so every item is computed once, before training, by LeRobot's own ``get_item`` reading
from the dataset's columns converted once (``ColumnRows``), and then served from those tensors.
The training sees exactly the items LeRobot would give it, in the order its sampler draws them.

Run as ``python -m pipelines.machinery.cached_items <lerobot-train arguments>``.
"""

from __future__ import annotations

import logging

import torch

MAX_CACHE_BYTES = 1 << 30  # above this the dataset is read the plain LeRobot way


class ColumnRows:
    """A torch-formatted ``datasets.Dataset`` read whole once, indexed as LeRobot's reader
    indexes it: ``rows[i]`` the row dict, ``rows[key][indices]`` the list of the column's
    values at those rows. Each value is converted by the dataset's own transform, as a row
    read from the Arrow table would be."""

    def __init__(self, arrow) -> None:
        self._columns: dict[str, list] = arrow[:]
        self._length = len(arrow)

    def __len__(self) -> int:
        return self._length

    def __getitem__(self, key):
        if isinstance(key, str):
            return _ColumnValues(self._columns[key])
        return {name: values[key] for name, values in self._columns.items()}


class _ColumnValues:
    def __init__(self, values: list) -> None:
        self._values = values

    def __getitem__(self, indices: list[int]) -> list:
        return [self._values[i] for i in indices]


class ItemCache(torch.utils.data.Dataset):
    """A LeRobot dataset whose items are all computed when it is made, then served from one
    tensor per key.

    ``dataset[i]``: LeRobot's item ``i`` (a dict of tensors and strings); a tensor value of
    shape S is stored in a (len(dataset), *S) tensor of its dtype, any other value in a list.
    Every other attribute is the wrapped dataset's.
    """

    def __init__(self, dataset) -> None:
        self.dataset = dataset
        self._tensors: dict[str, torch.Tensor] = {}
        self._others: dict[str, list] = {}
        reader = dataset.reader
        arrow = reader.hf_dataset
        reader.hf_dataset = ColumnRows(arrow)  # LeRobot's get_item, without a query per row
        try:
            for idx in range(len(dataset)):
                self._store(idx, reader.get_item(idx))
        finally:
            reader.hf_dataset = arrow

    def __len__(self) -> int:
        return len(self.dataset)

    def __getattr__(self, name: str):
        if name == "dataset":  # not yet set (unpickling): never recurse
            raise AttributeError(name)
        return getattr(self.dataset, name)

    def __getitem__(self, idx: int) -> dict:
        item = {key: values[idx] for key, values in self._tensors.items()}
        item.update((key, values[idx]) for key, values in self._others.items())
        return item

    def _store(self, idx: int, item: dict) -> None:
        if not self._tensors and not self._others:
            for key, value in item.items():
                if isinstance(value, torch.Tensor):
                    self._tensors[key] = torch.empty((len(self), *value.shape), dtype=value.dtype)
                else:
                    self._others[key] = [None] * len(self)
        if set(item) != set(self._tensors) | set(self._others):
            raise ValueError(f"item {idx} has keys {sorted(item)}, unlike the items before it")
        for key, values in self._tensors.items():
            values[idx] = item[key]
        for key, values in self._others.items():
            values[idx] = item[key]


def item_bytes(item: dict) -> int:
    """Bytes the tensors of one item take (strings and other values not counted)."""
    return sum(v.numel() * v.element_size() for v in item.values() if isinstance(v, torch.Tensor))


def cache_items(dataset, max_bytes: int = MAX_CACHE_BYTES):
    """``dataset`` wrapped in an ``ItemCache`` when it is a state-only LeRobot dataset whose
    items fit in ``max_bytes``; otherwise ``dataset`` itself."""
    meta = getattr(dataset, "meta", None)
    if meta is None or meta.camera_keys or len(dataset) == 0:
        return dataset
    first = dataset[0]
    needed = item_bytes(first) * len(dataset)
    if needed > max_bytes:
        logging.info(f"items need {needed / 2**20:.0f} MiB, over the cache limit: not cached")
        return dataset
    logging.info(f"items cached in memory: {needed / 2**20:.1f} MiB")
    return ItemCache(dataset)


def main() -> None:
    """lerobot-train's own ``main``, its training dataset wrapped by ``cache_items``."""
    from lerobot.scripts import lerobot_train

    make_datasets = lerobot_train.make_train_eval_datasets

    def make_cached_datasets(cfg):
        train, evaluation = make_datasets(cfg)
        return cache_items(train), evaluation

    lerobot_train.make_train_eval_datasets = make_cached_datasets
    lerobot_train.main()


if __name__ == "__main__":
    main()
