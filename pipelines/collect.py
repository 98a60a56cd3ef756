"""``demoforge collect``: scripted-expert demonstrations of robosuite's Door task, recorded as
a LeRobot v3.0 dataset with RoboCasa-style ``extras/`` (saved states, model, episode meta)."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from data_cards.card import CardMeta, FeatureDoc, ProvenanceStep, command_line, tool_versions
from evaluators.rollout import SUCCESS_OPENNESS, Rollout, run_episode
from evaluators.sim_env import ACTION_NAMES, ACTION_UNITS, STATE_NAMES, STATE_UNITS, DoorEnvConfig
from pipelines.atomic import atomic_output_dir
from pipelines.cards import write_card
from pipelines.dataset_io import write_dataset
from pipelines.extras import write_dataset_meta, write_episode_extras
from pipelines.parallel import map_ordered

TASK = "open the door"
ROBOT_TYPE = "panda"


@dataclass
class CollectConfig:
    out: Path
    episodes: int = 20
    seed: int = 0
    max_steps: int = 300
    settle_steps: int = 10
    workers: int = 1
    env: DoorEnvConfig = field(default_factory=DoorEnvConfig)

    def episode_seeds(self) -> list[int]:
        return [self.seed + i for i in range(self.episodes)]


@dataclass
class CollectReport:
    out: Path
    episodes: int
    frames: int
    successes: int

    @property
    def success_rate(self) -> float:
        return self.successes / max(self.episodes, 1)


def dataset_features(cfg: DoorEnvConfig) -> dict[str, dict]:
    """The LeRobot feature spec of a collected Door dataset."""
    features = {
        "observation.state": {
            "dtype": "float32",
            "shape": (len(STATE_NAMES),),
            "names": STATE_NAMES,
        },
        "action": {"dtype": "float32", "shape": (len(ACTION_NAMES),), "names": ACTION_NAMES},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": ["reward"]},
        "next.done": {"dtype": "bool", "shape": (1,), "names": ["done"]},
        "next.success": {"dtype": "bool", "shape": (1,), "names": ["success"]},
    }
    for cam in cfg.cameras:
        features[f"observation.images.{cam}"] = {
            "dtype": "video",
            "shape": (cfg.image_size, cfg.image_size, 3),
            "names": ["height", "width", "channels"],
        }
    return features


def rollout_frames(rollout: Rollout, cfg: DoorEnvConfig) -> list[dict]:
    """LeRobot frames (one dict per step) of a rollout."""
    frames = []
    last = rollout.steps - 1
    for t in range(rollout.steps):
        frame = {
            "observation.state": rollout.proprio[t],
            "action": rollout.actions[t],
            "next.reward": np.array([rollout.rewards[t]], dtype=np.float32),
            "next.done": np.array([t == last]),
            "next.success": np.array([rollout.env_success[t]]),
        }
        for cam in cfg.cameras:
            frame[f"observation.images.{cam}"] = rollout.images[cam][t]
        frames.append(frame)
    return frames


_WORKER_ENVS: dict[DoorEnvConfig, object] = {}


def _collect_one(args: tuple[DoorEnvConfig, int, int, int]) -> Rollout:
    """Worker entry point: one expert episode (the env is built once per process)."""
    from evaluators.policies.expert import DoorExpert
    from evaluators.sim_env import make_door_env

    env_cfg, seed, max_steps, settle_steps = args
    if env_cfg not in _WORKER_ENVS:
        _WORKER_ENVS[env_cfg] = make_door_env(env_cfg)
    return run_episode(_WORKER_ENVS[env_cfg], env_cfg, DoorExpert(), seed, max_steps, settle_steps)


def iter_rollouts(cfg: CollectConfig) -> Iterator[Rollout]:
    """Expert rollouts for every episode seed, in seed order, over ``cfg.workers`` processes."""
    jobs = [(cfg.env, seed, cfg.max_steps, cfg.settle_steps) for seed in cfg.episode_seeds()]
    yield from map_ordered(_collect_one, jobs, cfg.workers)


def episode_meta(rollout: Rollout, index: int) -> dict:
    return {
        "episode_index": index,
        "seed": rollout.seed,
        "door_placement": rollout.placement,
        "success": rollout.success,
        "env_success": bool(rollout.env_success[-1]),
        "final_door_openness": float(rollout.openness[-1]),
        "max_door_openness": float(rollout.openness.max()),
        "steps": rollout.steps,
        "task": TASK,
    }


def card_meta(cfg: CollectConfig, report: CollectReport) -> CardMeta:
    docs = {
        "observation.state": FeatureDoc(
            STATE_UNITS, "Panda proprioception: eef pos, eef quat, gripper qpos, joint pos"
        ),
        "action": FeatureDoc(
            ACTION_UNITS, "scripted expert's command to robosuite's OSC_POSE delta controller"
        ),
        "next.reward": FeatureDoc(
            "", "robosuite Door reward after the step (sparse: 1 when the hinge > 0.3 rad)"
        ),
        "next.done": FeatureDoc("", "true on the last frame of the episode"),
        "next.success": FeatureDoc("", "robosuite's own success (hinge > 0.3 rad) after the step"),
    }
    for cam in cfg.env.cameras:
        docs[f"observation.images.{cam}"] = FeatureDoc(
            "RGB uint8", f"robosuite camera '{cam}', upright"
        )
    return CardMeta(
        title="demoforge Door demonstrations",
        description=(
            "Scripted-expert demonstrations of robosuite's Door task (Panda arm, OSC_POSE delta "
            "control at 20 Hz), with the door placement randomised per episode seed. The simulator "
            "states of every frame are saved in RoboCasa's `extras/` layout, so features can be "
            "added later by replaying them (`demoforge augment`)."
        ),
        feature_docs=docs,
        conventions=[
            "Positions are world-frame metres; quaternions are xyzw as robosuite reports them.",
            "`extras/episode_XXXXXX/states.npz['states']` is (T+1, 1+nq+nv) = [time, qpos, qvel]; "
            "row t is the state before frame t's action, the last row the state after the last action.",
            f"An episode succeeds when robosuite's success holds and door openness >= {SUCCESS_OPENNESS} "
            "of the hinge range at its last frame; episodes end 10 frames after success or at max steps.",
        ],
        limitations=[
            "Simulation only; one door model (robosuite Door), one robot (Panda).",
            "The expert reads the handle and hinge from the simulator (privileged information).",
        ],
        summary_extra={
            "expert success rate": f"{report.success_rate:.1%} ({report.successes}/{report.episodes})"
        },
        provenance=[
            ProvenanceStep(
                step="collect",
                command=command_line(),
                parameters={
                    "episodes": cfg.episodes,
                    "seed": cfg.seed,
                    "max_steps": cfg.max_steps,
                    "env": cfg.env.to_dict(),
                },
                figures={"expert success rate": round(report.success_rate, 4)},
            )
        ],
    )


def collect(
    cfg: CollectConfig, on_episode: Callable[[Rollout], None] | None = None
) -> CollectReport:
    """Collect ``cfg.episodes`` expert episodes into ``cfg.out`` (written aside, then renamed)."""
    report = CollectReport(out=Path(cfg.out), episodes=0, frames=0, successes=0)
    with atomic_output_dir(Path(cfg.out)) as tmp:
        extras = tmp / "extras"

        def episodes() -> Iterator[tuple[list[dict], str]]:
            for index, rollout in enumerate(iter_rollouts(cfg)):
                write_episode_extras(
                    extras, index, rollout.states, rollout.model_xml, episode_meta(rollout, index)
                )
                report.episodes += 1
                report.frames += rollout.steps
                report.successes += int(rollout.success)
                if on_episode:
                    on_episode(rollout)
                yield rollout_frames(rollout, cfg.env), TASK

        write_dataset(
            tmp,
            fps=cfg.env.control_freq,
            features=dataset_features(cfg.env),
            robot_type=ROBOT_TYPE,
            episodes=episodes(),
        )
        write_dataset_meta(
            extras,
            {
                "env_name": cfg.env.env_name,
                "env_kwargs": cfg.env.to_dict(),
                "controller": "robosuite BASIC composite, right arm OSC_POSE (delta, base frame)",
                "versions": tool_versions(),
                "state_layout": "[time, qpos, qvel]",
            },
        )
        write_card(tmp, card_meta(cfg, report))
    return report
