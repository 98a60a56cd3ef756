"""What policies need from datasets, read here (``evaluators`` never reads datasets): the
recorded episode a ``replay:`` policy plays, and ``make_policy`` with these readers."""

from __future__ import annotations

from pathlib import Path

from demoforge.evaluators.policies.registry import make_policy as _make_policy
from demoforge.evaluators.policies.replay import RecordedEpisode
from demoforge.pipelines.machinery.dataset_io import DatasetError, open_dataset


def read_recorded_episode(dataset: Path, episode: int) -> RecordedEpisode:
    """The actions, saved states and model XML of one episode of ``dataset``."""
    from demoforge.extractors.scene import read_model_xml

    view = open_dataset(dataset)
    if "action" not in view.features:
        raise DatasetError(f"{dataset}: no action column: a replay needs recorded actions")
    extras = view.extras(episode)
    return RecordedEpisode(
        dataset=str(dataset),
        episode=episode,
        actions=view.column(episode, "action"),
        states=extras.states,
        model_xml=read_model_xml(extras.model_path),
    )


def policy_paths(spec: str) -> list[Path]:
    """The paths a policy spec reads: a ``lerobot:PATH`` checkpoint, a ``replay:`` dataset."""
    kind, _, arg = spec.partition(":")
    if kind == "replay" and arg.rsplit(":", 1)[-1].isdigit():
        arg = arg.rpartition(":")[0]
    return [Path(arg)] if kind in ("lerobot", "replay") and arg else []


def make_policy(spec: str, trust_remote_code: bool = False):
    """The policy ``spec`` names, with pipelines' dataset readers."""
    return _make_policy(
        spec, read_episode=read_recorded_episode, trust_remote_code=trust_remote_code
    )
