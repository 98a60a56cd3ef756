"""Does the data change a policy? Handle features and IDM labels judged by the policies
trained on them, on one set of expert episodes with video (UniPi's setting, in miniature).

The episodes (wide door placement, failed ones dropped) are split into an annotated part (the
first ``annotated`` episodes, with actions) and the rest, treated as action-free. An
inverse-dynamics model is trained on the annotated part only and labels the rest. The same
policy recipe (handle features as ``observation.environment_state``) is trained on

- (a) the annotated part only;
- (b) the annotated part plus the labeled episodes;
- (c) every episode with its true actions;
- and, for the handle-feature ablation, (blind) every episode with true actions and the
  end-effector position in place of the handle features;

and each is scored in simulation on the same seeds. Label usefulness = (b - a) / (c - a): 1
when labels are as good as the true actions, 0 when they add nothing, negative when they hurt;
it means something only where (c) beats (a). The labeled videos are also executed by the IDM
closed-loop (``follow``) beside the true actions.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from demoforge.errors import OptionError
from demoforge.evaluators.sim_env import DoorEnvConfig
from demoforge.pipelines.augment import AugmentConfig, augment
from demoforge.pipelines.collect import CollectConfig, CollectReport, collect
from demoforge.pipelines.evaluate import SimEvalConfig, compare_runs, eval_sim
from demoforge.pipelines.machinery.shards import ExecutorConfig
from demoforge.pipelines.train import TrainConfig, train_side_by_side

ARMS = {
    "a": "annotated only",
    "b": "annotated + IDM-labeled",
    "c": "all, true actions",
    "blind": "all, true actions, no handle features",
}
PAIRS = {"c-blind": ("c", "blind"), "b-a": ("b", "a"), "c-a": ("c", "a"), "b-c": ("b", "c")}


@dataclass
class DownstreamConfig:
    out: Path
    seeds: int = 60  # expert seeds recorded with video (failed episodes dropped)
    annotated: int = 10  # the first kept episodes keep their actions; the rest are labeled
    camera: str = "agentview"  # the one camera recorded, which the IDM learns from
    image_size: int = 64  # camera resolution of the recording, px
    idm_image_size: int = 48  # the IDM's input resolution, px
    idm_steps: int = 1500
    idm_lr: float = 1e-3
    idm_shift: int = 0  # random-shift augmentation of the IDM's frames, px
    preset: str = "door-state"
    train_steps: int | None = None  # None: the preset's
    eval_seeds: int = 30
    eval_seed: int = 1000
    eval_max_steps: int = 200
    max_steps: int = 300  # frames per recorded episode at most
    follow_episodes: int = 10  # labeled episodes also scored in simulation (replay, follow)
    placement: str = "wide"
    arms: tuple[str, ...] = tuple(ARMS)
    executor: ExecutorConfig = field(default_factory=lambda: ExecutorConfig(workers=2))


@dataclass
class DownstreamResult:
    recorded: CollectReport
    annotated: list[int]
    label_score: dict  # score_labels' summary over every labeled (non-annotated) episode
    sim_score: dict | None  # the same with open-loop replay and follow on a few of them
    sims: dict[str, dict]  # arm -> eval sim summary
    comparisons: dict[str, dict]  # "b-a", ... -> compare_runs of the two arms
    usefulness: float | None  # (b - a) / (c - a); None when c == a or an arm is missing


def _record(cfg: DownstreamConfig, root: Path) -> CollectReport:
    env = DoorEnvConfig(placement=cfg.placement, image_size=cfg.image_size, cameras=(cfg.camera,))
    report = collect(
        CollectConfig(
            out=root / "videos",
            episodes=cfg.seeds,
            seed=0,
            max_steps=cfg.max_steps,
            env=env,
            executor=cfg.executor,
            drop_failed=True,
        )
    )
    if report.episodes <= cfg.annotated:
        raise OptionError(
            f"{report.out}: {report.episodes} kept episodes, not more than the "
            f"{cfg.annotated} annotated ones: nothing left to label"
        )
    return report


def _label(cfg: DownstreamConfig, root: Path, videos: Path, annotated: list[int], episodes: int):
    """IDM trained on the annotated episodes; labels of the others (annotated keep theirs);
    their scores, and a few of them executed in simulation open-loop and followed."""
    from demoforge.labelers.idm import TrainSettings
    from demoforge.pipelines.idm import IDMTrainConfig, train_on_dataset
    from demoforge.pipelines.label import (
        LabelConfig,
        ScoreConfig,
        label,
        make_action_free,
        score_labels,
    )

    settings = TrainSettings(
        steps=cfg.idm_steps, lr=cfg.idm_lr, val_every=cfg.idm_steps // 4, shift=cfg.idm_shift
    )
    idm = root / "idm"
    train_on_dataset(
        IDMTrainConfig(
            videos, idm, image_size=cfg.idm_image_size, settings=settings, episodes=annotated
        )
    )
    action_free = make_action_free(videos, root / "action_free")
    labeled = root / "labeled"
    label(LabelConfig(action_free, labeled, idm, executor=cfg.executor, annotated=annotated))
    held = [e for e in range(episodes) if e not in set(annotated)]
    score = score_labels(ScoreConfig(labeled, action_free, root / "label_score", episodes=held))
    sim_score = None
    if cfg.follow_episodes:
        sim_score = score_labels(
            ScoreConfig(
                labeled,
                action_free,
                root / "label_score_sim",
                sim=True,
                workers=cfg.executor.workers,
                episodes=held[: cfg.follow_episodes],
                follow_idm=idm,
            )
        )
    return labeled, score, sim_score


def _state_dataset(cfg: DownstreamConfig, source: Path, out: Path, features: str) -> Path:
    augment(
        AugmentConfig(
            source=source,
            out=out,
            feature_source=features,
            as_environment_state=True,
            videos=False,
            executor=cfg.executor,
        )
    )
    return out


def _train_and_score(cfg: DownstreamConfig, root: Path, data: dict) -> dict[str, dict]:
    """``data``: arm -> (training dataset, episodes or None); returns arm -> eval summary."""
    checkpoints = train_side_by_side(
        {
            arm: TrainConfig(
                path, root / f"act_{arm}", preset=cfg.preset, steps=cfg.train_steps, episodes=eps
            )
            for arm, (path, eps) in data.items()
        }
    )
    return {
        arm: eval_sim(
            SimEvalConfig(
                policy=f"lerobot:{checkpoints[arm]}",
                out=root / f"sim_{arm}",
                episodes=cfg.eval_seeds,
                seed=cfg.eval_seed,
                max_steps=cfg.eval_max_steps,
                executor=ExecutorConfig(workers=cfg.executor.workers),
                placement=cfg.placement,
                dataset=path,
            )
        )
        for arm, (path, _) in data.items()
    }


def run_downstream(cfg: DownstreamConfig, say: Callable[[str], None] = print) -> DownstreamResult:
    """Every step under ``cfg.out`` (videos/, idm/, action_free/, labeled/, label_score*/,
    state_<arm>/, act_<arm>/, sim_<arm>/); ``say`` is told of each step's outcome."""
    root = Path(cfg.out)
    root.mkdir(parents=True, exist_ok=True)
    recorded = _record(cfg, root)
    say(f"recorded {recorded.episodes} episodes with video: {recorded.describe()}")
    annotated = list(range(cfg.annotated))
    labeled, score, sim_score = _label(cfg, root, recorded.out, annotated, recorded.episodes)
    say(f"labels of {score['episodes']} episodes: R2 mean {score['r2_mean']:.2f}")
    true_data = _state_dataset(cfg, recorded.out, root / "state_true", "handles")
    data = {"a": (true_data, annotated), "c": (true_data, None)}
    if "b" in cfg.arms:
        data["b"] = (_state_dataset(cfg, labeled, root / "state_labeled", "handles"), None)
    if "blind" in cfg.arms:
        data["blind"] = (_state_dataset(cfg, recorded.out, root / "state_blind", "eef"), None)
    data = {arm: data[arm] for arm in cfg.arms}
    sims = _train_and_score(cfg, root, data)
    comparisons = {
        pair: compare_runs(root / f"sim_{x}", root / f"sim_{y}")
        for pair, (x, y) in PAIRS.items()
        if x in sims and y in sims
    }
    rates = [sims[arm]["success_rate"] if arm in sims else None for arm in "abc"]
    return DownstreamResult(
        recorded=recorded,
        annotated=annotated,
        label_score=score,
        sim_score=sim_score,
        sims=sims,
        comparisons=comparisons,
        usefulness=None if None in rates else label_usefulness(*rates),
    )


def label_usefulness(a: float, b: float, c: float) -> float | None:
    """(b - a) / (c - a) of three success rates; None when c == a (the ratio means nothing)."""
    return None if c == a else (b - a) / (c - a)
