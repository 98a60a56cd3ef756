"""One registry style for every plug-in kind: feature sources, tracker backends, policies,
success criteria, executors and envs.

A registry maps a name to a value (a factory, a class, a record) and the entry's one-line doc.
It reads as a mapping (``name in REGISTRY``, ``REGISTRY[name]``, ``list(REGISTRY)``), and gives
what the command line and the docs need from it: the choices (``names``), a typed error that
lists them (``get``), and the entries with their docs (``describe``, ``markdown``). Adding a
plug-in is one ``add`` call next to its module's code.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass

from demoforge.errors import OptionError


@dataclass(frozen=True)
class Entry[T]:
    name: str
    value: T
    doc: str


class Registry[T](Mapping[str, T]):
    """Named plug-ins of one ``kind`` (``"feature source"``), in registration order."""

    def __init__(self, kind: str, error: type[Exception] = OptionError):
        self.kind, self._error = kind, error
        self._entries: dict[str, Entry[T]] = {}

    def add(self, name: str, value: T, doc: str) -> T:
        """Register ``value`` under ``name`` (a name registered twice is a bug)."""
        if name in self._entries:
            raise KeyError(f"{self.kind} {name!r} is registered twice")
        self._entries[name] = Entry(name, value, doc)
        return value

    def remove(self, name: str) -> None:
        """Unregister ``name`` (a plug-in unloaded, a test's entry removed)."""
        del self._entries[name]

    def get(self, name: str) -> T:  # type: ignore[override]
        """The value of ``name``; an unknown name is an error that lists the known ones."""
        if name not in self._entries:
            raise self._error(f"unknown {self.kind} {name!r}; choose one of: {self.choices()}")
        return self._entries[name].value

    def names(self) -> tuple[str, ...]:
        return tuple(self._entries)

    def choices(self) -> str:
        return ", ".join(self._entries)

    def describe(self) -> str:
        """``"name: doc; name: doc"``, for help texts."""
        return "; ".join(f"{e.name}: {e.doc}" for e in self._entries.values())

    def markdown(self) -> str:
        """A bullet list of the entries, for the docs."""
        return "\n".join(f"- `{e.name}`: {e.doc}" for e in self._entries.values())

    def __getitem__(self, name: str) -> T:
        return self._entries[name].value

    def __iter__(self) -> Iterator[str]:
        return iter(self._entries)

    def __len__(self) -> int:
        return len(self._entries)
