"""Why ``label score --sim --follow`` fails (docs/labeling.md): execute the TRUE actions of
labeled episodes from their saved states and compare, at every step, the live frame with the
video frame (as is, flipped, BGR, shifted by one), and the IDM's predictions from (live_t,
video_{t+1}), (video_t, video_{t+1}), (live_t, live_{t+1}) and the motionless (video_t,
video_t) with the true action (R² per dimension).

    MUJOCO_GL=egl OMP_NUM_THREADS=1 python benchmarks/follow_diagnosis.py ROOT EPISODE...

ROOT holds ``labeled/``, ``action_free/`` and ``idm/`` (as ``runs/demo/policy/``)."""

import os
import sys
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

from dataclasses import replace

from demoforge.evaluators.observations import ObservationBuilder, ObservationSpec
from demoforge.evaluators.sim_env import make_door_env, reset_door_env, reset_to_state
from demoforge.extractors.scene import read_model_xml
from demoforge.labelers.idm import label_video, load_idm
from demoforge.pipelines.label import _sim_env_config, read_ground_truth
from demoforge.pipelines.machinery.dataset_io import open_dataset, read_video_frames

root = Path(sys.argv[1])
view = open_dataset(root / "labeled")
gt, names = read_ground_truth(root / "action_free")
loaded = load_idm(root / "idm")
cam = loaded.cfg.camera
env_cfg = replace(_sim_env_config(view), cameras=(cam,), image_size=48)
env = make_door_env(env_cfg)
spec = ObservationSpec(cameras=(cam,), image_size=48)


def pred(frames):
    return label_video(loaded.models, loaded.cfg, frames)[0][:-1]


def r2(p, t):
    ss = ((t - t.mean(0)) ** 2).sum(0)
    return 1 - ((p - t) ** 2).sum(0) / np.maximum(ss, 1e-12)


for e in [int(x) for x in sys.argv[2:]] or [10]:
    path, a, b = view.episode(e).videos[f"observation.images.{cam}"]
    video = read_video_frames(path, a, b, episode=e)
    extras = view.extras(e)
    xml = read_model_xml(extras.model_path)
    true = gt[e]
    reset_door_env(env, 0)
    obs = reset_to_state(env, xml, extras.states[0])
    build = ObservationBuilder(spec)
    build.reset(env)
    live = []
    for t in range(len(true)):
        live.append(build(env, obs)[f"observation.images.{cam}"])
        obs, *_ = env.step(true[t])
    live = np.stack(live)
    T = len(video)
    v = video.astype(float)
    lv = live.astype(float)
    print(f"episode {e}: T={T} live {live.shape} video {video.shape}")
    print("  |live-video| mean px:", np.abs(lv - v).mean().round(2))
    print("  |live-flipud(video)|:", np.abs(lv - v[:, ::-1]).mean().round(2))
    print("  |live-video[:,:,:,::-1]| (BGR):", np.abs(lv - v[..., ::-1]).mean().round(2))
    print("  |live[t]-video[t+1]|:", np.abs(lv[:-1] - v[1:]).mean().round(2))
    print("  |video[t]-video[t+1]| (motion):", np.abs(v[:-1] - v[1:]).mean().round(2))
    print("  |live[t+1]-video[t]|:", np.abs(lv[1:] - v[:-1]).mean().round(2))
    p_vv = pred(video)
    p_ll = pred(live)
    p_still = np.stack(
        [label_video(loaded.models, loaded.cfg, np.stack([f, f]))[0][0] for f in video[:-1]]
    )
    p_lv = np.stack(
        [
            label_video(loaded.models, loaded.cfg, np.stack([live[t], video[t + 1]]))[0][0]
            for t in range(T - 1)
        ]
    )
    tr = true[:-1]
    for name, p in (
        ("video,video", p_vv),
        ("live,live", p_ll),
        ("live,video", p_lv),
        ("still v,v", p_still),
    ):
        print(f"  R2 {name:12s}", np.round(r2(p, tr), 2), "mean", r2(p, tr).mean().round(2))
