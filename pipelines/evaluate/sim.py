"""``eval sim``: roll a policy out in simulation on seeded episodes, as shards of seeds, and
write the run folder (episodes.parquet, summary.json with the Wilson interval, videos and a
Rerun recording when asked)."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from demoforge.cache import BoundedCache
from demoforge.errors import DemoforgeError
from demoforge.evaluators.criteria import (
    CRITERIA,
    DEFAULT_CRITERION,
    DEFAULT_THRESHOLD,
    check_threshold,
    criterion_column,
    get_criterion,
)
from demoforge.evaluators.observations import ENVIRONMENT_STATE, ObservationError, ObservationSpec
from demoforge.evaluators.policies.base import (
    declared_observation_spec,
    lerobot_config,
)
from demoforge.evaluators.policies.registry import spec_usage
from demoforge.evaluators.rollout import Rollout, run_episode
from demoforge.evaluators.sim_env import (
    PLACEMENTS,
    SUPPORTED_ENVS,
    env_config,
)
from demoforge.evaluators.stats import (
    wilson_interval,
)
from demoforge.options import (
    input_path,
    option,
    options_fingerprint,
    output_path,
)
from demoforge.pipelines.machinery.dataset_io import (
    dataset_fingerprint,
    files_digest,
    open_dataset,
)
from demoforge.pipelines.machinery.guard import guarded
from demoforge.pipelines.machinery.policy_io import policy_paths
from demoforge.pipelines.machinery.recordings import merge_recordings
from demoforge.pipelines.machinery.shards import (
    ExecutorConfig,
    Shard,
    default_shard_size,
    plan_shards,
    resume_option,
    run_sharded,
    shard_size_option,
)


class EvalError(DemoforgeError, ValueError):
    """Bad evaluation input: unknown env or criterion, missing runs, mismatched runs."""


TRUST_REMOTE_CODE_HELP = (
    "Let a lerobot: checkpoint's processor import the module paths it names (runs code from "
    "the checkpoint)."
)


@dataclass
class SimEvalConfig:
    policy: str = input_path(help=f"Policy spec: {spec_usage()}.", parse=policy_paths)
    out: Path = output_path(help="Run folder to write (must not exist).")
    env: str = option(
        "door",
        "Simulation task: door (robosuite Door) or cabinet (two doors).",
        choices=lambda: SUPPORTED_ENVS,
    )
    episodes: int = option(50, "Episodes, one seed each.", minimum=1)
    seed: int = option(1000, "Seed of the first episode; episode i uses seed + i.")
    max_steps: int = option(500, "Steps per episode at most.", minimum=1)
    success: str = option(
        DEFAULT_CRITERION,
        f"Success criterion: {CRITERIA.describe()}.",
        choices=lambda: tuple(CRITERIA),
    )
    threshold: float = option(
        DEFAULT_THRESHOLD, "Openness threshold in (0, 1] of the door criteria."
    )
    videos: int = option(0, "Write videos of the first K episodes.", minimum=0)
    rrd: bool = option(False, "Also write a Rerun recording of the rollouts.")
    dataset: Path | None = input_path(  # the dataset the policy was trained on
        None, "Training dataset: observations follow its info.json."
    )
    executor: ExecutorConfig = field(default_factory=ExecutorConfig)
    resume: bool = resume_option()
    shard_size: int | None = shard_size_option()
    placement: str = option(  # sim_env.PLACEMENTS / CABINET_PLACEMENTS
        "default", "Placement ranges: default or wide.", choices=lambda: tuple(PLACEMENTS)
    )
    trust_remote_code: bool = option(False, TRUST_REMOTE_CODE_HELP)


SIM_TASKS = {
    "door": "robosuite Door, Panda, OSC_POSE delta, 20 Hz",
    "cabinet": "two-door hinge cabinet (RoboCasa HingeCabinet names), Panda, OSC_POSE delta, 20 Hz",
}


@dataclass
class EpisodeResult:
    """One episode of ``eval sim``. ``success``: the scored criterion at the last frame;
    ``success_<criterion>``: every criterion at the last frame (the episode ends early only
    on the scored one); progress: closest approach of the grip site to the handle geometry
    (m), first frame the gripper is commanded closed within 2 cm of it (None: never)."""

    episode: int
    seed: int
    success: bool
    success_target_door: bool
    success_any_door: bool
    success_all_doors: bool
    success_env: bool
    steps: int
    max_door_openness: float
    final_door_openness: float
    min_handle_distance_m: float
    first_close_near_handle_frame: int | None
    door_pos_x: float  # world position (m) and yaw (rad) of the door body this episode
    door_pos_y: float
    door_yaw: float
    episode_return: float
    wall_time_s: float


def observation_spec(policy, dataset: Path | None) -> ObservationSpec:
    """Observations as in the training dataset: its info.json when given, else what the
    policy declares (LeRobot input features), else the 16-d state without cameras."""
    if dataset is not None:
        view = open_dataset(dataset)
        spec = ObservationSpec.from_features(view.features, view.fps)
        declared = declared_observation_spec(policy, view.fps)
        if declared is not None and declared.state_names != spec.state_names:
            raise ObservationError(
                f"{dataset}: observation.state names {list(spec.state_names)} differ from "
                f"those the policy was trained on {list(declared.state_names)}"
            )
        return spec
    declared = declared_observation_spec(policy)
    return declared if declared is not None else ObservationSpec(cameras=())


# per process: one policy and its env (a new policy or env replaces them)
_WORKER: BoundedCache = BoundedCache(1, on_evict=lambda state: state[0].close())


def _worker_state(cfg: SimEvalConfig, policy=None):
    """(env, env config, policy, spec), built once per process (``policy``: one already
    built in this process, so that it is not loaded twice)."""
    key = (cfg.policy, str(cfg.dataset), cfg.videos > 0, cfg.placement, cfg.env, cfg.max_steps)
    return _WORKER.get(key, lambda: _build_worker_state(cfg, policy))


def _build_worker_state(cfg: SimEvalConfig, policy=None):
    import torch

    from demoforge.evaluators.sim_env import make_door_env
    from demoforge.pipelines.machinery.policy_io import make_policy

    torch.set_num_threads(1)  # same numerics whatever the worker count
    policy = policy or make_policy(cfg.policy)
    spec = observation_spec(policy, cfg.dataset)
    cameras = spec.cameras or (("agentview",) if cfg.videos > 0 else ())
    env_cfg = env_config(
        cfg.env,
        cameras=cameras,
        image_size=spec.image_size,
        horizon=cfg.max_steps,
        placement=cfg.placement,
    )
    return make_door_env(env_cfg), env_cfg, policy, spec


def _eval_one(args: tuple[SimEvalConfig, int]) -> tuple[EpisodeResult, Rollout | None]:
    cfg, episode = args
    import torch

    env, env_cfg, policy, spec = _worker_state(cfg)
    seed = cfg.seed + episode
    torch.manual_seed(seed)
    rollout = run_episode(
        env,
        env_cfg,
        policy,
        seed,
        cfg.max_steps,
        settle_steps=1,
        success=cfg.success,
        threshold=cfg.threshold,
        spec=spec,
        keep_images=episode < cfg.videos,
    )
    result = EpisodeResult(
        episode=episode,
        seed=seed,
        success=rollout.success,
        **rollout.final_criteria(),
        steps=rollout.steps,
        final_door_openness=float(rollout.openness[-1]),
        **rollout.progress(),
        door_pos_x=float(rollout.placement["pos"][0]),
        door_pos_y=float(rollout.placement["pos"][1]),
        door_yaw=float(rollout.placement["yaw"]),
        episode_return=float(rollout.rewards.sum()),
        wall_time_s=rollout.wall_time_s,
    )
    keep = episode < cfg.videos or cfg.rrd
    return result, (rollout if keep else None)


def eval_shard(cfg: SimEvalConfig, shard: Shard, shard_dir: Path) -> dict:
    """Worker: the episodes of one shard of seeds; rows, videos and rollouts of its own."""
    results, kept = [], []
    _, _, _, spec = _worker_state(cfg)
    for episode in shard.items:
        result, rollout = _eval_one((cfg, episode))
        results.append(result)
        if rollout is None:
            continue
        if episode < cfg.videos:
            for cam, frames in rollout.images.items():
                path = shard_dir / "videos" / f"episode_{episode:03d}_{cam}.mp4"
                write_video(frames, path, spec.fps)
        if cfg.rrd:
            kept.append((result, rollout))
    pq.write_table(episodes_table(results), shard_dir / "episodes.parquet")
    if kept:
        _log_rollouts(shard_dir / "eval.rrd", kept, recording=Path(cfg.out).name)
    return {"episodes": len(results), "successes": int(sum(r.success for r in results))}


def write_video(frames: np.ndarray, path: Path, fps: int) -> None:
    """(T, H, W, 3) uint8 frames as an H.264 mp4."""
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.height, stream.width = frames.shape[1] // 2 * 2, frames.shape[2] // 2 * 2
        stream.pix_fmt = "yuv420p"
        for frame in frames:
            image = av.VideoFrame.from_ndarray(
                frame[: stream.height, : stream.width], format="rgb24"
            )
            container.mux(stream.encode(image))
        container.mux(stream.encode())


def _log_rollouts(
    path: Path, rollouts: list[tuple[EpisodeResult, Rollout]], recording: str
) -> None:
    import rerun as rr

    rec = rr.RecordingStream(application_id="demoforge", recording_id=f"eval/{recording}")
    rec.save(path)
    for result, rollout in rollouts:
        base = f"episodes/{result.episode:03d}"
        rec.log(f"{base}/door_openness", rr.SeriesLines(names=["door_openness"]), static=True)
        rec.log(
            f"{base}/success",
            rr.TextDocument(f"seed {result.seed}: success={result.success}"),
            static=True,
        )
        for t, value in enumerate(rollout.openness):
            rec.set_time("frame_index", sequence=t)
            rec.log(f"{base}/door_openness", rr.Scalars(value))
            for cam, frames in rollout.images.items():
                rec.log(f"{base}/{cam}", rr.Image(frames[t]))
    rec.flush()
    rec.disconnect()


def _validate_sim(cfg: SimEvalConfig):
    from demoforge.pipelines.machinery.policy_io import make_policy

    if cfg.env not in SUPPORTED_ENVS:
        raise EvalError(f"unknown env {cfg.env!r}; supported: {', '.join(SUPPORTED_ENVS)}")
    get_criterion(cfg.success)
    check_threshold(cfg.threshold)
    env_config(cfg.env, placement=cfg.placement)  # unknown placements fail here
    policy = make_policy(cfg.policy)  # fail here, before any output, on a bad policy
    spec = observation_spec(policy, cfg.dataset)
    config = lerobot_config(policy)
    if config is not None:  # a LeRobot policy: its inputs must be in the spec
        provided = {
            "observation.state",
            *([ENVIRONMENT_STATE] if spec.environment_state else []),
            *spec.handle_keys,
            *(f"observation.images.{c}" for c in spec.cameras),
        }
        missing = sorted(set(config.input_features) - provided)
        if missing:
            raise ObservationError(
                f"the env cannot provide the policy's input features: {', '.join(missing)}"
            )
    return policy, spec


def input_fingerprint(cfg: SimEvalConfig) -> dict:
    """What a resume must find unchanged of the inputs: the policy spec, its files (names,
    sizes and modification times) and the training dataset's content."""
    return {
        "policy": cfg.policy,
        "policy_files": files_digest(policy_paths(cfg.policy)),
        "dataset": None if cfg.dataset is None else dataset_fingerprint(cfg.dataset),
    }


@guarded
def eval_sim(cfg: SimEvalConfig, on_episodes: Callable[[int, int], None] | None = None) -> dict:
    """Roll ``cfg.policy`` out for ``cfg.episodes`` seeds, as shards of seeds (see
    ``pipelines.machinery.shards``), and write the run folder. ``on_episodes(n, successes)`` is
    called as each shard finishes."""
    policy, spec = _validate_sim(cfg)
    if cfg.executor.workers <= 1 and cfg.executor.kind == "local":  # shards run here
        _WORKER.clear()
        _worker_state(cfg, policy)
    episodes = list(range(cfg.episodes))
    shard_size = cfg.shard_size or default_shard_size(len(episodes), max_size=25)
    fingerprint = {
        "step": "eval sim",
        **options_fingerprint(cfg),
        "shard_size": shard_size,
        **input_fingerprint(cfg),
    }
    run_sharded(
        Path(cfg.out),
        fingerprint,
        plan_shards(episodes, shard_size),
        eval_shard,
        cfg,
        lambda done, tmp: _merge_sim(cfg, spec, done, tmp),
        executor=cfg.executor,
        resume=cfg.resume,
        on_shard=(lambda _s, summary, _r: on_episodes(summary["episodes"], summary["successes"]))
        if on_episodes
        else None,
        noun="episodes",
        inputs=[p for p in (cfg.dataset,) if p is not None],
    )
    return json.loads((Path(cfg.out) / "summary.json").read_text())


def _merge_sim(cfg: SimEvalConfig, spec: ObservationSpec, done: list, tmp: Path) -> None:
    """Shard rows concatenated in seed order, videos and recordings moved, summary recomputed."""
    tmp.mkdir(parents=True)
    tables = [pq.read_table(d / "episodes.parquet") for _, d, _ in done]
    table = pa.concat_tables(tables)
    pq.write_table(table, tmp / "episodes.parquet")
    for _, shard_dir, _ in done:
        for video in sorted((shard_dir / "videos").glob("*.mp4")):
            (tmp / "videos").mkdir(exist_ok=True)
            shutil.move(video, tmp / "videos" / video.name)
    parts = [d / "eval.rrd" for _, d, _ in done if (d / "eval.rrd").exists()]
    if parts:
        merge_recordings(parts, tmp / "eval.rrd")
    results = [EpisodeResult(**row) for row in table.to_pylist()]
    summary = sim_summary(cfg, results, spec)
    (tmp / "summary.json").write_text(json.dumps(summary, indent=2))


def episodes_table(results: list[EpisodeResult]) -> pa.Table:
    """``episodes.parquet``'s table (explicit types: a column of None stays an int column)."""
    schema = pa.schema(
        [(f.name, _ARROW_TYPES[str(f.type)]) for f in EpisodeResult.__dataclass_fields__.values()]
    )
    return pa.Table.from_pylist([asdict(r) for r in results], schema=schema)


_ARROW_TYPES = {
    "int": pa.int64(),
    "bool": pa.bool_(),
    "float": pa.float64(),
    "int | None": pa.int64(),
}


def _progress_summary(results: list[EpisodeResult]) -> dict:
    """Progress measures over episodes: medians, and how many closed near the handle."""
    closed = [r.first_close_near_handle_frame for r in results]
    reached = [c for c in closed if c is not None]
    return {
        "min_handle_distance_m_median": float(
            np.median([r.min_handle_distance_m for r in results])
        ),
        "closed_near_handle_episodes": len(reached),
        "first_close_near_handle_frame_median": float(np.median(reached)) if reached else None,
        "max_door_openness_median": float(np.median([r.max_door_openness for r in results])),
        "max_door_openness_mean": float(np.mean([r.max_door_openness for r in results])),
    }


def sim_summary(cfg: SimEvalConfig, results: list[EpisodeResult], spec: ObservationSpec) -> dict:
    successes = sum(r.success for r in results)
    interval = wilson_interval(successes, len(results))
    steps = np.array([r.steps for r in results])
    uses_threshold = CRITERIA[cfg.success].uses_threshold
    return {
        "kind": "sim",
        "policy": cfg.policy,
        "env": {
            "name": cfg.env,
            "task": SIM_TASKS[cfg.env],
            "max_steps": cfg.max_steps,
            "placement": cfg.placement,
            "placement_ranges": env_config(cfg.env, placement=cfg.placement).to_dict()[
                "placement_ranges"
            ],
        },
        "observation": {
            "state_names": list(spec.state_names),
            "cameras": list(spec.cameras),
            "image_size": spec.image_size,
            "environment_state": spec.environment_state,
        },
        "criterion": cfg.success,
        "threshold": cfg.threshold if uses_threshold else None,
        "criterion_definition": get_criterion(cfg.success).__doc__.strip(),
        "episodes": len(results),
        "seeds": [r.seed for r in results],
        "successes": successes,
        "success_rate": interval.estimate,
        "success_rate_wilson95": [interval.low, interval.high],
        "successes_by_criterion": {
            name: sum(getattr(r, criterion_column(name)) for r in results) for name in CRITERIA
        },
        "progress": _progress_summary(results),
        "steps_mean": float(steps.mean()),
        "steps_median": float(np.median(steps)),
    }
