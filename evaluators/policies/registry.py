"""Policy specs -> policy objects. A new adapter is one module plus one entry in ``ADAPTERS``;
CLI help and error messages list ``ADAPTERS``.

Specs: ``expert``, ``zero``, ``random``, ``replay:DATASET[:EPISODE]``, ``lerobot:PATH``,
``python:module:factory`` (a user's own policy, imported only when named).

Reading datasets is pipelines' job: ``make_policy`` takes the reader a ``replay:`` policy
needs (``read_episode(dataset, episode) -> RecordedEpisode``); ``pipelines.machinery.policy_io``
passes it.
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from demoforge.errors import DemoforgeError
from demoforge.evaluators.policies.base import Policy, missing_methods
from demoforge.evaluators.policies.replay import RecordedEpisode
from demoforge.registry import Registry

EpisodeReader = Callable[[Path, int], RecordedEpisode]
# set by ``--trust-remote-code`` so that worker processes, which build their own policy, see it
TRUST_REMOTE_CODE_ENV = "DEMOFORGE_TRUST_REMOTE_CODE"


class PolicySpecError(DemoforgeError, ValueError):
    """A policy spec that names no known adapter, or whose target cannot be loaded."""


@dataclass(frozen=True)
class LoadOptions:
    read_episode: EpisodeReader | None = None
    trust_remote_code: bool = False


@dataclass(frozen=True)
class Adapter:
    usage: str  # the spec as the user writes it
    build: Callable[[str, LoadOptions], Policy]


def _expert(arg: str, options: LoadOptions) -> Policy:
    from demoforge.evaluators.policies.expert import DoorExpert

    return DoorExpert()


def _zero(arg: str, options: LoadOptions) -> Policy:
    from demoforge.evaluators.policies.baselines import ZeroPolicy

    return ZeroPolicy()


def _random(arg: str, options: LoadOptions) -> Policy:
    from demoforge.evaluators.policies.baselines import RandomPolicy

    return RandomPolicy()


def _replay(arg: str, options: LoadOptions) -> Policy:
    from demoforge.evaluators.policies.replay import ReplayPolicy

    dataset, _, episode = (
        arg.rpartition(":") if arg.rsplit(":", 1)[-1].isdigit() else (arg, "", "0")
    )
    if not dataset:
        raise PolicySpecError("replay needs a dataset: replay:DATASET[:EPISODE]")
    if options.read_episode is None:
        raise PolicySpecError(
            "replay:DATASET needs a dataset reader: build it with "
            "demoforge.pipelines.machinery.policy_io.make_policy"
        )
    return ReplayPolicy(options.read_episode(Path(dataset), int(episode or 0)))


def _lerobot(arg: str, options: LoadOptions) -> Policy:
    from demoforge.evaluators.policies.lerobot_policy import LeRobotPolicy

    if not arg:
        raise PolicySpecError("lerobot needs a checkpoint folder: lerobot:PATH")
    return LeRobotPolicy(Path(arg), trust_remote_code=options.trust_remote_code)


def _python(arg: str, options: LoadOptions) -> Policy:
    module_name, _, factory_name = arg.rpartition(":")
    if not module_name or not factory_name:
        raise PolicySpecError(f"python policies are named python:module:factory, got python:{arg}")
    try:
        factory = getattr(importlib.import_module(module_name), factory_name)
    except (ImportError, AttributeError) as exc:
        raise PolicySpecError(f"cannot load python:{arg}: {exc}") from exc
    policy = factory()
    missing = missing_methods(policy)
    if missing:
        raise PolicySpecError(f"python:{arg} returned an object without {', '.join(missing)}()")
    if not isinstance(getattr(policy, "name", None), str):
        policy.name = f"python:{arg}"
    return policy


ADAPTERS: Registry[Adapter] = Registry("policy", error=PolicySpecError)
ADAPTERS.add("expert", Adapter("expert", _expert), "the scripted door opener (reads the simulator)")
ADAPTERS.add("zero", Adapter("zero", _zero), "always the zero action")
ADAPTERS.add("random", Adapter("random", _random), "uniform actions in [-1, 1]")
ADAPTERS.add(
    "replay", Adapter("replay:DATASET[:EPISODE]", _replay), "open-loop replay of a recorded episode"
)
ADAPTERS.add("lerobot", Adapter("lerobot:PATH", _lerobot), "a LeRobot checkpoint folder")
ADAPTERS.add(
    "python", Adapter("python:module:factory", _python), "your own object with reset() and act()"
)


def spec_usage() -> str:
    """Every spec form, comma-separated, for help texts and errors."""
    return ", ".join(a.usage for a in ADAPTERS.values())


def make_policy(
    spec: str, read_episode: EpisodeReader | None = None, trust_remote_code: bool = False
) -> Policy:
    """The policy a spec names (see module docstring). ``trust_remote_code`` (or the
    ``DEMOFORGE_TRUST_REMOTE_CODE=1`` environment variable) lets a LeRobot checkpoint's
    processor name module paths to import."""
    kind, _, arg = spec.partition(":")
    if kind not in ADAPTERS:
        raise PolicySpecError(f"unknown policy {spec!r}; use one of: {spec_usage()}")
    trust = trust_remote_code or os.environ.get(TRUST_REMOTE_CODE_ENV) == "1"
    return ADAPTERS[kind].build(arg, LoadOptions(read_episode, trust))
