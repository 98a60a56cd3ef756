"""Labels judged by the policy trained on them (UniPi's setting, in miniature).

Expert episodes with video are split into an annotated part (the first ``annotated`` kept
episodes, with actions) and the rest, treated as action-free. An inverse-dynamics model is
trained on the annotated part only and labels the rest. The same policy recipe is trained
three times and each is scored in simulation on the same seeds:

- (a) the annotated part only;
- (b) the annotated part plus the labeled episodes;
- (c) every episode with its true actions.

Label usefulness = (b - a) / (c - a): 1 when labels are as good as the true actions, 0 when
they add nothing, negative when they hurt. It means something only where (c) beats (a).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from evaluators.sim_env import DoorEnvConfig
from pipelines.augment import AugmentConfig, augment
from pipelines.collect import CollectConfig, collect
from pipelines.evaluate import SimEvalConfig, compare_runs, eval_sim
from pipelines.shards import ExecutorConfig
from pipelines.train import TrainConfig, train_side_by_side

ARMS = {
    "a": "annotated only",
    "b": "annotated + IDM-labeled",
    "c": "all, true actions",
}


@dataclass
class DownstreamConfig:
    out: Path
    seeds: int = 40  # expert seeds recorded with video (failed episodes dropped)
    annotated: int = 10  # the first kept episodes keep their actions; the rest are labeled
    image_size: int = 64  # camera resolution of the recording, px
    idm_image_size: int = 48  # the IDM's input resolution, px
    idm_steps: int = 1500
    idm_lr: float = 1e-3
    preset: str = "door-state"
    train_steps: int | None = None  # None: the preset's
    eval_seeds: int = 30
    eval_seed: int = 1000
    placement: str = "wide"
    executor: ExecutorConfig = field(default_factory=lambda: ExecutorConfig(workers=2))


@dataclass
class DownstreamResult:
    episodes: int  # kept expert episodes with video
    annotated: list[int]
    label_score: dict  # score_labels' summary over the labeled (non-annotated) episodes
    sims: dict[str, dict]  # arm -> eval sim summary
    comparisons: dict[str, dict]  # "b-a", "c-a", "b-c" -> compare_runs
    usefulness: float | None  # (b - a) / (c - a); None when c == a


def _record(cfg: DownstreamConfig, root: Path, say: Callable[[str], None]) -> Path:
    env = DoorEnvConfig(placement=cfg.placement, image_size=cfg.image_size)
    report = collect(
        CollectConfig(
            root / "videos", cfg.seeds, 0, env=env, executor=cfg.executor, drop_failed=True
        )
    )
    say(f"recorded {report.episodes} episodes with video: {report.describe()}")
    if report.episodes <= cfg.annotated:
        raise ValueError(
            f"{root / 'videos'}: {report.episodes} kept episodes, not more than the "
            f"{cfg.annotated} annotated ones: nothing left to label"
        )
    return report.out


def _label(
    cfg: DownstreamConfig, root: Path, videos: Path, annotated: list[int]
) -> tuple[Path, dict]:
    """IDM trained on the annotated episodes; labels of the others (annotated keep theirs)."""
    from labelers.idm import TrainSettings
    from pipelines.idm import IDMTrainConfig, train_on_dataset
    from pipelines.label import LabelConfig, ScoreConfig, label, make_action_free, score_labels

    settings = TrainSettings(steps=cfg.idm_steps, lr=cfg.idm_lr, val_every=cfg.idm_steps // 4)
    idm = root / "idm"
    train_on_dataset(
        IDMTrainConfig(
            videos, idm, image_size=cfg.idm_image_size, settings=settings, episodes=annotated
        )
    )
    action_free = make_action_free(videos, root / "action_free")
    labeled = root / "labeled"
    label(LabelConfig(action_free, labeled, idm, executor=cfg.executor, annotated=annotated))
    scored = [e for e in range(_episode_count(videos)) if e not in set(annotated)]
    score = score_labels(ScoreConfig(labeled, action_free, root / "label_score", episodes=scored))
    return labeled, score


def _episode_count(dataset: Path) -> int:
    from pipelines.dataset_io import open_dataset

    return len(open_dataset(dataset).episodes)


def _with_handles(cfg: DownstreamConfig, source: Path, out: Path) -> Path:
    augment(
        AugmentConfig(
            source=source,
            out=out,
            as_environment_state=True,
            videos=False,
            executor=cfg.executor,
        )
    )
    return out


def run_downstream(cfg: DownstreamConfig, say: Callable[[str], None] = print) -> DownstreamResult:
    """Every step under ``cfg.out`` (videos/, idm/, action_free/, labeled/, label_score/,
    true_handles/, mixed_handles/, act_{a,b,c}/, sim_{a,b,c}/)."""
    root = Path(cfg.out)
    root.mkdir(parents=True, exist_ok=True)
    videos = _record(cfg, root, say)
    annotated = list(range(cfg.annotated))
    labeled, score = _label(cfg, root, videos, annotated)
    say(f"labels of the other episodes: held-out R2 mean {score['r2_mean']:.2f}")
    true_data = _with_handles(cfg, videos, root / "true_handles")
    mixed_data = _with_handles(cfg, labeled, root / "mixed_handles")
    train = {"a": (true_data, annotated), "b": (mixed_data, None), "c": (true_data, None)}
    checkpoints = train_side_by_side(
        {
            arm: TrainConfig(
                data, root / f"act_{arm}", preset=cfg.preset, steps=cfg.train_steps, episodes=eps
            )
            for arm, (data, eps) in train.items()
        }
    )
    sims = {}
    for arm, (data, _) in train.items():
        sims[arm] = eval_sim(
            SimEvalConfig(
                policy=f"lerobot:{checkpoints[arm]}",
                out=root / f"sim_{arm}",
                episodes=cfg.eval_seeds,
                seed=cfg.eval_seed,
                max_steps=200,
                workers=cfg.executor.workers,
                placement=cfg.placement,
                dataset=data,
            )
        )
        say(f"({arm}) {ARMS[arm]}: {sims[arm]['successes']}/{sims[arm]['episodes']}")
    pairs = {"b-a": ("b", "a"), "c-a": ("c", "a"), "b-c": ("b", "c")}
    comparisons = {
        k: compare_runs(root / f"sim_{x}", root / f"sim_{y}") for k, (x, y) in pairs.items()
    }
    return DownstreamResult(
        episodes=_episode_count(videos),
        annotated=annotated,
        label_score=score,
        sims=sims,
        comparisons=comparisons,
        usefulness=label_usefulness(*(sims[arm]["success_rate"] for arm in "abc")),
    )


def label_usefulness(a: float, b: float, c: float) -> float | None:
    """(b - a) / (c - a) of three success rates; None when c == a (the ratio means nothing)."""
    return None if c == a else (b - a) / (c - a)
