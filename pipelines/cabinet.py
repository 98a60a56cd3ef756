"""The two-door cabinet end to end, as one call the demo can make for its cabinet row:
collect scripted-expert episodes with ``--env cabinet``, augment them with handle features,
and check the target door augment picked against each episode's own (``ep_meta``).

    result = cabinet_stage(out_dir, episodes=6, executor=executor)
    stages.done("cabinet", result.augmented, result.figure())
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from demoforge.evaluators.sim_env import CabinetEnvConfig
from demoforge.pipelines.augment import AugmentConfig, augment
from demoforge.pipelines.collect import CollectConfig, collect
from demoforge.pipelines.machinery.extras import read_episode_meta
from demoforge.pipelines.machinery.shards import ExecutorConfig


@dataclass
class CabinetResult:
    """What the cabinet stage made and measured.

    successes / seeds: expert episodes that opened their target door (openness >= 0.9) /
    episodes run; target_matches / episodes: augmented episodes whose target door (chosen by
    augment's rule from the replayed states) is the episode's own ``target_door_joint``.
    """

    dataset: Path
    augmented: Path
    successes: int
    seeds: int
    target_matches: int
    episodes: int
    target_rules: dict[str, int]

    def figure(self) -> str:
        """``"expert 6/6 target doors opened; augment picked the target door in 6/6"``."""
        return (
            f"expert {self.successes}/{self.seeds} target doors opened; augment picked the "
            f"target door in {self.target_matches}/{self.episodes}"
        )


def cabinet_stage(
    out: Path,
    episodes: int = 6,
    seed: int = 0,
    executor: ExecutorConfig | None = None,
    cameras: tuple[str, ...] = (),
    image_size: int = 64,
    placement: str = "default",
) -> CabinetResult:
    """Collect ``episodes`` cabinet episodes (seeds ``seed``...) into ``out/cabinet_demo``,
    augment them into ``out/cabinet_demo_handles`` (27-d state) and compare target doors.
    No cameras by default: a state-only dataset is fast on 2 cores."""
    executor = executor or ExecutorConfig()
    collected = collect(
        CollectConfig(
            out=Path(out) / "cabinet_demo",
            episodes=episodes,
            seed=seed,
            env=CabinetEnvConfig(cameras=cameras, image_size=image_size, placement=placement),
            executor=executor,
        )
    )
    report = augment(
        AugmentConfig(
            source=collected.out,
            out=Path(out) / "cabinet_demo_handles",
            concat_state=True,
            executor=executor,
        )
    )
    matches, rules = 0, {}
    for record in report.records:
        meta = read_episode_meta(collected.out / "extras", record["episode_index"])
        matches += record["target_door"] == meta["target_door_joint"]
        rules[record["target_rule"]] = rules.get(record["target_rule"], 0) + 1
    return CabinetResult(
        dataset=collected.out,
        augmented=report.out,
        successes=collected.successes,
        seeds=collected.attempted,
        target_matches=matches,
        episodes=len(report.records),
        target_rules=rules,
    )
