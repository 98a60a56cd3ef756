"""Values the command line parses, shared by every command: episode specs, camera lists."""

from __future__ import annotations

import re

from demoforge.errors import OptionError

_RANGE = re.compile(r"^(\d+)(?:-(\d+))?$")


class SpecError(OptionError):
    """A command-line value that does not parse."""


def parse_episode_spec(spec: str | None) -> list[int] | None:
    """``"0,3,5-9"`` -> ``[0, 3, 5, 6, 7, 8, 9]``; None or empty -> None (all episodes).

    Each part is ``N`` or ``LO-HI`` with ``LO <= HI``, both non-negative integers."""
    if spec is None or not spec.strip():
        return None
    out: set[int] = set()
    for part in spec.split(","):
        part = part.strip()
        match = _RANGE.match(part)
        if not match:
            raise SpecError(f"bad episode spec {spec!r}: {part!r} is not N or LO-HI (e.g. 0,3,5-9)")
        lo = int(match[1])
        hi = int(match[2]) if match[2] is not None else lo
        if hi < lo:
            raise SpecError(f"bad episode spec {spec!r}: range {part!r} ends before it starts")
        out.update(range(lo, hi + 1))
    return sorted(out)


def parse_cameras(text: str) -> tuple[str, ...]:
    return tuple(c.strip() for c in text.split(",") if c.strip())
