"""``demoforge collect``: scripted-expert demonstrations of robosuite's Door task or the
two-door cabinet (``--env cabinet``), recorded as a LeRobot v3.0 dataset with RoboCasa-style
``extras/`` (saved states, model, episode meta)."""

from __future__ import annotations

import json
import logging
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from demoforge.cache import BoundedCache
from demoforge.data_cards.card import CardMeta, FeatureDoc, ProvenanceStep, tool_versions
from demoforge.evaluators.rollout import SUCCESS_OPENNESS, Rollout, run_episode
from demoforge.evaluators.sim_env import (
    ACTION_NAMES,
    ACTION_UNITS,
    ENV_CONFIGS,
    STATE_NAMES,
    STATE_UNITS,
    DoorEnvConfig,
    env_key,
)
from demoforge.options import command_line, option, options_fingerprint, output_path
from demoforge.pipelines.cards import write_card
from demoforge.pipelines.machinery.dataset_io import (
    DatasetError,
    open_dataset,
    read_video_frames,
    write_dataset,
)
from demoforge.pipelines.machinery.extras import (
    episode_dir,
    write_dataset_meta,
    write_episode_extras,
)
from demoforge.pipelines.machinery.guard import check_outputs, guarded
from demoforge.pipelines.machinery.merge import merge_frame_shards
from demoforge.pipelines.machinery.shards import (
    ExecutorConfig,
    Shard,
    default_shard_size,
    plan_shards,
    resume_option,
    run_sharded,
    shard_size_option,
)

LOG = logging.getLogger(__name__)
TASK = "open the door"
ROBOT_TYPE = "panda"
# per task: card title, description, the reward / success docs, the model limitation
_TASK_TEXTS: dict[str, dict[str, str]] = {
    "door": {
        "title": "demoforge Door demonstrations",
        "task": "robosuite's Door task",
        "reward": "robosuite Door reward after the step (sparse: 1 when the hinge > 0.3 rad)",
        "success": "robosuite's own success (hinge > 0.3 rad) after the step",
        "model": "one door model (robosuite Door)",
    },
    "cabinet": {
        "title": "demoforge two-door cabinet demonstrations",
        "task": "a two-door hinge cabinet named as RoboCasa's HingeCabinet (target door drawn "
        "per episode: ep_meta `lang`, `fixture_refs.fxtr`, `target_door_joint`)",
        "reward": "sparse: 1 when the target door is open to >= 0.9 of its hinge range",
        "success": "the env's success (target door open >= 0.9 of its range) after the step",
        "model": "one cabinet model (demoforge's HingeCabinet-like MJCF, not RoboCasa's own)",
    },
}


@dataclass
class CollectConfig:
    out: Path = output_path(help="Output dataset folder (must not exist).")
    episodes: int = option(20, "Number of episodes (one seed each).", minimum=1)
    seed: int = option(0, "Seed of the first episode; episode i uses seed + i.")
    max_steps: int = option(300, "Frames per episode at most.", minimum=1)
    settle_steps: int = option(
        10, "Frames recorded after success before the episode ends.", minimum=1
    )
    env: DoorEnvConfig = option(
        default_factory=DoorEnvConfig,
        help="Simulation task: door (robosuite Door) or cabinet (two-door cabinet).",
        variants=ENV_CONFIGS,
    )
    executor: ExecutorConfig = field(default_factory=ExecutorConfig)
    resume: bool = resume_option()
    shard_size: int | None = shard_size_option()
    action_free: bool = option(
        False, "Drop the action column; true actions go to ground_truth/ for scoring."
    )
    drop_failed: bool = option(
        False,
        "Leave failed expert episodes out of the dataset (kept by default; the card counts "
        "them either way). Seeds stay those of the episodes' ep_meta.",
        off_flag="keep_failed",
    )
    action_noise: float = option(
        0.0,
        "Std of Gaussian noise added to the expert's arm actions (action units, not the "
        "gripper), drawn from each episode's seed (DART): the closed-loop expert corrects the "
        "drift, so the data holds off-path states and the actions back. The recorded action is "
        "the executed one (clipped to [-1, 1]). 0: the clean expert.",
        minimum=0.0,
    )

    def episode_seeds(self) -> list[int]:
        return [self.seed + i for i in range(self.episodes)]


@dataclass
class CollectReport:
    out: Path
    episodes: int
    frames: int
    successes: int
    skipped: bool = False
    dropped: int = 0  # failed episodes left out (--drop-failed)

    @property
    def attempted(self) -> int:
        return self.episodes + self.dropped

    @property
    def success_rate(self) -> float:
        return self.successes / max(self.attempted, 1)

    def describe(self) -> str:
        """``"expert success 91.7% (55/60), 5 failed episodes dropped"``."""
        failed = self.attempted - self.successes
        kept = (
            f"{self.dropped} failed episodes dropped"
            if self.dropped
            else (f"{failed} failed episodes kept" if failed else "no failed episode")
        )
        return f"expert success {self.success_rate:.1%} ({self.successes}/{self.attempted}), {kept}"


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


# per process: the env of a config is built once
_WORKER_ENVS: BoundedCache = BoundedCache(2, on_evict=lambda env: env.close())


def expert_rollout(
    env_cfg: DoorEnvConfig,
    seed: int,
    max_steps: int,
    settle_steps: int,
    fresh_env: bool = False,
    action_noise: float = 0.0,
) -> Rollout:
    """One scripted-expert episode with ``seed`` (on a newly built env if ``fresh_env``);
    ``action_noise`` > 0: Gaussian noise of that std on its executed arm actions, drawn from
    ``seed`` (``evaluators.policies.noise``)."""
    from demoforge.evaluators.policies.expert import DoorExpert
    from demoforge.evaluators.policies.noise import NoisyActions
    from demoforge.evaluators.sim_env import make_door_env

    def make():
        # A soft reset re-samples the door pose into the same model: states, frames and model
        # XML equal a hard reset's (measured), without rebuilding the model and its renderer
        # (~0.7 s an episode). Visual shifts edit the model, so they keep the hard reset.
        return make_door_env(env_cfg, soft_reset=env_cfg.visual_shift == "none")

    if fresh_env:
        _WORKER_ENVS.drop(env_cfg)
    env = _WORKER_ENVS.get(env_cfg, make)
    policy = DoorExpert()
    if action_noise > 0:
        policy = NoisyActions(policy, action_noise, seed)
    return run_episode(env, env_cfg, policy, seed, max_steps, settle_steps)


def collect_shard(cfg: CollectConfig, shard: Shard, shard_dir: Path) -> dict:
    """Worker: the expert episodes of the shard's seeds as a small v3.0 dataset (episodes
    0..k-1, videos encoded by lerobot's writer) with their extras. Each video is decoded
    back and compared with the rendered frames. A mismatch (a corrupt render or encode) is
    redone once from a new env and renderer with a single-threaded encoder, then an error."""
    problem, recorded = None, []
    for attempt in range(2):
        recorded = [  # a retry builds the env anew once, before its first episode
            expert_rollout(
                cfg.env,
                seed,
                cfg.max_steps,
                cfg.settle_steps,
                fresh_env=attempt > 0 and i == 0,
                action_noise=cfg.action_noise,
            )
            for i, seed in enumerate(shard.items)
        ]
        rollouts = [r for r in recorded if r.success or not cfg.drop_failed]
        if not rollouts:
            break
        _write_shard(cfg, rollouts, shard_dir, encoder_threads=1 if attempt else None)
        problem = video_problem(shard_dir / "dataset", rollouts)
        if problem is None:
            break
        LOG.warning("%s; recording the shard's episodes again", problem)
    else:
        raise DatasetError(f"{problem} (after recording and encoding again)")
    return {
        "episodes": len(rollouts),
        "frames": int(sum(r.steps for r in rollouts)),
        "successes": int(sum(r.success for r in recorded)),
        "dropped": len(recorded) - len(rollouts),
    }


def _write_shard(
    cfg: CollectConfig, rollouts: list[Rollout], shard_dir: Path, encoder_threads: int | None
) -> None:
    """The rollouts as ``shard_dir/dataset`` (episodes 0..k-1) and ``shard_dir/extras``."""
    for local, rollout in enumerate(rollouts):
        meta = episode_meta(rollout, local)
        write_episode_extras(shard_dir / "extras", local, rollout.states, rollout.model_xml, meta)
    root = shard_dir / "dataset"  # lerobot's writer creates its root itself
    shutil.rmtree(root, ignore_errors=True)
    write_dataset(
        root,
        fps=cfg.env.control_freq,
        features=dataset_features(cfg.env),
        robot_type=ROBOT_TYPE,
        episodes=((rollout_frames(r, cfg.env), episode_task(r)) for r in rollouts),
        encoder_threads=encoder_threads,
    )


VIDEO_TOLERANCE = 20.0  # mean |decoded - rendered| in 8-bit levels; AV1 at crf 30 gives ~2-6


def video_problem(root: Path, rollouts: list[Rollout]) -> str | None:
    """What is wrong with the encoded videos of a dataset just written from ``rollouts``
    (decoded frames far from the rendered ones: a corrupt render or encode), or None.
    The message names the file, the episode's seed, the camera and the worst frame."""
    view = open_dataset(root)
    for local, rollout in enumerate(rollouts):
        for cam, rendered in rollout.images.items():
            path, start, stop = view.episode(local).videos[f"observation.images.{cam}"]
            decoded = read_video_frames(path, start, stop)
            n = min(len(decoded), len(rendered))
            errors = np.abs(decoded[:n].astype(np.float32) - rendered[:n]).mean(axis=(1, 2, 3))
            worst = int(errors.argmax())
            if len(decoded) != len(rendered) or errors[worst] > VIDEO_TOLERANCE:
                return (
                    f"{path}: episode of seed {rollout.seed}, camera {cam}: decoded video differs "
                    f"from the rendered frames ({len(decoded)} vs {len(rendered)} frames; worst: "
                    f"frame {worst}, mean error {errors[worst]:.1f} levels, rendered mean/std "
                    f"{rendered[worst].mean():.1f}/{rendered[worst].std():.1f}, decoded "
                    f"{decoded[worst].mean():.1f}/{decoded[worst].std():.1f}; "
                    f"{int((errors > VIDEO_TOLERANCE).sum())} frame(s) over {VIDEO_TOLERANCE:.0f})"
                )
    return None


def episode_task(rollout: Rollout) -> str:
    """The episode's language task: the env's own (the cabinet: "open the left door"), else
    ``TASK``."""
    return rollout.meta.get("lang") or TASK


def episode_meta(rollout: Rollout, index: int) -> dict:
    """``ep_meta.json`` of one episode: the env's own keys (the cabinet: RoboCasa's), then
    demoforge's (seed, placement, success, openness)."""
    return rollout.meta | {
        "episode_index": index,
        "seed": rollout.seed,
        "door_placement": rollout.placement,
        "success": rollout.success,
        "env_success": bool(rollout.env_success[-1]),
        "final_door_openness": float(rollout.openness[-1]),
        "max_door_openness": float(rollout.openness.max()),
        "steps": rollout.steps,
        "task": episode_task(rollout),
    }


def card_meta(
    cfg: CollectConfig,
    report: CollectReport,
    seconds: float | None = None,
    command: str | None = None,
) -> CardMeta:
    texts = _TASK_TEXTS[env_key(cfg.env)]
    noise = (
        f", arm dims with Gaussian noise of std {cfg.action_noise:g} added (executed as recorded)"
        if cfg.action_noise
        else ""
    )
    docs = {
        "observation.state": FeatureDoc(
            STATE_UNITS, "Panda proprioception: eef pos, eef quat, gripper qpos, joint pos"
        ),
        "action": FeatureDoc(
            ACTION_UNITS,
            f"scripted expert's command to robosuite's OSC_POSE delta controller{noise}",
        ),
        "next.reward": FeatureDoc("", texts["reward"]),
        "next.done": FeatureDoc("", "true on the last frame of the episode"),
        "next.success": FeatureDoc("", texts["success"]),
    }
    for cam in cfg.env.cameras:
        docs[f"observation.images.{cam}"] = FeatureDoc(
            "RGB uint8", f"robosuite camera '{cam}', upright"
        )
    return CardMeta(
        title=texts["title"],
        description=(
            f"Scripted-expert demonstrations of {texts['task']} (Panda arm, OSC_POSE delta "
            "control at 20 Hz), with the placement randomised per episode seed. The simulator "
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
            f"Simulation only; {texts['model']}, one robot (Panda).",
            "The expert reads the handle and hinge from the simulator (privileged information).",
        ],
        summary_extra={
            "expert success rate": f"{report.success_rate:.1%} ({report.successes}/{report.attempted})",
            "failed expert episodes": f"{report.dropped} dropped (--drop-failed)"
            if cfg.drop_failed
            else f"{report.attempted - report.successes} kept",
        },
        provenance=[
            ProvenanceStep(
                step="collect",
                command=command or command_line("collect", cfg),
                seconds=seconds,
                parameters={
                    "episodes": cfg.episodes,
                    "seed": cfg.seed,
                    "max_steps": cfg.max_steps,
                    "env": cfg.env.to_dict(),
                    **({"action_noise": cfg.action_noise} if cfg.action_noise else {}),
                },
                figures={"expert success rate": round(report.success_rate, 4)},
            )
        ],
    )


def with_actions_path(cfg: CollectConfig) -> Path:
    """Where ``--action-free`` collects before copying without the action column (deleted
    at the end)."""
    return Path(cfg.out).with_name(f".{Path(cfg.out).name}.with-actions")


def check_action_free(cfg: CollectConfig) -> None:
    """Before any work: OUT and the copy beside it must not exist (the run deletes the copy, so
    a folder of that name that it did not make is refused, never deleted)."""
    check_outputs([cfg.out, with_actions_path(cfg)], [])


def collect(
    cfg: CollectConfig, on_episodes: Callable[[int, int], None] | None = None
) -> CollectReport:
    """Collect ``cfg.episodes`` expert episodes into ``cfg.out`` as shards of seeds, merged
    with lerobot's aggregation (see ``pipelines.machinery.shards``). ``on_episodes(n,
    successes)`` is called as each shard finishes. ``action_free``: collected beside the
    output, then copied without the action column."""
    if not cfg.action_free:
        return _collect(cfg, on_episodes)
    from demoforge.pipelines.label import make_action_free

    check_action_free(cfg)
    hidden = replace(cfg, out=with_actions_path(cfg), action_free=False)
    command = command_line("collect", cfg)
    report = _collect(hidden, on_episodes, command)
    make_action_free(hidden.out, cfg.out, command=command)
    shutil.rmtree(hidden.out)
    report.out = Path(cfg.out)
    return report


@guarded
def _collect(
    cfg: CollectConfig,
    on_episodes: Callable[[int, int], None] | None = None,
    command: str | None = None,
) -> CollectReport:
    started = time.perf_counter()
    seeds = cfg.episode_seeds()
    shard_size = cfg.shard_size or default_shard_size(len(seeds), max_size=20)
    fingerprint = {
        "step": "collect",
        **options_fingerprint(cfg),
        "env": cfg.env.to_dict(),
        "shard_size": shard_size,
    }
    summaries = run_sharded(
        Path(cfg.out),
        fingerprint,
        plan_shards(seeds, shard_size),
        collect_shard,
        cfg,
        lambda done, tmp: _merge(cfg, done, tmp, time.perf_counter() - started, command),
        executor=cfg.executor,
        resume=cfg.resume,
        on_shard=(
            lambda _s, summary, _r: on_episodes(
                summary["episodes"] + summary.get("dropped", 0), summary["successes"]
            )
        )
        if on_episodes
        else None,
        noun="seeds",
    )
    return CollectReport(
        out=Path(cfg.out),
        episodes=sum(s["episodes"] for s in summaries),
        frames=sum(s["frames"] for s in summaries),
        successes=sum(s["successes"] for s in summaries),
        skipped=not summaries,
        dropped=sum(s.get("dropped", 0) for s in summaries),
    )


def _merge(
    cfg: CollectConfig,
    done: list[tuple[Shard, Path, dict]],
    tmp: Path,
    seconds: float,
    command: str | None = None,
) -> None:
    """Shard datasets -> one dataset (videos concatenated by stream copy), extras renumbered.
    Shards whose every episode was dropped (--drop-failed) hold no dataset."""
    kept = [(s, d, summary) for s, d, summary in done if summary["episodes"]]
    if not kept:
        raise DatasetError(
            f"{cfg.out}: every expert episode failed and --drop-failed leaves none to write"
        )
    merge_frame_shards([d / "dataset" for _, d, _ in kept], tmp)
    extras, offset = tmp / "extras", 0
    for _, shard_dir, summary in done:
        for local in range(summary["episodes"]):
            target = episode_dir(extras, offset + local)
            shutil.copytree(episode_dir(shard_dir / "extras", local), target)
            meta_path = target / "ep_meta.json"
            meta = json.loads(meta_path.read_text()) | {"episode_index": offset + local}
            meta_path.write_text(json.dumps(meta, indent=2))
        offset += summary["episodes"]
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
    report = CollectReport(
        out=Path(cfg.out),
        episodes=offset,
        frames=sum(s["frames"] for _, _, s in done),
        successes=sum(s["successes"] for _, _, s in done),
        dropped=sum(s.get("dropped", 0) for _, _, s in done),
    )
    write_card(tmp, card_meta(cfg, report, seconds, command))
