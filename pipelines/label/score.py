"""Scoring labels against the true actions (R², per-phase error, gripper switch timing) and by
re-executing them in the simulator beside the true and zero actions (``score_labels``)."""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from demoforge.cache import BoundedCache
from demoforge.data_cards.card import read_card_meta
from demoforge.errors import OptionError
from demoforge.options import (
    EPISODES,
    input_path,
    option,
    output_path,
)
from demoforge.pipelines.label.action_free import (
    LabelError,
    check_ground_truth_source,
    ground_truth_paths,
    read_ground_truth,
)
from demoforge.pipelines.machinery.atomic import atomic_output_dir
from demoforge.pipelines.machinery.dataset_io import (
    DatasetView,
    open_dataset,
)
from demoforge.pipelines.machinery.guard import guarded

_SIM_ENVS: BoundedCache = BoundedCache(2, on_evict=lambda env: env.close())  # by env config


def reexecute(args: tuple) -> dict:
    """Worker: execute ``actions`` (T, A) open-loop from an episode's saved state; returns
    success (the task criterion at the last frame), eef positions (T, 3) m, final openness."""
    from demoforge.evaluators.policies.replay import RecordedEpisode, ReplayPolicy

    env_cfg, model_xml, initial_state, actions = args
    recorded = RecordedEpisode(
        "labels", 0, np.asarray(actions), np.asarray(initial_state)[None], model_xml
    )
    return execute_for(env_cfg, ReplayPolicy(recorded), len(actions))


def execute_for(env_cfg, policy, steps: int) -> dict:
    """Worker side: run ``policy`` (which resets the env to its episode's saved state) for
    exactly ``steps`` frames on this process's env of ``env_cfg``; returns success (the task
    criterion at the last frame), eef positions (steps, 3) m and the final openness."""
    from demoforge.evaluators.rollout import run_episode
    from demoforge.evaluators.sim_env import make_door_env

    env = _SIM_ENVS.get(env_cfg, lambda: make_door_env(env_cfg))
    rollout = run_episode(env, env_cfg, policy, 0, steps, settle_steps=steps + 1, keep_images=False)
    return {
        "success": rollout.success,
        "eef": rollout.proprio[:, :3].astype(np.float64),
        "final_openness": float(rollout.openness[-1]),
    }


@dataclass
class ScoreConfig:
    labeled: Path = input_path(help="Dataset written by label.", positional=True)
    ground_truth: Path = input_path(
        help="ground_truth/actions.parquet, or the action-free dataset.", parse=ground_truth_paths
    )
    out: Path | None = output_path(None, "Score folder (default: LABELED_score next to LABELED).")
    sim: bool = option(False, "Also execute labeled, true and zero actions in simulation.")
    workers: int = option(1, "Processes for --sim.", minimum=1, execution=True)
    bootstrap: int = option(1000, cli=False)
    seed: int = option(0, cli=False)
    episodes: list[int] | None = option(  # None: every labeled one
        None,
        "Episodes to score, e.g. 18-36 (default: all): leave out annotated or failed ones.",
        codec=EPISODES,
    )
    follow: bool = option(
        False,
        "With --sim: also execute each video with the IDM closed-loop (UniPi): at every step it "
        "sees the live frame and the video's next frame. Beside it: the arm steered to the "
        "recorded end-effector poses, the bound of a motion IDM (idm train --motion-span).",
    )
    follow_idm: Path | None = input_path(  # given: follow each video with it (implies follow)
        None, "IDM for --follow (default: the one the card says labeled LABELED).", flag="idm"
    )

    def __post_init__(self) -> None:
        if self.out is None:
            self.out = Path(self.labeled).with_name(f"{Path(self.labeled).name}_score")
        if (self.follow or self.follow_idm is not None) and not self.sim:
            raise OptionError("--follow executes videos in simulation: add --sim")

    def following(self) -> Path | None:
        """The IDM that follows each video, or None."""
        if self.follow_idm is not None or not self.follow:
            return self.follow_idm
        return labeling_idm(Path(self.labeled))


def labeling_idm(labeled: Path) -> Path:
    """The IDM folder that the card of ``labeled`` says labeled it."""
    meta = read_card_meta(labeled)
    steps = [p for p in (meta.provenance if meta else []) if p.step == "label"]
    if not steps or not steps[-1].parameters.get("idm"):
        raise OptionError(f"{labeled}: the card names no IDM that labeled it; pass --idm MODEL")
    return Path(steps[-1].parameters["idm"])


def bootstrap_intervals(
    per_episode: list[tuple[np.ndarray, np.ndarray]],
    figures: Callable[[np.ndarray, np.ndarray], dict[str, float | None]],
    draws: int,
    seed: int,
) -> dict[str, tuple[float, float] | None]:
    """95% percentile interval of each of ``figures(pred, true)`` (name -> value or None)
    over episodes resampled with replacement, every figure from the same draws;
    ``per_episode``: (pred (T, A), true (T, A)) pairs. All None for one episode."""
    rng = np.random.default_rng(seed)
    values: dict[str, list[float]] = {}
    for _ in range(draws if len(per_episode) >= 2 else 0):
        pick = rng.integers(len(per_episode), size=len(per_episode))
        pred = np.concatenate([per_episode[i][0] for i in pick])
        true = np.concatenate([per_episode[i][1] for i in pick])
        for name, value in figures(pred, true).items():
            values.setdefault(name, [])
            if value is not None:
                values[name].append(value)
    names = figures(*per_episode[0]).keys() if per_episode else []
    return {
        name: (float(np.percentile(v, 2.5)), float(np.percentile(v, 97.5)))
        if (v := values.get(name))
        else None
        for name in names
    }


def _paired_actions(view: DatasetView, gt: dict[int, np.ndarray], names: list[str], where: str):
    """``{episode: (pred, true)}``, both (T-1, A): every frame but the last, which has no
    next frame to label from."""
    if "action" not in view.features:
        raise LabelError(f"{view.root}: no action column: not a labeled dataset")
    labeled_names = view.names("action")
    if labeled_names != names:
        raise LabelError(
            f"{view.root}: action names {labeled_names} differ from the ground truth's {names} ({where})"
        )
    pairs = {}
    for ep in view.episodes:
        if ep.index not in gt:
            raise LabelError(f"{where}: no ground-truth actions for episode {ep.index}")
        pred, true = view.column(ep.index, "action"), gt[ep.index]
        if pred.shape != true.shape:
            raise LabelError(
                f"{where}: episode {ep.index}: labeled actions {pred.shape} but ground truth {true.shape}"
            )
        pairs[ep.index] = (pred[:-1], true[:-1])
    return pairs


def _sim_env_config(view: DatasetView):
    from demoforge.evaluators.sim_env import DoorEnvConfig

    kwargs = view.dataset_meta.get("env_kwargs", {})
    return DoorEnvConfig(
        cameras=(),
        use_latch=bool(kwargs.get("use_latch", False)),
        control_freq=int(kwargs.get("control_freq", view.fps)),
    )


def _sim_scores(
    view: DatasetView, pairs: dict, gt: dict, workers: int, follow_idm: Path | None = None
) -> dict[int, dict]:
    """Per episode with saved states: labeled, true and zero actions executed open-loop from
    the initial state (and, with ``follow_idm``, the video followed by that IDM closed-loop
    and, where the dataset records eef poses, the arm steered to them: ``steer``, the bound of
    a pose IDM's following); success and mean / final eef distance (m) to the original
    episode."""
    from demoforge.extractors.scene import read_model_xml
    from demoforge.pipelines.label.follow import (
        follow_episode,
        follow_jobs,
        steer_episode,
        steer_jobs,
    )

    if not view.extras_dir.is_dir():
        raise LabelError(f"{view.extras_dir}: --sim needs extras/ with the saved initial states")
    env_cfg = _sim_env_config(view)
    jobs, keys = [], []
    for e in pairs:
        extras = view.extras(e)
        xml = read_model_xml(extras.model_path)
        true = gt[e]
        for kind, actions in (
            ("labeled", view.column(e, "action")),
            ("true", true),
            ("zero", np.zeros_like(true)),
        ):
            jobs.append((env_cfg, xml, extras.states[0], np.asarray(actions, dtype=np.float64)))
            keys.append((e, kind))
    results = _run_sim_jobs(view, reexecute, jobs, keys, workers)
    kinds = ["labeled", "true", "zero"]
    if follow_idm is not None:
        follow_cfg = _follow_env_config(view, env_cfg, follow_idm)
        jobs = follow_jobs(view, list(pairs), follow_idm, follow_cfg)
        results |= _run_sim_jobs(
            view, follow_episode, jobs, [(e, "follow") for e in pairs], workers
        )
        kinds.append("follow")
        steer = steer_jobs(view, list(pairs), gt, env_cfg)
        if steer is not None:
            keys = [(e, "steer") for e in pairs]
            results |= _run_sim_jobs(view, steer_episode, steer, keys, workers)
            kinds.append("steer")
    return _sim_rows(view, pairs, results, kinds)


def _follow_env_config(view: DatasetView, env_cfg, idm: Path):
    """``env_cfg`` rendering the IDM's camera at the dataset's video resolution."""

    from demoforge.labelers.idm import load_idm

    camera = load_idm(Path(idm)).cfg.camera
    size = int(view.features[f"observation.images.{camera}"]["shape"][0])
    return replace(env_cfg, cameras=(camera,), image_size=size)


def _run_sim_jobs(view: DatasetView, fn, jobs: list, keys: list, workers: int) -> dict:
    from demoforge.pipelines.machinery.shards import LocalExecutor

    results = {}
    for i, result in LocalExecutor(workers).imap_unordered(fn, jobs):
        if isinstance(result, BaseException):
            raise LabelError(
                f"{view.root}: episode {keys[i][0]}: executing {keys[i][1]} actions failed: {result}"
            )
        results[keys[i]] = result
    return results


def _sim_rows(view: DatasetView, pairs: dict, results: dict, kinds: list[str]) -> dict[int, dict]:
    from demoforge.pipelines.sources.handles import recorded_eef

    out = {}
    for e in pairs:
        original = recorded_eef(view, view.frames(e))
        if original is None:
            original = results[(e, "true")]["eef"]
        row = {}
        for kind in kinds:
            r = results[(e, kind)]
            n = min(len(r["eef"]), len(original))
            dist = np.linalg.norm(r["eef"][:n] - original[:n], axis=1)
            row[f"sim_success/{kind}"] = bool(r["success"])
            row[f"sim_eef_error_mean_m/{kind}"] = float(dist.mean())
            row[f"sim_eef_error_final_m/{kind}"] = float(dist[-1])
            row[f"sim_final_openness/{kind}"] = r["final_openness"]
        out[e] = row
    return out


def _sim_summary(sim: dict[int, dict]) -> dict:
    from demoforge.evaluators.stats import wilson_interval

    n = len(sim)
    summary = {"episodes": n}
    kinds = [
        k
        for k in ("labeled", "true", "zero", "follow", "steer")
        if f"sim_success/{k}" in next(iter(sim.values()))
    ]
    for kind in kinds:
        wins = sum(row[f"sim_success/{kind}"] for row in sim.values())
        interval = wilson_interval(wins, n)
        summary[kind] = {
            "successes": wins,
            "success_rate": interval.estimate,
            "success_rate_wilson95": [interval.low, interval.high],
            "eef_error_mean_m": float(
                np.mean([r[f"sim_eef_error_mean_m/{kind}"] for r in sim.values()])
            ),
            "eef_error_final_m": float(
                np.mean([r[f"sim_eef_error_final_m/{kind}"] for r in sim.values()])
            ),
        }
    true_rate = summary["true"]["success_rate"]
    for kind in ("labeled", "follow", "steer"):
        if kind in summary:
            rate = summary[kind]["success_rate"]
            summary[f"{kind}_over_true"] = rate / true_rate if true_rate else None
    return summary


def _diagnostic_columns(diagnostics: dict) -> dict:
    """Flat per-episode columns of ``labelers.idm.metrics.label_diagnostics``."""
    row = {f"gripper_switch/{k}": v for k, v in diagnostics["gripper_switch"].items()}
    for phase, figures in diagnostics["phases"].items():
        row[f"{phase}/frames"] = figures["frames"]
        row[f"{phase}/arm_mse"] = figures["arm_mse"]
        row.update({f"{phase}/bias/{k}": v for k, v in figures["bias"].items()})
    return row


def _diagnostic_summary(rows: list[dict]) -> dict:
    """Means over episodes of the per-phase arm MSE and the gripper switch offset: where
    the labels go wrong (approach vs grasp; closing early or late)."""
    summary = {}
    for key in ("approach/arm_mse", "grasp/arm_mse", "gripper_switch/offset_frames"):
        values = [r[key] for r in rows if r.get(key) is not None]
        summary[key] = float(np.mean(values)) if values else None
    offsets = [r.get("gripper_switch/offset_frames") for r in rows]
    summary["gripper_never_closed_episodes"] = sum(
        r.get("gripper_switch/labeled") is None and r.get("gripper_switch/true") is not None
        for r in rows
    )
    summary["gripper_switch_abs_offset_max"] = max(
        (abs(o) for o in offsets if o is not None), default=None
    )
    return summary


@guarded
def score_labels(cfg: ScoreConfig) -> dict:
    """Score ``cfg.labeled`` against ``cfg.ground_truth`` (and in simulation with ``sim``);
    writes ``score.parquet`` (one row per episode; also as ``episodes.parquet`` so that
    ``demoforge query`` reads the folder as an eval run) and ``summary.json``."""
    from demoforge.labelers.idm import action_metrics
    from demoforge.labelers.idm.metrics import label_diagnostics

    view = open_dataset(cfg.labeled)
    gt, names = read_ground_truth(cfg.ground_truth)
    pairs = _paired_actions(view, gt, names, str(cfg.ground_truth))
    check_ground_truth_source(cfg.ground_truth, view, sorted(pairs))
    if cfg.episodes is not None:
        missing = sorted(set(cfg.episodes) - set(pairs))
        if missing:
            raise LabelError(f"{cfg.labeled}: no labeled episodes {missing} to score")
        pairs = {e: pairs[e] for e in sorted(set(cfg.episodes))}
    rows = []
    for e, (pred, true) in pairs.items():
        m = action_metrics(pred, true, names)
        row = {
            "episode": e,
            "frames": m["frames"],
            "r2_mean": m["r2_mean"],
            "mse_mean": m["mse_mean"],
        }
        row.update({f"r2/{k}": v for k, v in m["r2"].items()})
        row.update({f"mse/{k}": v for k, v in m["mse"].items()})
        row["gripper_accuracy"] = m["gripper_accuracy"]
        row.update(_diagnostic_columns(label_diagnostics(pred, true, names)))
        rows.append(row)
    pooled = action_metrics(
        np.concatenate([p for p, _ in pairs.values()]),
        np.concatenate([t for _, t in pairs.values()]),
        names,
    )

    def figures(pred: np.ndarray, true: np.ndarray) -> dict[str, float | None]:
        r2 = action_metrics(pred, true, names)["r2"]
        return {**{f"r2/{n}": r2[n] for n in names}, "mse_mean": float(((pred - true) ** 2).mean())}

    intervals = bootstrap_intervals(list(pairs.values()), figures, cfg.bootstrap, cfg.seed)
    summary = {
        "policy": "idm labels",
        "labeled": str(cfg.labeled),
        "ground_truth": str(cfg.ground_truth),
        "episodes": len(rows),
        "scored_frames": "every frame but each episode's last (no next frame to label from)",
        **{
            k: pooled[k]
            for k in ("r2", "mse", "r2_mean", "r2_min", "mse_mean", "gripper_accuracy", "frames")
        },
        "bootstrap95_over_episodes": intervals,
        "diagnostics": _diagnostic_summary(rows),
    }
    if cfg.sim:
        sim = _sim_scores(view, pairs, gt, cfg.workers, cfg.following())
        for row in rows:
            row.update(sim[row["episode"]])
        summary["sim"] = _sim_summary(sim)
    keys = list(dict.fromkeys(k for row in rows for k in row))  # episodes may lack a phase
    table = pa.table({k: [row.get(k) for row in rows] for k in keys})
    with atomic_output_dir(Path(cfg.out)) as tmp:
        tmp.mkdir(parents=True)
        pq.write_table(table, tmp / "score.parquet")
        pq.write_table(table, tmp / "episodes.parquet")
        (tmp / "summary.json").write_text(json.dumps(summary, indent=2), encoding="utf-8")
    return summary
