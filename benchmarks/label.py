"""Labeling frames per second (``label_video``: resize, windows, ensemble, window averaging,
denormalisation) against a bare batched forward pass of the same model on the same frames,
and IDM training steps per second, in the same run, on the device ``--device`` picks.

    python benchmarks/label.py [--device auto] [--videos 8] [--frames 200] [--source-size 128]
                               [--image-size 32] [--channels 32] [--frame-gap 1] [--ensemble 1] [--threads N]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from demoforge.labelers.idm import Episode, IDMConfig, TrainSettings, build_model, label_video  # noqa: E402
from demoforge.labelers.idm.infer import frames_to_tensor, resize_frames  # noqa: E402
from demoforge.labelers.idm.model import Normalisation, resolve_device  # noqa: E402
from demoforge.labelers.idm.train import _Windows, train_member  # noqa: E402


def best_of(fn, repeats: int = 3) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        times.append(time.perf_counter() - start)
    return min(times)


@torch.no_grad()
def bare_forward(models, cfg: IDMConfig, pairs: list[torch.Tensor], batch: int) -> None:
    for pair in pairs:
        for model in models:
            for start in range(0, len(pair), batch):
                model(pair[start : start + batch])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--device", default="auto")
    p.add_argument("--videos", type=int, default=8)
    p.add_argument("--frames", type=int, default=200)
    p.add_argument("--source-size", type=int, default=128)
    p.add_argument("--image-size", type=int, default=32)
    p.add_argument("--channels", type=int, default=32)
    p.add_argument("--frame-gap", type=int, default=1)
    p.add_argument("--ensemble", type=int, default=1)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--train-steps", type=int, default=50)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    args = p.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = resolve_device(args.device)
    names = [f"a{i}" for i in range(7)]
    cfg = IDMConfig(
        action_names=names,
        camera="agentview",
        image_size=args.image_size,
        frame_gap=args.frame_gap,
        channels=args.channels,
        ensemble=args.ensemble,
        normalisation=Normalisation([0.0] * 7, [1.0] * 7),
    )
    models = [build_model(cfg, seed=i).to(device).eval() for i in range(args.ensemble)]
    rng = np.random.default_rng(0)
    shape = (args.frames, args.source_size, args.source_size, 3)
    videos = [rng.integers(0, 256, size=shape, dtype=np.uint8) for _ in range(args.videos)]
    k = args.frame_gap
    total = args.videos * args.frames

    def make_pairs() -> list[torch.Tensor]:
        out = []
        for v in videos:
            x = frames_to_tensor(resize_frames(v, args.image_size), device)
            out.append(torch.cat([x[:-k], x[k:]], dim=1))
        return out

    pairs = make_pairs()
    label_video(models, cfg, videos[0], device=device, batch=args.batch)  # warm-up
    bare_forward(models, cfg, pairs, args.batch)
    t_label, t_bare = float("inf"), float("inf")
    for _ in range(args.repeats):  # interleaved, so drift in machine load hits both alike
        t_label = min(
            t_label,
            best_of(
                lambda: [
                    label_video(models, cfg, v, device=device, batch=args.batch) for v in videos
                ],
                1,
            ),
        )
        t_bare = min(t_bare, best_of(lambda: bare_forward(models, cfg, pairs, args.batch), 1))
    print(
        f"device: {device} ({torch.cuda.get_device_name() if device.type == 'cuda' else 'CPU'}), "
        f"torch threads {torch.get_num_threads()}"
    )
    print(
        f"{args.videos} videos x {args.frames} frames at {args.source_size}px -> "
        f"{args.image_size}px, {args.channels} channels, gap {k}, ensemble {args.ensemble}"
    )
    print(f"label_video:          {total / t_label:10.0f} frames/s (resize + windows + combine)")
    print(f"bare forward pass:    {total / t_bare:10.0f} frames/s (pre-resized pairs on device)")
    print(f"ratio label / bare:   {t_bare / t_label:10.2f}x (target >= 0.8x)")
    train_cfg = IDMConfig(
        action_names=names,
        camera="agentview",
        image_size=args.image_size,
        frame_gap=k,
        channels=args.channels,
        normalisation=Normalisation([0.0] * 7, [1.0] * 7),
    )
    episodes = [
        Episode(
            i, resize_frames(v, args.image_size), rng.normal(size=(len(v), 7)).astype(np.float32)
        )
        for i, v in enumerate(videos)
    ]
    windows = _Windows(episodes, train_cfg, device)

    def train_time(steps: int) -> float:
        settings = TrainSettings(steps=steps, val_every=10**9, batch=32, device=str(device))
        start = time.perf_counter()
        train_member(train_cfg, windows, episodes[:1], settings, seed=1)
        return time.perf_counter() - start

    train_time(5)  # warm-up
    # N and 2N steps: the difference leaves out the one validation pass at the end
    elapsed = train_time(2 * args.train_steps) - train_time(args.train_steps)
    print(
        f"training:             {args.train_steps / elapsed:10.1f} steps/s (batch 32, "
        f"{args.image_size}px, {args.channels} channels)"
    )


if __name__ == "__main__":
    main()
