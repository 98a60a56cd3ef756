"""What buys a frames-only IDM label R² on these CPUs: camera, resolution, frame gap,
random-shift augmentation and more annotated episodes, each against the demo's setting in the
same run. One recording (wide placement, failed episodes dropped, two cameras); every variant
trains on the first ``annotated`` episodes and labels the held-out rest.

    python benchmarks/idm_quality.py [--seeds 40] [--steps 1000] [--variants base,eye,...]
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
    camera: str = "agentview"
    image_size: int = 48
    frame_gap: int = 1
    shift: int = 0
    annotated: int = 10


VARIANTS = {
    "base": Variant(),  # the demo's setting
    "eye": Variant(camera="robot0_eye_in_hand"),
    "64px": Variant(image_size=64),
    "32px": Variant(image_size=32),
    "gap2": Variant(frame_gap=2),
    "shift4": Variant(shift=4),
    "eye+shift4": Variant(camera="robot0_eye_in_hand", shift=4),
    "20 annotated": Variant(annotated=20),
}
VARIANT_ANNOTATED_MAX = max(v.annotated for v in VARIANTS.values())  # held out: the episodes after


def score_variant(root: Path, videos: Path, action_free: Path, v: Variant, steps: int, n: int):
    """(held-out label score summary, IDM training seconds) of one variant."""
    tag = f"{v.camera}_{v.image_size}_k{v.frame_gap}_s{v.shift}_a{v.annotated}"
    annotated = list(range(v.annotated))
    settings = TrainSettings(steps=steps, lr=1e-3, val_every=steps // 4, shift=v.shift)
    start = time.perf_counter()
    train_on_dataset(
        IDMTrainConfig(videos, root / f"idm_{tag}", camera=v.camera, image_size=v.image_size,
                       frame_gap=v.frame_gap, settings=settings, episodes=annotated)
    )  # fmt: skip
    seconds = time.perf_counter() - start
    labeled = root / f"labeled_{tag}"
    ex = ExecutorConfig(workers=2)
    label(LabelConfig(action_free, labeled, root / f"idm_{tag}", camera=v.camera, executor=ex))
    held = list(range(max(VARIANT_ANNOTATED_MAX, v.annotated), n))  # one held-out set for all
    return score_labels(
        ScoreConfig(labeled, action_free, root / f"score_{tag}", episodes=held)
    ), seconds


def row(name: str, score: dict, seconds: float) -> str:
    r2 = score["r2"]
    dims = " | ".join(f"{r2[k]:.2f}" for k in r2)
    switch = score["diagnostics"]["gripper_switch/offset_frames"]
    return f"| {name} | {dims} | {score['r2_mean']:.2f} | {switch:+.1f} | {seconds:.0f} |"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=40)
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--variants", default=",".join(VARIANTS))
    args = parser.parse_args()
    names = args.variants.split(",")
    with tempfile.TemporaryDirectory(dir="runs") as tmp:
        root = Path(tmp)
        env = DoorEnvConfig(placement="wide", image_size=64, cameras=CAMERAS)
        recorded = collect(CollectConfig(root / "videos", args.seeds, env=env, drop_failed=True,
                                         executor=ExecutorConfig(workers=2)))  # fmt: skip
        action_free = make_action_free(recorded.out, root / "action_free")
        results = {
            name: score_variant(
                root, recorded.out, action_free, VARIANTS[name], args.steps, recorded.episodes
            )  # fmt: skip
            for name in names
        }
    dims = list(next(iter(results.values()))[0]["r2"])
    held = recorded.episodes - VARIANT_ANNOTATED_MAX
    lines = [
        f"{recorded.episodes} kept of {args.seeds} wide-placement seeds, 64 px recording; "
        f"IDM {args.steps} steps, lr 1e-3, batch 32; R² of the labels of the same "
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
