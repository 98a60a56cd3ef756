"""The one per-process cache: compiled MuJoCo models, dataset views, IDMs, simulator envs and
policies each keep theirs in a ``BoundedCache``. One rule for all: values are keyed by what
they are made from (a content digest where the content can change under the same path: model
XML, weights), and the least recently used one is dropped beyond ``size`` (``on_evict`` closes
what holds resources, such as an env)."""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from collections.abc import Callable, Hashable


def digest(*parts: object) -> str:
    """A short blake2b digest of ``parts`` (bytes as they are, anything else by ``repr``)."""
    h = hashlib.blake2b(digest_size=16)
    for part in parts:
        h.update(part if isinstance(part, bytes) else repr(part).encode())
    return h.hexdigest()


class BoundedCache[K: Hashable, V]:
    """Values by key, made on first use, least recently used dropped beyond ``size``."""

    def __init__(self, size: int, on_evict: Callable[[V], None] | None = None) -> None:
        self.size, self.on_evict = size, on_evict
        self.values: OrderedDict[K, V] = OrderedDict()
        self.hits = self.misses = 0

    def get(self, key: K, make: Callable[[], V]) -> V:
        if key in self.values:
            self.hits += 1
            self.values.move_to_end(key)
            return self.values[key]
        self.misses += 1
        value = self.values[key] = make()
        while len(self.values) > self.size:
            self._evict(next(iter(self.values)))
        return value

    def drop(self, key: K) -> None:
        """Forget ``key`` (``on_evict`` runs on its value), e.g. to rebuild a broken env."""
        if key in self.values:
            self._evict(key)

    def clear(self) -> None:
        for key in list(self.values):
            self._evict(key)
        self.hits = self.misses = 0

    def __getitem__(self, key: K) -> V:
        return self.values[key]

    def __contains__(self, key: object) -> bool:
        return key in self.values

    def __len__(self) -> int:
        return len(self.values)

    def _evict(self, key: K) -> None:
        value = self.values.pop(key)
        if self.on_evict is not None:
            self.on_evict(value)
