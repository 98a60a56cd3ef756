"""Frames per second of augment's replay and of the whole ``augment`` command, against
(a) a bare ``mj_kinematics`` loop over the same states and (b) a robosuite env-based replay
(``set_state_from_flattened`` + ``forward`` + reading the observables), in the same run.

    python benchmarks/augment.py [--episodes 6] [--hold-frames 240] [--cameras agentview]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import mujoco  # noqa: E402

from demoforge.evaluators.sim_env import DoorEnvConfig, make_door_env  # noqa: E402
from demoforge.extractors.doors import discover_doors, find_eef  # noqa: E402
from demoforge.extractors.replay import replay  # noqa: E402
from demoforge.extractors.scene import load_model, read_model_xml  # noqa: E402
from demoforge.pipelines.augment import AugmentConfig, augment  # noqa: E402
from demoforge.pipelines.collect import CollectConfig, collect  # noqa: E402
from demoforge.pipelines.machinery.dataset_io import open_dataset  # noqa: E402


def bare_kinematics_fps(models, states) -> float:
    frames, start = 0, time.perf_counter()
    for model, episode_states in zip(models, states, strict=True):
        data = mujoco.MjData(model)
        for row in episode_states:
            data.qpos[:] = row[1 : 1 + model.nq]
            mujoco.mj_kinematics(model, data)
            frames += 1
    return frames / (time.perf_counter() - start)


def env_replay_fps(extras) -> float:
    env = make_door_env(DoorEnvConfig(cameras=()))
    frames, start = 0, time.perf_counter()
    for ep in extras:
        env.reset_from_xml_string(read_model_xml(ep.model_path))
        for row in ep.states:
            env.sim.set_state_from_flattened(row)
            env.sim.forward()
            obs = env._get_observations(force_update=True)
            _ = obs["handle_pos"], obs["handle_to_eef_pos"], obs["hinge_qpos"]
            frames += 1
    return frames / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--episodes", type=int, default=6)
    parser.add_argument(
        "--hold-frames",
        type=int,
        default=240,
        help="frames recorded after the door opens (RoboCasa episodes run ~300 frames)",
    )
    parser.add_argument("--cameras", default="agentview", help="comma-separated; '' for none")
    args = parser.parse_args()
    cameras = tuple(c for c in args.cameras.split(",") if c)
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "src"
        collect(
            CollectConfig(
                out=src,
                episodes=args.episodes,
                settle_steps=args.hold_frames,
                max_steps=400,
                env=DoorEnvConfig(cameras=cameras, image_size=64),
            )
        )
        view = open_dataset(src)
        extras = [view.extras(ep.index) for ep in view.episodes]
        frames = sum(len(e.states) for e in extras)
        models = [load_model(e.model_path) for e in extras]

        bare = bare_kinematics_fps(models, [e.states for e in extras])
        start = time.perf_counter()
        for model, e in zip(models, extras, strict=True):
            replay(model, e.states, discover_doors(model), 0, find_eef(model))
        replay_fps = frames / (time.perf_counter() - start)
        start = time.perf_counter()
        augment(AugmentConfig(source=src, out=Path(tmp) / "out"))
        e2e_fps = frames / (time.perf_counter() - start)
        env_fps = env_replay_fps(extras)

    print(f"frames: {frames} in {len(extras)} episodes")
    print(f"bare mj_kinematics loop    {bare:10.0f} fps")
    print(
        f"augment replay (features)  {replay_fps:10.0f} fps   ratio vs bare loop {replay_fps / bare:6.2f}x (target >= 0.5x)"
    )
    print(f"robosuite env replay       {env_fps:10.0f} fps")
    print(
        f"augment end-to-end         {e2e_fps:10.0f} fps   ratio vs env replay {e2e_fps / env_fps:6.2f}x (target >= 20x)"
    )


if __name__ == "__main__":
    main()
