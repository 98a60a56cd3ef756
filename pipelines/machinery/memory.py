"""Memory bounds, checked before any work: a pipeline estimates the peak memory of its shards
from its inputs (grid points x frames, image size x batch, episode length) and refuses work
above the budget, ``--max-memory`` (default: half of this machine's RAM), naming the figure
and the option that lowers it."""

from __future__ import annotations

import os
import re

from demoforge.errors import MemoryBudgetError, OptionError
from demoforge.options import Codec, option

DEFAULT_FRACTION = 0.5
_SIZE = re.compile(r"^\s*(\d+(?:\.\d*)?|\.\d+)\s*([kmgt]?)i?b?\s*$", re.IGNORECASE)
_UNITS = {"": 1, "k": 2**10, "m": 2**20, "g": 2**30, "t": 2**40}


def machine_memory() -> int:
    """This machine's RAM in bytes."""
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def parse_memory(text: str | None) -> int | None:
    """``"8G"``, ``"512M"``, ``"1.5GiB"``, ``"2000000000"`` -> bytes; None stays None."""
    if text is None:
        return None
    match = _SIZE.match(text)
    value = float(match[1]) * _UNITS[match[2].lower()] if match else 0.0
    if value < 1:
        raise OptionError(f"--max-memory {text!r}: expected a size such as 8G, 512M or 1.5GiB")
    return int(value)


MAX_MEMORY_HELP = (
    "Memory budget, e.g. 8G: work whose estimated peak is above it is refused before it starts "
    "(default: half of this machine's RAM)."
)
MEMORY = Codec(parse_memory, str, "SIZE")  # bytes on the command line as a size


def max_memory_option() -> int | None:
    """The ``max_memory`` field (bytes; None: half of the machine's RAM) of a config."""
    return option(None, MAX_MEMORY_HELP, codec=MEMORY)


def format_bytes(n: float) -> str:
    for unit, size in (("TiB", 2**40), ("GiB", 2**30), ("MiB", 2**20)):
        if n >= size:
            return f"{n / size:.1f} {unit}"
    return f"{n / 2**10:.1f} KiB"


def budget(max_memory: int | None) -> tuple[int, str]:
    """The budget in bytes and where it comes from."""
    if max_memory is not None:
        return max_memory, "--max-memory"
    total = machine_memory()
    return int(total * DEFAULT_FRACTION), f"half of this machine's {format_bytes(total)}"


def check_memory(needed: float, what: str, lower: str, max_memory: int | None) -> None:
    """Refuse (``MemoryBudgetError``) work whose estimated peak ``needed`` (bytes) is above
    the budget. ``what`` says what needs it, ``lower`` which options lower it."""
    limit, source = budget(max_memory)
    if needed > limit:
        raise MemoryBudgetError(
            f"{what} would need about {format_bytes(needed)} of memory at its peak, above the "
            f"budget of {format_bytes(limit)} ({source}); lower {lower}, or raise --max-memory"
        )
