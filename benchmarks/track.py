"""``demoforge track`` speed and accuracy on Door demo videos (128x128, 400 points), against
baselines measured in the same run:

- frames/s of ``demoforge track --backend lk --ground-truth off`` end to end (decode, track,
  write) against a bare OpenCV pyramidal-LK forward-backward loop on the same frames and
  points (target >= 0.8x);
- ground-truth frames/s (depth + segmentation renders and projection) against a bare
  ``mujoco.Renderer`` RGB render loop of the same states;
- the accuracy table (AJ, delta_avg, OA per backend) against simulator ground truth.

    python benchmarks/track.py [--dataset DIR] [--episodes 3] [--clip-seconds 3] [--rounds 3]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import cv2  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from demoforge.evaluators.sim_env import DoorEnvConfig  # noqa: E402
from demoforge.extractors.gt_tracks import SceneRenderer, focal_length, ground_truth_tracks  # noqa: E402
from demoforge.extractors.scene import load_model  # noqa: E402
from demoforge.labelers.tracking.clips import ClipSpec, cut_clips, query_grid  # noqa: E402
from demoforge.labelers.tracking.registry import backend_names  # noqa: E402
from demoforge.pipelines.collect import CollectConfig, collect  # noqa: E402
from demoforge.pipelines.machinery.dataset_io import open_dataset, read_video_frames  # noqa: E402
from demoforge.pipelines.track import TrackConfig, track  # noqa: E402

KEY = "observation.images.agentview"


def bare_lk_fps(clips: list[np.ndarray], queries: np.ndarray) -> float:
    """Plain OpenCV: per frame pair LK forward and backward with the defaults ``lk`` uses."""
    params = dict(winSize=(15, 15), maxLevel=3)
    frames, start = 0, time.perf_counter()
    for clip in clips:
        prev = cv2.cvtColor(clip[0], cv2.COLOR_RGB2GRAY)
        points = (queries - 0.5).reshape(-1, 1, 2)
        for frame in clip[1:]:
            cur = cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY)
            moved, status, _ = cv2.calcOpticalFlowPyrLK(prev, cur, points, None, **params)
            back, status_back, _ = cv2.calcOpticalFlowPyrLK(cur, prev, moved, None, **params)
            _ok = status.ravel() & status_back.ravel() & (np.abs(back - points).max(-1).ravel() < 1)
            points, prev = moved, cur
        frames += len(clip)
    return frames / (time.perf_counter() - start)


def gt_and_bare_render_fps(root: Path, windows: dict, size: int) -> tuple[float, float]:
    view = open_dataset(root)
    gt_frames = render_frames = 0
    gt_time = render_time = 0.0
    for episode, episode_windows in windows.items():
        extras = view.extras(episode)
        model = load_model(extras.model_path, kinematic=False)
        qpos = extras.states[:, 1 : 1 + model.nq]
        renderer = SceneRenderer(model, "agentview", size, size)
        focal = focal_length(model, renderer.camera, size)
        for w in episode_windows:
            start = time.perf_counter()
            frames = renderer.render(qpos[w.start : w.stop])
            ground_truth_tracks(frames, query_grid(size, size, 20), focal, renderer.near)
            gt_time += time.perf_counter() - start
            gt_frames += w.frames
        data = mujoco.MjData(model)
        start = time.perf_counter()
        for row in qpos:
            data.qpos[:] = row
            mujoco.mj_forward(model, data)
            renderer.renderer.update_scene(
                data, camera=renderer.camera, scene_option=renderer.option
            )
            renderer.renderer.render()
            render_frames += 1
        render_time += time.perf_counter() - start
        renderer.close()
    return gt_frames / gt_time, render_frames / render_time


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--dataset", type=Path, help="a Door dataset at 128 px (else collected)")
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--clip-seconds", type=float, default=3.0)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    spec = ClipSpec(args.clip_seconds, None, min(2.0, args.clip_seconds))
    with tempfile.TemporaryDirectory() as tmp:
        root = args.dataset
        if root is None:
            root = Path(tmp) / "door"
            env = DoorEnvConfig(cameras=("agentview",), image_size=128)
            collect(CollectConfig(out=root, episodes=args.episodes, seed=0, max_steps=200, env=env))
        view = open_dataset(root)
        size = view.features[KEY]["shape"][0]
        windows = {e.index: cut_clips(e.length, view.fps, spec) for e in view.episodes}
        clips = [
            read_video_frames(*view.episode(ep).videos[KEY])[w.start : w.stop]
            for ep, ws in windows.items()
            for w in ws
        ]
        total = sum(len(c) for c in clips)
        queries = query_grid(size, size, 20)
        # warm-up (imports, first decode), then interleaved rounds; best of each (noisy machine)
        track(TrackConfig(root, Path(tmp) / "warm", clips=spec, ground_truth="off", episodes=[0]))
        bare, pipeline = 0.0, 0.0
        for round_ in range(args.rounds):
            bare = max(bare, bare_lk_fps(clips, queries))
            start = time.perf_counter()
            track(TrackConfig(root, Path(tmp) / f"lk{round_}", clips=spec, ground_truth="off"))
            pipeline = max(pipeline, total / (time.perf_counter() - start))
        print(f"{len(clips)} clips, {total} frames, {size}x{size}, 400 points")
        print(f"demoforge track (lk, end to end): {pipeline:8.1f} frames/s")
        print(f"bare OpenCV LK forward-backward:  {bare:8.1f} frames/s")
        print(f"ratio: {pipeline / bare:.2f}x (target >= 0.8x)")
        gt_fps, render_fps = gt_and_bare_render_fps(root, windows, size)
        print(f"ground truth (depth+seg+projection): {gt_fps:6.1f} frames/s")
        print(f"bare mujoco.Renderer RGB loop:       {render_fps:6.1f} frames/s")
        print(
            f"ratio: {gt_fps / render_fps:.2f}x (depth + segmentation skip lighting and textures)"
        )
        out = Path(tmp) / "all"
        report = track(TrackConfig(root, out, clips=spec, backends=tuple(backend_names())))
        print("\naccuracy against simulator ground truth (TAP-Vid, mean over clips)")
        print(f"{'backend':12s} {'AJ':>6s} {'d_avg':>6s} {'OA':>6s} {'frames/s':>9s}")
        for name, m in report.metrics.items():
            print(
                f"{name:12s} {m['average_jaccard']:6.3f} {m['delta_avg']:6.3f} "
                f"{m['occlusion_accuracy']:6.3f} {m['frames_per_second']:9.1f}"
            )
        print(json.dumps({"gt_visible_fraction": _gt_visible(out)}))


def _gt_visible(out: Path) -> float:
    import pyarrow.parquet as pq

    metrics = pq.read_table(out / "metrics.parquet").to_pandas()
    return round(float(metrics.gt_visible_fraction.mean()), 4)


if __name__ == "__main__":
    main()
