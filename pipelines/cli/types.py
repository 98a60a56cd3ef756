"""Values the command line parses, shared by every command: episode specs, camera lists (their
codecs live beside the option declarations, in ``demoforge.options``)."""

from __future__ import annotations

from demoforge.errors import OptionError
from demoforge.options import parse_episode_spec, parse_names

__all__ = ["SpecError", "parse_cameras", "parse_episode_spec"]


class SpecError(OptionError):
    """A command-line value that does not parse."""


def parse_cameras(text: str) -> tuple[str, ...]:
    return parse_names(text)
