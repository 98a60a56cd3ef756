"""What buys a frames-only IDM label R² on these CPUs: camera, resolution, frame gap,
random-shift and colour-jitter augmentation and more annotated episodes, each against the demo's setting in the
same run. One recording (wide placement, failed episodes dropped, two cameras); every variant
trains on the first ``annotated`` episodes and labels the held-out rest.

    python benchmarks/idm_quality.py [--seeds 40] [--steps 1000] [--variants base,64px,...] [--workers 2]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.results import write_result  # noqa: E402
from demoforge.evaluators.sim_env import DoorEnvConfig  # noqa: E402
from demoforge.labelers.idm import TrainSettings  # noqa: E402
from demoforge.pipelines.collect import CollectConfig, collect  # noqa: E402
from demoforge.pipelines.idm import IDMTrainConfig, train_on_dataset  # noqa: E402
from demoforge.pipelines.label import (  # noqa: E402
    LabelConfig,
    ScoreConfig,
    label,
    make_action_free,
    score_labels,
)
from demoforge.pipelines.machinery.shards import ExecutorConfig  # noqa: E402

CAMERAS = ("agentview", "robot0_eye_in_hand")


@dataclass(frozen=True)
class Variant:
    """One IDM setting; the defaults are the demo's (``pipelines.demo``: wrist camera, 48 px,
    frame gap 1, no shift or jitter, 10 annotated episodes, 1,000 steps)."""

    camera: str = "robot0_eye_in_hand"
    image_size: int = 48
    frame_gap: int = 1
    shift: int = 0
    jitter: float = 0.0
    annotated: int = 10
    steps: int | None = None  # None: --steps

    @property
    def tag(self) -> str:
        return (
            f"{self.camera}_{self.image_size}_k{self.frame_gap}_s{self.shift}_j{self.jitter}"
            f"_a{self.annotated}"
            f"_n{self.steps}"
        )


VARIANTS = {
    "base": Variant(),  # the demo's setting
    "agentview": Variant(camera="agentview"),
    "64px": Variant(image_size=64),
    "32px": Variant(image_size=32),
    "gap2": Variant(frame_gap=2),
    "shift4": Variant(shift=4),
    "jitter 0.2": Variant(jitter=0.2),
    "2000 steps": Variant(steps=2000),
    "shift4 2000 steps": Variant(shift=4, steps=2000),  # augmentation tends to need longer
    "20 annotated": Variant(annotated=20),
}
VARIANT_ANNOTATED_MAX = max(v.annotated for v in VARIANTS.values())  # held out: the episodes after


def score_variant(
    root: Path, videos: Path, action_free: Path, v: Variant, steps: int, n: int, threads: int
) -> tuple[dict, float]:
    """(held-out label score summary, IDM training seconds) of one variant; ``threads``: torch
    threads and label workers (0: torch's default and 2 workers)."""
    steps = v.steps or steps
    annotated = list(range(v.annotated))
    settings = TrainSettings(
        steps=steps, lr=1e-3, val_every=steps // 4, shift=v.shift, jitter=v.jitter
    )
    start = time.perf_counter()
    train_on_dataset(
        IDMTrainConfig(videos, root / f"idm_{v.tag}", camera=v.camera, image_size=v.image_size,
                       frame_gap=v.frame_gap, settings=settings, episodes=annotated,
                       threads=threads)
    )  # fmt: skip
    seconds = time.perf_counter() - start
    labeled = root / f"labeled_{v.tag}"
    ex = ExecutorConfig(workers=threads or 2)
    label(LabelConfig(action_free, labeled, root / f"idm_{v.tag}", camera=v.camera, executor=ex))
    held = list(range(max(VARIANT_ANNOTATED_MAX, v.annotated), n))  # one held-out set for all
    return score_labels(
        ScoreConfig(labeled, action_free, root / f"score_{v.tag}", episodes=held)
    ), seconds


def score_variants(
    root: Path, videos: Path, action_free: Path, names: list[str], steps: int, n: int, workers: int
) -> dict[str, tuple[dict, float]]:
    """Every named variant's ``score_variant``; ``workers`` > 1 runs that many at once, each on
    one torch thread (their training seconds then compare with each other only)."""
    if workers <= 1:
        return {
            name: score_variant(root, videos, action_free, VARIANTS[name], steps, n, 0)
            for name in names
        }
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    with ProcessPoolExecutor(workers, mp_context=get_context("spawn")) as pool:
        futures = {
            name: pool.submit(score_variant, root, videos, action_free, VARIANTS[name], steps, n, 1)
            for name in names
        }
        return {name: future.result() for name, future in futures.items()}


def row(name: str, score: dict, seconds: float) -> str:
    r2 = score["r2"]
    dims = " | ".join(f"{r2[k]:.2f}" for k in r2)
    switch = score["diagnostics"]["gripper_switch/offset_frames"]
    switch = "n/a" if switch is None else f"{switch:+.1f}"  # None: no switch to compare
    return f"| {name} | {dims} | {score['r2_mean']:.2f} | {switch} | {seconds:.0f} |"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=40)
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--variants", default=",".join(VARIANTS))
    parser.add_argument("--workers", type=int, default=1, help="variants trained at once")
    args = parser.parse_args()
    names = args.variants.split(",")
    with tempfile.TemporaryDirectory(dir="runs") as tmp:
        root = Path(tmp)
        env = DoorEnvConfig(placement="wide", image_size=64, cameras=CAMERAS)
        recorded = collect(CollectConfig(root / "videos", args.seeds, env=env, drop_failed=True,
                                         executor=ExecutorConfig(workers=2)))  # fmt: skip
        action_free = make_action_free(recorded.out, root / "action_free")
        results = score_variants(
            root, recorded.out, action_free, names, args.steps, recorded.episodes, args.workers
        )
    dims = list(next(iter(results.values()))[0]["r2"])
    held = recorded.episodes - VARIANT_ANNOTATED_MAX
    lines = [
        f"{recorded.episodes} kept of {args.seeds} wide-placement seeds, 64 px recording; "
        f"IDM {args.steps} steps (unless the variant says), lr 1e-3, batch 32, "
        f"{args.workers} at once; R² of the labels of the same "
        f"{held} held-out episodes (episodes {VARIANT_ANNOTATED_MAX}+).",
        "",
        f"| variant | {' | '.join(dims)} | mean | gripper switch (frames) | train s |",
        "|---|" + "---|" * (len(dims) + 3),
        *(row(name, score, seconds) for name, (score, seconds) in results.items()),
        "",
        "Variants: " + "; ".join(f"{n}: {VARIANTS[n]}" for n in names),
    ]
    print("\n".join(lines))
    print(f"wrote {write_result('idm_quality', lines)}")


if __name__ == "__main__":
    main()
