"""``demoforge eval``: score a policy in simulation and offline, and compare two runs.

A run folder holds ``episodes.parquet`` (one row per episode), ``summary.json`` and, for
simulation, ``videos/`` of the first K episodes and an optional ``eval.rrd``.
"""

from __future__ import annotations

import json
import math
import shutil
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from demoforge.cache import BoundedCache
from demoforge.errors import DemoforgeError
from demoforge.options import (
    EPISODES,
    input_path,
    option,
    options_fingerprint,
    output_path,
    render_episode_spec,
)
from evaluators.criteria import (
    CRITERIA,
    DEFAULT_CRITERION,
    DEFAULT_THRESHOLD,
    check_threshold,
    criterion_column,
    get_criterion,
)
from evaluators.observations import ENVIRONMENT_STATE, ObservationError, ObservationSpec
from evaluators.offline import (
    chunk_mse_by_horizon,
    chunk_targets,
    constant_baseline,
    phases_of,
    score_actions,
)
from evaluators.policies.base import (
    as_chunking,
    declared_observation_spec,
    lerobot_config,
    needs_sim,
)
from evaluators.policies.registry import spec_usage
from evaluators.rollout import Rollout, run_episode
from evaluators.sim_env import (
    ACTION_NAMES,
    PLACEMENTS,
    SUPPORTED_ENVS,
    DoorEnvConfig,
    env_config,
)
from evaluators.stats import (
    mcnemar_exact,
    paired_counts,
    paired_difference_interval,
    wilson_interval,
)
from extractors.state_layout import declared_names
from pipelines.machinery.atomic import atomic_output_dir
from pipelines.machinery.dataset_io import (
    DatasetView,
    open_dataset,
    read_video_frames,
)
from pipelines.machinery.guard import guarded
from pipelines.machinery.policy_io import policy_paths
from pipelines.machinery.recordings import merge_recordings
from pipelines.machinery.shards import (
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

    from evaluators.sim_env import make_door_env
    from pipelines.machinery.policy_io import make_policy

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
    from pipelines.machinery.policy_io import make_policy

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


# --- offline ---------------------------------------------------------------------------


@dataclass
class OfflineEvalConfig:
    policy: str = input_path(help=f"Policy spec: {spec_usage()}.", parse=policy_paths)
    dataset: Path = input_path(help="Dataset with the held-out demonstrations.")
    out: Path = output_path(help="Run folder to write (must not exist).")
    episodes: list[int] | None = option(None, "Episodes to score, e.g. 15-19.", codec=EPISODES)
    allow_training_episodes: bool = option(
        False,
        "Score episodes the checkpoint was trained on (flagged in the summary) instead of "
        "refusing.",
    )
    trust_remote_code: bool = option(False, TRUST_REMOTE_CODE_HELP)


@dataclass
class OfflineEpisode:
    """Predictions for one episode of T frames, A action dims, chunks of H steps.

    recorded, one_step: (T, A) action units; phases: (T,) indices into ``PHASES``;
    open_loop: (T, A) what the policy's queue executed stepping through the episode (chunking
    policies only); chunks: (T, H, A) the chunk predicted from every frame (chunking only).
    """

    episode: int
    recorded: np.ndarray
    phases: np.ndarray
    one_step: np.ndarray
    open_loop: np.ndarray | None = None
    chunks: np.ndarray | None = None


def _episode_openness(view: DatasetView, episode: int) -> np.ndarray:
    if "observation.door_openness" in view.features:
        return view.column(episode, "observation.door_openness").reshape(-1)
    from extractors.episode_features import episode_features

    extras = view.extras(episode)
    return episode_features(episode, extras.model_path, extras.states).handle[:, 6]


def _dataset_observations(view: DatasetView, episode: int, spec: ObservationSpec) -> list[dict]:
    """Per-frame observations for ``spec`` from the dataset's columns (state reordered by name)."""
    names = declared_names(view.features["observation.state"]) or []
    missing = [n for n in spec.state_names if n not in names]
    if missing:
        raise ObservationError(f"{view.root}: observation.state lacks the policy's names {missing}")
    state = view.column(episode, "observation.state")[:, [names.index(n) for n in spec.state_names]]
    columns = {"observation.state": state.astype(np.float32)}
    for key in spec.handle_keys:
        if key not in view.features:
            raise ObservationError(f"{view.root}: the policy needs {key}, which the dataset lacks")
        columns[key] = view.column(episode, key).reshape(len(state), -1).astype(np.float32)
    if spec.environment_state:
        columns[ENVIRONMENT_STATE] = _environment_state_column(view, episode, spec, len(state))
    ep = view.episode(episode)
    for cam in spec.cameras:
        key = f"observation.images.{cam}"
        if key not in view.features:
            raise ObservationError(f"{view.root}: the policy needs {key}, which the dataset lacks")
        columns[key] = read_video_frames(*ep.videos[key], episode=episode)
    return [{k: v[t] for k, v in columns.items()} for t in range(len(state))]


def _environment_state_column(
    view: DatasetView, episode: int, spec: ObservationSpec, frames: int
) -> np.ndarray:
    """(T, E) float32 ``observation.environment_state`` in ``spec``'s name order, from the
    dataset's own column (reordered by its names) or from its separate handle features."""
    if ENVIRONMENT_STATE in view.features:
        names = declared_names(view.features[ENVIRONMENT_STATE]) or list(spec.environment_state)
        missing = [n for n in spec.environment_state if n not in names]
        if missing:
            raise ObservationError(
                f"{view.root}: {ENVIRONMENT_STATE} lacks the policy's names {missing}"
            )
        values = view.column(episode, ENVIRONMENT_STATE).reshape(frames, -1)
        return values[:, [names.index(n) for n in spec.environment_state]].astype(np.float32)
    from extractors.handle_features import HANDLE_FEATURE_NAMES

    by_name = {}
    for key, names in HANDLE_FEATURE_NAMES.items():
        if key in view.features:
            values = view.column(episode, key).reshape(frames, -1)
            by_name.update({n: values[:, i] for i, n in enumerate(names)})
    missing = [n for n in spec.environment_state if n not in by_name]
    if missing:
        raise ObservationError(
            f"{view.root}: the policy needs {ENVIRONMENT_STATE} {missing}, which the dataset lacks"
        )
    return np.stack([by_name[n] for n in spec.environment_state], axis=1).astype(np.float32)


def _action(policy, observation: dict, width: int, episode: int, frame: int) -> np.ndarray:
    """The policy's action for one frame, checked against the dataset's action width."""
    action = np.asarray(policy.act(observation), dtype=np.float64).reshape(-1)
    if action.shape != (width,):
        raise EvalError(
            f"{policy.name}: predicts {action.size}-d actions but the dataset's action has "
            f"{width} dims (episode {episode}, frame {frame})"
        )
    return action


def _sim_predictions(policy, view: DatasetView, episode: int, env, width: int) -> np.ndarray:
    """(T, A) actions of a policy that reads the simulator, from each saved state in turn."""
    from evaluators.sim_env import reset_to_state, set_state
    from extractors.scene import read_model_xml

    extras = view.extras(episode)
    reset_to_state(env, read_model_xml(extras.model_path), extras.states[0])
    policy.reset(env)
    out = []
    for t in range(view.episode(episode).length):
        set_state(env, extras.states[t])
        out.append(_action(policy, {}, width, episode, t))
    return np.stack(out)


def _offline_episode(policy, view: DatasetView, episode: int, env=None) -> OfflineEpisode:
    recorded = view.column(episode, "action")
    width = recorded.shape[1]
    phases = phases_of(_episode_openness(view, episode), recorded[:, -1])
    if needs_sim(policy):
        one_step = _sim_predictions(policy, view, episode, env, width)
        return OfflineEpisode(episode, recorded, phases, one_step)
    spec = declared_observation_spec(policy, view.fps) or ObservationSpec(cameras=())
    observations = _dataset_observations(view, episode, spec)
    policy.reset(None)
    acted = np.stack([_action(policy, o, width, episode, t) for t, o in enumerate(observations)])
    chunker = as_chunking(policy)
    if chunker is None:
        return OfflineEpisode(episode, recorded, phases, acted)
    chunks = np.stack([chunker.predict_chunk(o) for o in observations])
    return OfflineEpisode(episode, recorded, phases, chunks[:, 0], acted, chunks)


@dataclass
class TrainingRecord:
    """What a checkpoint's ``train_config.json`` says it was trained on."""

    path: Path
    dataset_root: Path | None
    episodes: list[int] | None  # None: every episode of the dataset
    eval_split: float


def read_training_record(policy) -> TrainingRecord | None:
    """The training dataset and episodes of a LeRobot checkpoint (``train_config.json`` beside
    its weights, as lerobot-train writes it); None for policies without one. The file is data:
    only its ``dataset`` fields are read."""
    folder = getattr(policy, "path", None)
    if folder is None or not (Path(folder) / "train_config.json").is_file():
        return None
    path = Path(folder) / "train_config.json"
    try:
        dataset = json.loads(path.read_text(encoding="utf-8")).get("dataset") or {}
        episodes = dataset.get("episodes")
        episodes = None if episodes is None else [int(e) for e in episodes]
        split = float(dataset.get("eval_split") or 0.0)
        root = Path(dataset["root"]) if dataset.get("root") else None
    except (OSError, ValueError, TypeError, AttributeError) as exc:
        raise EvalError(f"{path}: cannot read the training episodes: {exc}") from exc
    return TrainingRecord(path, root, episodes, split)


def _trained_episodes(record: TrainingRecord, view: DatasetView) -> list[int]:
    """The episodes lerobot-train trained on: its list (or all), less the last
    ceil(n * eval_split) per task that lerobot's ``make_train_eval_datasets`` holds out."""
    episodes = record.episodes or [e.index for e in view.episodes]
    if record.eval_split <= 0:
        return sorted(episodes)
    by_task: dict[str, list[int]] = {}
    for ep in episodes:
        tasks = view.episode(ep).tasks
        by_task.setdefault(tasks[0] if tasks else "", []).append(ep)
    kept = []
    for eps in by_task.values():
        kept += eps[: len(eps) - math.ceil(len(eps) * record.eval_split)]
    return sorted(kept)


def held_out_check(cfg: OfflineEvalConfig, view: DatasetView, episodes: list[int], policy) -> dict:
    """Whether the scored episodes are held out from the checkpoint's training episodes.

    Raises ``EvalError`` when they overlap, unless ``cfg.allow_training_episodes`` (then the
    summary flags it). Returns the record for the summary's ``held_out`` entry.
    """
    record = read_training_record(policy)
    if record is None:
        return {"checked": False, "reason": "the policy records no training episodes"}
    same = record.dataset_root is not None and (
        record.dataset_root.resolve() == Path(cfg.dataset).resolve()
    )
    if not same:
        return {
            "checked": False,
            "reason": f"trained on {record.dataset_root}, scored on another dataset",
            "train_config": str(record.path),
        }
    trained = _trained_episodes(record, view)
    overlap = sorted(set(trained) & set(episodes))
    if overlap and not cfg.allow_training_episodes:
        raise EvalError(
            f"{record.path}: the checkpoint was trained on episodes {render_episode_spec(overlap)} of "
            f"{cfg.dataset}, which are among the scored ones; score held-out episodes "
            f"(not {render_episode_spec(trained)}) or pass --allow-training-episodes"
        )
    return {
        "checked": True,
        "held_out": not overlap,
        "training_episodes": trained,
        "scored_training_episodes": overlap,
        "train_config": str(record.path),
    }


def _action_stats(view: DatasetView) -> tuple[np.ndarray, np.ndarray]:
    """(A,) mean and std of the dataset's recorded actions over all its frames."""
    actions = np.concatenate([view.column(e.index, "action") for e in view.episodes])
    return actions.mean(axis=0), actions.std(axis=0)


def _check_action_width(policy, view: DatasetView) -> int:
    width = int(view.features["action"]["shape"][0])
    config = lerobot_config(policy)
    declared = getattr(config, "output_features", {}).get("action") if config else None
    if declared is not None and tuple(declared.shape) != (width,):
        raise EvalError(
            f"{policy.name}: its action has {list(declared.shape)} dims but {view.root}'s "
            f"action has {width} ({', '.join(declared_names(view.features['action']) or [])})"
        )
    return width


@guarded
def eval_offline(cfg: OfflineEvalConfig, on_episode: Callable[[int], None] | None = None) -> dict:
    """Score ``cfg.policy``'s actions against the recorded ones of held-out episodes."""
    from pipelines.machinery.policy_io import make_policy

    view = open_dataset(cfg.dataset)
    episodes = cfg.episodes or [e.index for e in view.episodes]
    for ep in episodes:
        view.episode(ep)  # raises for episodes that do not exist
    policy = make_policy(cfg.policy)
    _check_action_width(policy, view)
    held_out = held_out_check(cfg, view, episodes, policy)
    env = None
    if needs_sim(policy):
        from evaluators.sim_env import make_door_env

        env = make_door_env(DoorEnvConfig(cameras=()))
    names = declared_names(view.features["action"]) or list(ACTION_NAMES)
    mean, std = _action_stats(view)
    with atomic_output_dir(Path(cfg.out)) as tmp:
        tmp.mkdir(parents=True)
        scored: list[OfflineEpisode] = []
        rows = []
        for ep in episodes:
            result = _offline_episode(policy, view, ep, env)
            scored.append(result)
            rows.append(_offline_row(result, names, mean, std))
            if on_episode:
                on_episode(ep)
        pq.write_table(pa.Table.from_pylist(rows), tmp / "episodes.parquet")
        summary = offline_summary(cfg, episodes, scored, names, (mean, std))
        summary["held_out"] = held_out
        (tmp / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def _offline_row(r: OfflineEpisode, names: list[str], mean: np.ndarray, std: np.ndarray) -> dict:
    row = {"episode": r.episode, "frames": len(r.recorded)}
    row.update(score_actions(r.one_step, r.recorded, r.phases, names, std).flat("one_step"))
    if r.open_loop is not None:
        row.update(
            score_actions(r.open_loop, r.recorded, r.phases, names, std).flat("open_loop_queue")
        )
    baseline = constant_baseline(r.recorded, mean)
    row.update(score_actions(baseline, r.recorded, r.phases, names, std).flat("baseline_constant"))
    return row


def _chunk_pairs(scored: list[OfflineEpisode]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every (chunk step prediction, recorded action, phase of the predicted frame) pair of
    the chunks predicted at every frame: (N, H, A), (N, H, A) with NaN past an episode's end,
    and (N, H) phases."""
    preds, targets, phases = [], [], []
    for r in scored:
        pred, target = chunk_targets(r.chunks, r.recorded)
        frames, horizon = pred.shape[:2]
        index = np.minimum(np.arange(frames)[:, None] + np.arange(horizon)[None, :], frames - 1)
        preds.append(pred)
        targets.append(target)
        phases.append(r.phases[index])
    return np.concatenate(preds), np.concatenate(targets), np.concatenate(phases)


def offline_summary(
    cfg: OfflineEvalConfig,
    episodes: list[int],
    scored: list[OfflineEpisode],
    names: list[str],
    action_stats: tuple[np.ndarray, np.ndarray],
) -> dict:
    """Each error under its own name (see ``evaluators.offline``), with the constant baseline."""
    mean, std = action_stats
    recorded = np.concatenate([r.recorded for r in scored])
    phases = np.concatenate([r.phases for r in scored])
    one_step = np.concatenate([r.one_step for r in scored])
    errors = {"one_step": score_actions(one_step, recorded, phases, names, std).to_dict()}
    summary: dict = {
        "kind": "offline",
        "policy": cfg.policy,
        "dataset": str(cfg.dataset),
        "episodes": episodes,
        "action_names": names,
        "action_mean": mean.tolist(),
        "action_std": std.tolist(),
        "normalisation": "nmse = mse / std**2 of the dataset's actions, per dimension",
    }
    if scored[0].chunks is not None:
        open_loop = np.concatenate([r.open_loop for r in scored])
        errors["open_loop_queue"] = score_actions(open_loop, recorded, phases, names, std).to_dict()
        pred, target, pair_phases = _chunk_pairs(scored)
        valid = ~np.isnan(target[..., 0])
        errors["chunk_every_frame"] = score_actions(
            pred[valid], target[valid], pair_phases[valid], names, std
        ).to_dict()
        summary["chunk_mse_by_horizon"] = chunk_mse_by_horizon(pred, target, std)
    summary["errors"] = errors
    baseline = constant_baseline(recorded, mean)
    summary["baseline_constant"] = score_actions(baseline, recorded, phases, names, std).to_dict()
    # earlier key names, kept for readers of older runs: the one-step figures
    summary["mse_mean"] = float(np.mean(list(errors["one_step"]["mse"].values())))
    summary["gripper_accuracy"] = errors["one_step"]["gripper_accuracy"]
    return summary


# --- compare ----------------------------------------------------------------------------


def _load_run(path: Path) -> tuple[dict, pa.Table]:
    path = Path(path)
    if not (path / "summary.json").exists() or not (path / "episodes.parquet").exists():
        raise EvalError(f"{path}: not an eval run (summary.json and episodes.parquet expected)")
    return json.loads((path / "summary.json").read_text()), pq.read_table(path / "episodes.parquet")


def compare_runs(run_a: Path, run_b: Path) -> dict:
    """Paired comparison of two runs on what they share: seeds (sim) or episodes (offline)."""
    summary_a, table_a = _load_run(run_a)
    summary_b, table_b = _load_run(run_b)
    if summary_a["kind"] != summary_b["kind"]:
        raise EvalError(f"cannot compare a {summary_a['kind']} run with a {summary_b['kind']} run")
    out = {
        "kind": summary_a["kind"],
        "a": str(run_a),
        "b": str(run_b),
        "policy_a": summary_a["policy"],
        "policy_b": summary_b["policy"],
    }
    if summary_a["kind"] == "sim":
        a = {r["seed"]: r["success"] for r in table_a.to_pylist()}
        b = {r["seed"]: r["success"] for r in table_b.to_pylist()}
        shared = sorted(set(a) & set(b))
        if not shared:
            raise EvalError("the runs share no seeds")
        counts = paired_counts([a[s] for s in shared], [b[s] for s in shared])
        diff = paired_difference_interval(counts)
        out.update(
            shared_seeds=len(shared),
            success_rate_a=(counts.both + counts.only_a) / counts.n,
            success_rate_b=(counts.both + counts.only_b) / counts.n,
            difference=diff.estimate,
            difference_newcombe95=[diff.low, diff.high],
            discordant={"only_a": counts.only_a, "only_b": counts.only_b},
            mcnemar_exact_p=mcnemar_exact(counts.only_a, counts.only_b),
        )
        return out
    rows_a = {r["episode"]: r for r in table_a.to_pylist()}
    rows_b = {r["episode"]: r for r in table_b.to_pylist()}
    shared = sorted(set(rows_a) & set(rows_b))
    if not shared:
        raise EvalError("the runs share no episodes")
    first_a, first_b = rows_a[shared[0]], rows_b[shared[0]]
    keys = [
        k
        for k in first_a
        if k.startswith("one_step/")
        and ("/mse/" in k or "/nmse" in k or "/l1/" in k or k.endswith("arm_mse_mean"))
        and isinstance(first_a[k], float)
        and isinstance(first_b.get(k), float)
    ]
    out["shared_episodes"] = len(shared)
    out["difference_a_minus_b"] = {
        k: float(np.mean([rows_a[e][k] - rows_b[e][k] for e in shared])) for k in keys
    }
    return out


def compare_rows(result: dict) -> list[tuple[str, str]]:
    """``compare_runs``' result as (figure, value) rows for a table."""
    rows = [
        (
            "runs",
            f"A = {result['a']} ({result['policy_a']}); B = {result['b']} ({result['policy_b']})",
        )
    ]
    if result["kind"] == "sim":
        low, high = result["difference_newcombe95"]
        rows += [
            ("shared seeds", str(result["shared_seeds"])),
            ("success rate A", f"{result['success_rate_a']:.1%}"),
            ("success rate B", f"{result['success_rate_b']:.1%}"),
            ("A - B (Newcombe 95%)", f"{result['difference']:+.1%} [{low:+.1%}, {high:+.1%}]"),
            (
                "discordant (only A / only B)",
                f"{result['discordant']['only_a']} / {result['discordant']['only_b']}",
            ),
            ("exact McNemar p", f"{result['mcnemar_exact_p']:.3g}"),
        ]
        return rows
    rows.append(("shared episodes", str(result["shared_episodes"])))
    rows += [(f"A - B {k}", f"{v:+.4g}") for k, v in result["difference_a_minus_b"].items()]
    return rows
