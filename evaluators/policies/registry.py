"""Policy specs -> policy objects. A new adapter is one module plus one entry here.

Specs: ``expert``, ``zero``, ``random``, ``replay:DATASET[:EPISODE]``, ``lerobot:PATH``,
``python:module:factory`` (a user's own policy, imported only when named).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from pathlib import Path


class PolicySpecError(ValueError):
    """A policy spec that names no known adapter, or whose target cannot be loaded."""


def _expert(arg: str):
    from evaluators.policies.expert import DoorExpert

    return DoorExpert()


def _zero(arg: str):
    from evaluators.policies.baselines import ZeroPolicy

    return ZeroPolicy()


def _random(arg: str):
    from evaluators.policies.baselines import RandomPolicy

    return RandomPolicy()


def _replay(arg: str):
    from evaluators.policies.replay import ReplayPolicy

    dataset, _, episode = (
        arg.rpartition(":") if arg.rsplit(":", 1)[-1].isdigit() else (arg, "", "0")
    )
    if not dataset:
        raise PolicySpecError("replay needs a dataset: replay:DATASET[:EPISODE]")
    return ReplayPolicy(Path(dataset), int(episode or 0))


def _lerobot(arg: str):
    from evaluators.policies.lerobot_policy import LeRobotPolicy

    if not arg:
        raise PolicySpecError("lerobot needs a checkpoint folder: lerobot:PATH")
    return LeRobotPolicy(Path(arg))


def _python(arg: str):
    module_name, _, factory_name = arg.rpartition(":")
    if not module_name or not factory_name:
        raise PolicySpecError(f"python policies are named python:module:factory, got python:{arg}")
    try:
        factory = getattr(importlib.import_module(module_name), factory_name)
    except (ImportError, AttributeError) as exc:
        raise PolicySpecError(f"cannot load python:{arg}: {exc}") from exc
    policy = factory()
    for method in ("reset", "act"):
        if not callable(getattr(policy, method, None)):
            raise PolicySpecError(f"python:{arg} returned an object without {method}()")
    if not hasattr(policy, "name"):
        policy.name = f"python:{arg}"
    return policy


ADAPTERS: dict[str, Callable[[str], object]] = {
    "expert": _expert,
    "zero": _zero,
    "random": _random,
    "replay": _replay,
    "lerobot": _lerobot,
    "python": _python,
}


def make_policy(spec: str):
    """The policy a spec names (see module docstring)."""
    kind, _, arg = spec.partition(":")
    if kind not in ADAPTERS:
        raise PolicySpecError(
            f"unknown policy {spec!r}; use one of: expert, zero, random, "
            "replay:DATASET[:EPISODE], lerobot:PATH, python:module:factory"
        )
    return ADAPTERS[kind](arg)
