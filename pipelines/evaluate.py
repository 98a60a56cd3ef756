"""``demoforge eval``: score a policy in simulation and offline, and compare two runs.

A run folder holds ``episodes.parquet`` (one row per episode), ``summary.json`` and, for
simulation, ``videos/`` of the first K episodes and an optional ``eval.rrd``.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from evaluators.criteria import get_criterion
from evaluators.observations import ObservationError, ObservationSpec
from evaluators.offline import OfflineScores, phases_of, score_actions
from evaluators.rollout import Rollout, run_episode
from evaluators.sim_env import ACTION_NAMES, SUPPORTED_ENVS, DoorEnvConfig
from evaluators.stats import (
    mcnemar_exact,
    paired_counts,
    paired_difference_interval,
    wilson_interval,
)
from pipelines.atomic import atomic_output_dir
from pipelines.dataset_io import DatasetView, open_dataset, read_video_frames
from pipelines.recordings import merge_recordings
from pipelines.shards import ExecutorConfig, Shard, default_shard_size, plan_shards, run_sharded


class EvalError(ValueError):
    """Bad evaluation input: unknown env or criterion, missing runs, mismatched runs."""


@dataclass
class SimEvalConfig:
    policy: str
    out: Path
    env: str = "door"
    episodes: int = 50
    seed: int = 1000
    max_steps: int = 500
    workers: int = 1
    success: str = "env"
    threshold: float = 0.9
    videos: int = 0
    rrd: bool = False
    dataset: Path | None = None  # the dataset the policy was trained on (observation layout)
    executor: str = "local"  # where shards run: local processes or ray
    ray_address: str | None = None
    resume: bool = False
    shard_size: int | None = None


@dataclass
class EpisodeResult:
    episode: int
    seed: int
    success: bool
    steps: int
    max_door_openness: float
    final_door_openness: float
    episode_return: float
    wall_time_s: float


def observation_spec(policy, dataset: Path | None) -> ObservationSpec:
    """Observations as in the training dataset: its info.json when given, else what the
    policy declares (LeRobot input features), else the 16-d state without cameras."""
    if dataset is not None:
        view = open_dataset(dataset)
        return ObservationSpec.from_features(view.features, view.fps)
    if hasattr(policy, "observation_spec"):
        return policy.observation_spec()
    return ObservationSpec(cameras=())


_WORKER: dict = {}


def _worker_state(cfg: SimEvalConfig, policy=None):
    """(env, env config, policy, spec), built once per process (``policy``: one already
    built in this process, so that it is not loaded twice)."""
    key = (cfg.policy, str(cfg.dataset), cfg.videos > 0)
    if key not in _WORKER:
        import torch

        from evaluators.policies.registry import make_policy
        from evaluators.sim_env import make_door_env

        torch.set_num_threads(1)  # same numerics whatever the worker count
        policy = policy or make_policy(cfg.policy)
        spec = observation_spec(policy, cfg.dataset)
        cameras = spec.cameras or (("agentview",) if cfg.videos > 0 else ())
        env_cfg = DoorEnvConfig(cameras=cameras, image_size=spec.image_size, horizon=cfg.max_steps)
        _WORKER.clear()
        _WORKER[key] = (make_door_env(env_cfg), env_cfg, policy, spec)
    return _WORKER[key]


def _eval_one(args: tuple[SimEvalConfig, int]) -> tuple[EpisodeResult, Rollout | None]:
    cfg, episode = args
    import torch

    env, env_cfg, policy, spec = _worker_state(cfg)
    criterion = get_criterion(cfg.success)
    seed = cfg.seed + episode
    torch.manual_seed(seed)
    rollout = run_episode(
        env,
        env_cfg,
        policy,
        seed,
        cfg.max_steps,
        settle_steps=1,
        success=lambda e, openness: criterion(e, openness, cfg.threshold),
        spec=spec,
        keep_images=episode < cfg.videos,
    )
    result = EpisodeResult(
        episode=episode,
        seed=seed,
        success=rollout.success,
        steps=rollout.steps,
        max_door_openness=float(rollout.openness.max()),
        final_door_openness=float(rollout.openness[-1]),
        episode_return=float(rollout.rewards.sum()),
        wall_time_s=rollout.wall_time_s,
    )
    keep = episode < cfg.videos or cfg.rrd
    return result, (rollout if keep else None)


def eval_shard(cfg: SimEvalConfig, shard: Shard, shard_dir: Path) -> dict:
    """Worker: the episodes of one shard of seeds; rows, videos and rollouts of its own."""
    rows, kept = [], []
    _, _, _, spec = _worker_state(cfg)
    for episode in shard.items:
        result, rollout = _eval_one((cfg, episode))
        rows.append(asdict(result))
        if rollout is None:
            continue
        if episode < cfg.videos:
            for cam, frames in rollout.images.items():
                path = shard_dir / "videos" / f"episode_{episode:03d}_{cam}.mp4"
                write_video(frames, path, spec.fps)
        if cfg.rrd:
            kept.append((result, rollout))
    pq.write_table(pa.Table.from_pylist(rows), shard_dir / "episodes.parquet")
    if kept:
        _log_rollouts(shard_dir / "eval.rrd", kept, recording=Path(cfg.out).name)
    return {"episodes": len(rows), "successes": int(sum(r["success"] for r in rows))}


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
    from evaluators.policies.registry import make_policy

    if cfg.env not in SUPPORTED_ENVS:
        raise EvalError(f"unknown env {cfg.env!r}; supported: {', '.join(SUPPORTED_ENVS)}")
    get_criterion(cfg.success)
    policy = make_policy(cfg.policy)  # fail here, before any output, on a bad policy
    spec = observation_spec(policy, cfg.dataset)
    if hasattr(policy, "config"):  # a LeRobot policy: its inputs must be in the spec
        provided = {
            "observation.state",
            *spec.handle_keys,
            *(f"observation.images.{c}" for c in spec.cameras),
        }
        missing = sorted(set(policy.config.input_features) - provided)
        if missing:
            raise ObservationError(
                f"the env cannot provide the policy's input features: {', '.join(missing)}"
            )
    return policy, spec


def eval_sim(cfg: SimEvalConfig, on_episodes: Callable[[int, int], None] | None = None) -> dict:
    """Roll ``cfg.policy`` out for ``cfg.episodes`` seeds, as shards of seeds (see
    ``pipelines.shards``), and write the run folder. ``on_episodes(n, successes)`` is called
    as each shard finishes."""
    policy, spec = _validate_sim(cfg)
    if cfg.workers <= 1 and cfg.executor == "local":  # shards run here: reuse the policy
        _WORKER.clear()
        _worker_state(cfg, policy)
    episodes = list(range(cfg.episodes))
    shard_size = cfg.shard_size or default_shard_size(len(episodes), max_size=25)
    fingerprint = {
        "step": "eval sim",
        **{k: v for k, v in asdict(cfg).items() if k not in _NOT_IN_FINGERPRINT},
        "shard_size": shard_size,
    }
    run_sharded(
        Path(cfg.out),
        fingerprint,
        plan_shards(episodes, shard_size),
        eval_shard,
        cfg,
        lambda done, tmp: _merge_sim(cfg, spec, done, tmp),
        executor=ExecutorConfig(cfg.executor, cfg.workers, cfg.ray_address),
        resume=cfg.resume,
        on_shard=(lambda _s, summary, _r: on_episodes(summary["episodes"], summary["successes"]))
        if on_episodes
        else None,
        noun="episodes",
        inputs=[p for p in (cfg.dataset,) if p is not None],
    )
    return json.loads((Path(cfg.out) / "summary.json").read_text())


_NOT_IN_FINGERPRINT = ("out", "workers", "executor", "ray_address", "resume")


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


def sim_summary(cfg: SimEvalConfig, results: list[EpisodeResult], spec: ObservationSpec) -> dict:
    successes = sum(r.success for r in results)
    interval = wilson_interval(successes, len(results))
    steps = np.array([r.steps for r in results])
    return {
        "kind": "sim",
        "policy": cfg.policy,
        "env": {
            "name": cfg.env,
            "task": "robosuite Door, Panda, OSC_POSE delta, 20 Hz",
            "max_steps": cfg.max_steps,
        },
        "observation": {
            "state_names": list(spec.state_names),
            "cameras": list(spec.cameras),
            "image_size": spec.image_size,
        },
        "criterion": cfg.success,
        "threshold": cfg.threshold,
        "episodes": len(results),
        "seeds": [r.seed for r in results],
        "successes": successes,
        "success_rate": interval.estimate,
        "success_rate_wilson95": [interval.low, interval.high],
        "steps_mean": float(steps.mean()),
        "steps_median": float(np.median(steps)),
    }


# --- offline ----------------------------------------------------------------------------


@dataclass
class OfflineEvalConfig:
    policy: str
    dataset: Path
    out: Path
    episodes: list[int] | None = None


@dataclass
class OfflineEpisode:
    episode: int
    predicted: np.ndarray  # (T, 7)
    recorded: np.ndarray  # (T, 7)
    phases: np.ndarray  # (T,) int, index into PHASES
    chunk_errors: list[np.ndarray] = field(default_factory=list)  # each (H,) per-step MSE


def _episode_openness(view: DatasetView, episode: int) -> np.ndarray:
    if "observation.door_openness" in view.features:
        return view.column(episode, "observation.door_openness").reshape(-1)
    from extractors.episode_features import episode_features

    extras = view.extras(episode)
    return episode_features(episode, extras.model_path, extras.states).handle[:, 6]


def _dataset_observations(view: DatasetView, episode: int, spec: ObservationSpec) -> list[dict]:
    """Per-frame observations for ``spec`` from the dataset's columns (state reordered by name)."""
    names = list(view.features["observation.state"].get("names") or [])
    missing = [n for n in spec.state_names if n not in names]
    if missing:
        raise ObservationError(f"{view.root}: observation.state lacks the policy's names {missing}")
    state = view.column(episode, "observation.state")[:, [names.index(n) for n in spec.state_names]]
    columns = {"observation.state": state.astype(np.float32)}
    for key in spec.handle_keys:
        if key not in view.features:
            raise ObservationError(f"{view.root}: the policy needs {key}, which the dataset lacks")
        columns[key] = view.column(episode, key).reshape(len(state), -1).astype(np.float32)
    ep = view.episode(episode)
    for cam in spec.cameras:
        key = f"observation.images.{cam}"
        if key not in view.features:
            raise ObservationError(f"{view.root}: the policy needs {key}, which the dataset lacks")
        columns[key] = read_video_frames(*ep.videos[key])
    return [{k: v[t] for k, v in columns.items()} for t in range(len(state))]


def _offline_episode(policy, view: DatasetView, episode: int, env=None) -> OfflineEpisode:
    recorded = view.column(episode, "action")
    openness = _episode_openness(view, episode)
    phases = phases_of(openness, recorded[:, -1])
    predicted = np.empty_like(recorded)
    chunks: list[np.ndarray] = []
    if getattr(policy, "needs_sim", False):
        from extractors.scene import read_model_xml

        extras = view.extras(episode)
        env.reset_from_xml_string(read_model_xml(extras.model_path))
        policy.reset(env)
        for t in range(len(recorded)):
            env.sim.set_state_from_flattened(extras.states[t])
            env.sim.forward()
            predicted[t] = policy.act({})
    else:
        spec = (
            policy.observation_spec(view.fps)
            if hasattr(policy, "observation_spec")
            else ObservationSpec(cameras=())
        )
        observations = _dataset_observations(view, episode, spec)
        policy.reset(None)
        for t, obs in enumerate(observations):
            predicted[t] = policy.act(obs)
        if hasattr(policy, "predict_chunk"):
            step = policy.chunk_stride
            for t in range(0, len(recorded), step):
                chunk = policy.predict_chunk(observations[t])
                horizon = min(len(chunk), len(recorded) - t)
                chunks.append(((chunk[:horizon] - recorded[t : t + horizon]) ** 2).mean(axis=1))
    return OfflineEpisode(episode, predicted, recorded, phases, chunks)


def eval_offline(cfg: OfflineEvalConfig, on_episode: Callable[[int], None] | None = None) -> dict:
    """Score ``cfg.policy``'s actions against the recorded ones of held-out episodes."""
    from evaluators.policies.registry import make_policy

    view = open_dataset(cfg.dataset)
    episodes = cfg.episodes or [e.index for e in view.episodes]
    for ep in episodes:
        view.episode(ep)  # raises for episodes that do not exist
    policy = make_policy(cfg.policy)
    env = None
    if getattr(policy, "needs_sim", False):
        from evaluators.sim_env import make_door_env

        env = make_door_env(DoorEnvConfig(cameras=()))
    names = list(view.features["action"].get("names") or ACTION_NAMES)
    with atomic_output_dir(Path(cfg.out)) as tmp:
        tmp.mkdir(parents=True)
        scored: list[OfflineEpisode] = []
        rows = []
        for ep in episodes:
            result = _offline_episode(policy, view, ep, env)
            scored.append(result)
            s = score_actions(result.predicted, result.recorded, result.phases, names)
            rows.append({"episode": ep, "frames": len(result.recorded), **s.flat()})
            if on_episode:
                on_episode(ep)
        pq.write_table(pa.Table.from_pylist(rows), tmp / "episodes.parquet")
        total = score_actions(
            np.concatenate([r.predicted for r in scored]),
            np.concatenate([r.recorded for r in scored]),
            np.concatenate([r.phases for r in scored]),
            names,
        )
        summary = offline_summary(cfg, episodes, total, scored)
        (tmp / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def offline_summary(
    cfg: OfflineEvalConfig, episodes: list[int], total: OfflineScores, scored: list[OfflineEpisode]
) -> dict:
    summary = {
        "kind": "offline",
        "policy": cfg.policy,
        "dataset": str(cfg.dataset),
        "episodes": episodes,
    }
    summary.update(total.to_dict())
    chunks = [c for r in scored for c in r.chunk_errors]
    if chunks:
        horizon = max(len(c) for c in chunks)
        by_step = [float(np.mean([c[h] for c in chunks if len(c) > h])) for h in range(horizon)]
        summary["chunk_mse_by_horizon"] = by_step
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
    keys = [
        k for k in rows_a[shared[0]] if k.startswith(("mse/", "l1/")) and k in rows_b[shared[0]]
    ]
    out["shared_episodes"] = len(shared)
    out["difference_a_minus_b"] = {
        k: float(np.mean([rows_a[e][k] - rows_b[e][k] for e in shared])) for k in keys
    }
    return out
