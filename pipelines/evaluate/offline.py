"""``eval offline``: score a policy's actions against the recorded ones of held-out episodes
(one-step, whole-chunk and open-loop queue errors beside the constant predictor), checked
against the checkpoint's training episodes."""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from demoforge.evaluators.observations import ENVIRONMENT_STATE, ObservationError, ObservationSpec
from demoforge.evaluators.offline import (
    chunk_mse_by_horizon,
    chunk_targets,
    constant_baseline,
    phases_of,
    score_actions,
)
from demoforge.evaluators.policies.base import (
    as_chunking,
    declared_observation_spec,
    lerobot_config,
    needs_sim,
)
from demoforge.evaluators.policies.registry import spec_usage
from demoforge.evaluators.sim_env import (
    ACTION_NAMES,
    DoorEnvConfig,
)
from demoforge.extractors.state_layout import declared_names
from demoforge.options import (
    EPISODES,
    input_path,
    option,
    output_path,
    render_episode_spec,
)
from demoforge.pipelines.evaluate.sim import TRUST_REMOTE_CODE_HELP, EvalError
from demoforge.pipelines.machinery.atomic import atomic_output_dir
from demoforge.pipelines.machinery.dataset_io import (
    DatasetView,
    open_dataset,
    read_video_frames,
)
from demoforge.pipelines.machinery.guard import guarded
from demoforge.pipelines.machinery.policy_io import policy_paths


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
    from demoforge.extractors.episode_features import episode_features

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
    from demoforge.extractors.handle_features import HANDLE_FEATURE_NAMES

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
    from demoforge.evaluators.sim_env import reset_to_state, set_state
    from demoforge.extractors.scene import read_model_xml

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
    from demoforge.pipelines.machinery.policy_io import make_policy

    view = open_dataset(cfg.dataset)
    if "action" not in view.features:
        raise EvalError(
            f"{cfg.dataset}: no action column to score against (an action-free dataset: "
            "label it first, or score its labels with label score)"
        )
    episodes = cfg.episodes or [e.index for e in view.episodes]
    for ep in episodes:
        view.episode(ep)  # raises for episodes that do not exist
    policy = make_policy(cfg.policy)
    _check_action_width(policy, view)
    held_out = held_out_check(cfg, view, episodes, policy)
    env = None
    if needs_sim(policy):
        from demoforge.evaluators.sim_env import make_door_env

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
