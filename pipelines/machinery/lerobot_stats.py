"""lerobot's own stats code (``lerobot.datasets.compute_stats``) without lerobot's import cost.

Importing any lerobot module runs ``lerobot/__init__`` and ``lerobot/datasets/__init__``,
which import torch, torchvision and HF ``datasets``: about 5 s of start-up in every spawned
shard worker that only needs ``compute_episode_stats`` and ``aggregate_stats`` on numeric
columns. ``compute_stats()`` returns lerobot's module itself when it is already imported (the
driver), and otherwise executes the installed ``compute_stats.py`` as a private module, with
its three lerobot imports replaced: the two feature-key constants by their values, and the
relative-action processor and image loader (torch-based, not used for numeric features) by
stand-ins that raise. If the installed source no longer has those import lines, the real
module is imported instead. ``tests/test_worker_imports.py`` checks that both give the same
stats and that a shard worker imports neither torch nor lerobot.
"""

from __future__ import annotations

import functools
import importlib.util
import sys
from pathlib import Path
from types import ModuleType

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
    """lerobot's ``compute_stats`` module: the real one when lerobot is imported already, else
    the light copy described in the module docstring (built once per process)."""
    if _MODULE in sys.modules:
        return sys.modules[_MODULE]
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
    return module


def compute_episode_stats(episode_data: dict, features: dict) -> dict:
    """lerobot's ``compute_episode_stats`` (numeric features: arrays (T,) or (T, d))."""
    return compute_stats().compute_episode_stats(episode_data, features)


def aggregate_stats(stats_list: list[dict]) -> dict:
    """lerobot's ``aggregate_stats`` over per-episode (or per-shard) stats."""
    return compute_stats().aggregate_stats(stats_list)
