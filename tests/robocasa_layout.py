"""A small dataset written the way RoboCasa's own writer writes one (``robocasa/utils/
lerobot_utils.py`` and ``scripts/dataset_scripts/convert_hdf5_lerobot.py``), on a MuJoCo scene
with RoboCasa's names: a PandaOmron-like mobile base, an arm, and a HingeCabinet whose doors
carry RoboCasa bar handles.

- LeRobot v2.1: per-episode parquet, ``episodes.jsonl``, ``tasks.jsonl`` (the language task,
  then the env name as RoboCasa's ``add_task_name`` appends it), ``episodes_stats.jsonl``;
- ``observation.state`` float64 (16), ``names: null``: base pos (3), base quat xyzw (4),
  base-to-eef pos (3), base-to-eef quat xyzw (4), gripper qpos (2); ``action`` float64 (12),
  ``names: null``; RoboCasa's annotation, reward and done columns; no videos;
- GR00T-style ``meta/stats.json`` (mean/std/min/max/q01/q99), ``meta/modality.json``,
  ``meta/embodiment.json``;
- ``extras/``: ``states.npz`` with one row per action (the final state dropped),
  ``model.xml.gz`` pretty-printed with an XML declaration and absolute asset paths of the
  recording machine, ``ep_meta.json`` with RoboCasa's keys (empty dicts included).
"""

from __future__ import annotations

import gzip
import json
import xml.etree.ElementTree as ET
from pathlib import Path

import mujoco
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

FIXTURE = "cab_1"
CABINET = "cab_1_main_group"
LEFT_HINGE = f"{CABINET}_leftdoorhinge"
RIGHT_HINGE = f"{CABINET}_rightdoorhinge"
LEFT_BAR = f"{CABINET}_left_door_handle_handle"
LEFT_SITE = f"{CABINET}_left_door_handle_default_site"
LEFT_HANDLE_BODY = f"{CABINET}_left_door_handle_main"
BAR_OFFSET_M = 0.05  # RoboCasa's BarHandle: conn_len, the bar in front of the door surface
ROBOT_TYPE = "PandaOmron"
FRAMES = 20
TASK = "open the left cabinet door"
_RECORDER = "/home/recorder/miniforge3/envs/robocasa/lib/python3.10/site-packages"

MODALITY = {
    "state": {
        "base_position": {"original_key": "observation.state", "start": 0, "end": 3},
        "base_rotation": {"original_key": "observation.state", "start": 3, "end": 7},
        "end_effector_position_relative": {
            "original_key": "observation.state",
            "start": 7,
            "end": 10,
        },
        "end_effector_rotation_relative": {
            "original_key": "observation.state",
            "start": 10,
            "end": 14,
        },
        "gripper_qpos": {"original_key": "observation.state", "start": 14, "end": 16},
    },
    "action": {
        "base_motion": {"original_key": "action", "start": 0, "end": 4},
        "control_mode": {"original_key": "action", "start": 4, "end": 5},
        "end_effector_position": {"original_key": "action", "start": 5, "end": 8},
        "end_effector_rotation": {"original_key": "action", "start": 8, "end": 11},
        "gripper_close": {"original_key": "action", "start": 11, "end": 12},
    },
    "video": {},
    "annotation": {"human.task_description": {"original_key": "annotation.human.task_description"}},
}
EMBODIMENT = {
    "robot_name": ROBOT_TYPE,
    "robot_type": ROBOT_TYPE,
    "record_frequency": 20.0,
    "body_controller_frequency": 20.0,
    "hand_controller_frequency": 20.0,
    "embodiment_tag": "robocasa_panda_omron",
}

_HANDLE = """
          <body name="{door}_handle_main" pos="-0.011 {y} 0" euler="0 0 -1.5708">
            <site name="{door}_handle_default_site" pos="0 0 0" size="0.002"/>
            <geom name="{door}_handle_handle" type="capsule" size="0.013 0.1" pos="0 -0.05 0"/>
            <geom name="{door}_handle_handle_visual" type="capsule" size="0.013 0.1"
                  pos="0 -0.05 0" contype="0" conaffinity="0" group="1"/>
            <geom name="{door}_handle_connector_top" type="capsule" size="0.008 0.025"
                  pos="0 -0.025 0.06" euler="1.5708 0 0"/>
            <geom name="{door}_handle_connector_bottom" type="capsule" size="0.008 0.025"
                  pos="0 -0.025 -0.06" euler="1.5708 0 0"/>
          </body>"""

MODEL_XML = f"""<mujoco model="robocasa_kitchen">
  <compiler angle="radian"/>
  <asset>
    <texture name="tex" type="2d"
      file="{_RECORDER}/robocasa/models/assets/textures/metals/bright_metal.png"/>
    <texture name="wood" type="cube"
      file="{_RECORDER}/robocasa/models/assets/fixtures/cabinets/visuals/wood1.png"/>
    <material name="{CABINET}_mat" texture="wood"/>
    <material name="handle_mat" texture="tex"/>
    <mesh name="mobilebase0_body" file="{_RECORDER}/robosuite/models/assets/bases/omron/body.stl"/>
  </asset>
  <worldbody>
    <body name="mobilebase0_base">
      <joint name="mobilebase0_joint_mobile_forward" type="slide" axis="1 0 0"/>
      <joint name="mobilebase0_joint_mobile_side" type="slide" axis="0 1 0"/>
      <joint name="mobilebase0_joint_mobile_yaw" type="hinge" axis="0 0 1"/>
      <geom name="mobilebase0_body_vis" type="mesh" mesh="mobilebase0_body"/>
      <geom type="box" size="0.3 0.25 0.15" pos="0 0 0.15"/>
      <site name="mobilebase0_center" pos="0.05 0 0.3" size="0.01"/>
      <body name="robot0_base" pos="0.1 0 0.9">
        <body name="robot0_link1">
          <joint name="robot0_joint1" type="slide" axis="1 0 0"/>
          <body name="robot0_link2">
            <joint name="robot0_joint2" type="slide" axis="0 1 0"/>
            <body name="robot0_link3">
              <joint name="robot0_joint3" type="slide" axis="0 0 1"/>
              <geom type="sphere" size="0.02"/>
              <body name="gripper0_right_right_gripper">
                <body name="gripper0_right_eef" pos="0.03 0 0">
                  <site name="gripper0_right_grip_site" pos="0.02 0 0" size="0.005"/>
                </body>
                <body name="gripper0_right_leftfinger" pos="0.05 0.01 0">
                  <joint name="gripper0_right_finger_joint1" type="slide" axis="0 1 0"
                         range="0 0.04"/>
                  <geom type="box" size="0.005 0.005 0.02"/>
                </body>
                <body name="gripper0_right_rightfinger" pos="0.05 -0.01 0">
                  <joint name="gripper0_right_finger_joint2" type="slide" axis="0 1 0"
                         range="-0.04 0"/>
                  <geom type="box" size="0.005 0.005 0.02"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
    <body name="{CABINET}_main" pos="0.9 0 1.0">
      <geom name="{CABINET}_back" type="box" size="0.2 0.3 0.3" pos="0.2 0 0"
            material="{CABINET}_mat"/>
      <body name="{CABINET}_lefthingedoor" pos="0 0.3 0">
        <joint name="{LEFT_HINGE}" type="hinge" axis="0 0 1" range="-1.57 0"/>
        <body name="{CABINET}_left_door_main" pos="0 -0.15 0">
          <geom name="{CABINET}_left_door_door" type="box" size="0.01 0.15 0.3"/>{
    _HANDLE.format(door=f"{CABINET}_left_door", y=-0.12)
}
        </body>
      </body>
      <body name="{CABINET}_righthingedoor" pos="0 -0.3 0">
        <joint name="{RIGHT_HINGE}" type="hinge" axis="0 0 1" range="0 1.57"/>
        <body name="{CABINET}_right_door_main" pos="0 0.15 0">
          <geom name="{CABINET}_right_door_door" type="box" size="0.01 0.15 0.3"/>{
    _HANDLE.format(door=f"{CABINET}_right_door", y=0.12)
}
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


def _id(model: mujoco.MjModel, kind: mujoco.mjtObj, name: str) -> int:
    return mujoco.mj_name2id(model, kind, name)


def _joint_qpos(model: mujoco.MjModel, name: str) -> int:
    return int(model.jnt_qposadr[_id(model, mujoco.mjtObj.mjOBJ_JOINT, name)])


def quat_xyzw(matrix: np.ndarray) -> np.ndarray:
    """(4,) x, y, z, w of a rotation (3, 3), float32-rounded as robosuite's ``T.mat2quat``."""
    wxyz = np.empty(4)
    mujoco.mju_mat2Quat(wxyz, np.asarray(matrix, dtype=np.float64).reshape(-1))
    return np.r_[wxyz[1:], wxyz[0]].astype(np.float32).astype(np.float64)


def _observe(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    """RoboCasa's 16-d observation.state of the frame ``data`` holds (after kinematics)."""
    base = _id(model, mujoco.mjtObj.mjOBJ_SITE, "mobilebase0_center")
    grip = _id(model, mujoco.mjtObj.mjOBJ_SITE, "gripper0_right_grip_site")
    eef = _id(model, mujoco.mjtObj.mjOBJ_BODY, "gripper0_right_eef")
    base_pos, base_mat = data.site_xpos[base].copy(), data.site_xmat[base].reshape(3, 3)
    to_eef = base_mat.T @ (data.site_xpos[grip] - base_pos)
    to_eef_mat = base_mat.T @ data.xmat[eef].reshape(3, 3)
    fingers = [data.qpos[_joint_qpos(model, f"gripper0_right_finger_joint{i}")] for i in (1, 2)]
    return np.concatenate([base_pos, quat_xyzw(base_mat), to_eef, quat_xyzw(to_eef_mat), fingers])


def fixed_base_state(eef_pos: np.ndarray, fingers: np.ndarray) -> np.ndarray:
    """RoboCasa's 16-d state (T, 16) of a robot whose base stays at the world origin, unrotated:
    eef_pos (T, 3) world metres of the grip point, fingers (T, 2) gripper joint positions."""
    n = len(eef_pos)
    unit = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
    return np.concatenate([np.zeros((n, 3)), unit, eef_pos, unit, fingers], axis=1)


def _place_eef(model: mujoco.MjModel, data: mujoco.MjData, target: np.ndarray) -> None:
    """Set the arm's slide joints so that the grip site is at ``target`` (3,) world metres."""
    grip = _id(model, mujoco.mjtObj.mjOBJ_SITE, "gripper0_right_grip_site")
    link1 = _id(model, mujoco.mjtObj.mjOBJ_BODY, "robot0_link1")
    columns = [_joint_qpos(model, f"robot0_joint{i}") for i in (1, 2, 3)]
    data.qpos[columns] = 0.0
    mujoco.mj_kinematics(model, data)
    frame = data.xmat[link1].reshape(3, 3)
    data.qpos[columns] = frame.T @ (target - data.site_xpos[grip])
    mujoco.mj_kinematics(model, data)


def episode_states(model: mujoco.MjModel, episode: int, frames: int = FRAMES) -> tuple:
    """One episode: the base drives and turns, the grip site travels to the left bar, closes
    at frame 8 and pulls the left door to 60 % open. Returns ``(states (T, 1+nq+nv),
    observation.state (T, 16))``, T = ``frames`` (one saved state per action)."""
    data = mujoco.MjData(model)
    bar = _id(model, mujoco.mjtObj.mjOBJ_GEOM, LEFT_BAR)
    start = np.array([0.45, -0.1 + 0.05 * episode, 1.15])
    rows, observations = [], []
    for t in range(frames):
        data.qpos[:] = 0.0
        data.qpos[_joint_qpos(model, "mobilebase0_joint_mobile_forward")] = -0.1 + 0.004 * t
        data.qpos[_joint_qpos(model, "mobilebase0_joint_mobile_side")] = 0.03 * episode
        data.qpos[_joint_qpos(model, "mobilebase0_joint_mobile_yaw")] = 0.4 + 0.01 * t
        data.qpos[_joint_qpos(model, LEFT_HINGE)] = -1.57 * 0.6 * max(0.0, (t - 8) / (frames - 9))
        fingers = 0.04 if t < 8 else 0.012
        data.qpos[_joint_qpos(model, "gripper0_right_finger_joint1")] = fingers
        data.qpos[_joint_qpos(model, "gripper0_right_finger_joint2")] = -fingers
        mujoco.mj_kinematics(model, data)
        travel = min(t / 6, 1.0)
        _place_eef(model, data, start + travel * (data.geom_xpos[bar] - start))
        rows.append(np.concatenate([[t / 20], data.qpos, np.zeros(model.nv)]))
        observations.append(_observe(model, data))
    return np.stack(rows), np.stack(observations)


def _list_column(values: np.ndarray) -> pa.Array:
    values = np.ascontiguousarray(values, dtype=np.float64)
    return pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1)), values.shape[1])


def _episode_table(episode: int, start: int, state: np.ndarray, action: np.ndarray) -> pa.Table:
    """One episode's rows with RoboCasa's columns (HF ``datasets`` types: fixed-size lists
    for vectors, scalars for shape-(1,) features)."""
    n = len(state)
    return pa.table(
        {
            "observation.state": _list_column(state),
            "action": _list_column(action),
            "annotation.human.task_description": pa.array(np.zeros(n, np.int64)),
            "annotation.human.task_name": pa.array(np.ones(n, np.int64)),
            "next.reward": pa.array(np.r_[np.zeros(n - 1), 1.0].astype(np.float32)),
            "next.done": pa.array(np.arange(n) == n - 1),
            "timestamp": pa.array((np.arange(n) / 20).astype(np.float32)),
            "frame_index": pa.array(np.arange(n, dtype=np.int64)),
            "episode_index": pa.array(np.full(n, episode, np.int64)),
            "index": pa.array(np.arange(start, start + n, dtype=np.int64)),
            "task_index": pa.array(np.zeros(n, np.int64)),
        }
    )


def _features() -> dict:
    scalar = {"shape": [1], "names": None}
    return {
        "annotation.human.task_description": {"dtype": "int64", **scalar},
        "annotation.human.task_name": {"dtype": "int64", **scalar},
        "observation.state": {"dtype": "float64", "shape": [16], "names": None},
        "action": {"dtype": "float64", "shape": [12], "names": None},
        "next.reward": {"dtype": "float32", **scalar},
        "next.done": {"dtype": "bool", **scalar},
        "timestamp": {"dtype": "float32", **scalar},
        "frame_index": {"dtype": "int64", **scalar},
        "episode_index": {"dtype": "int64", **scalar},
        "index": {"dtype": "int64", **scalar},
        "task_index": {"dtype": "int64", **scalar},
    }


def groot_stats(tables: list[pa.Table]) -> dict:
    """RoboCasa's ``calculate_dataset_statistics``: mean/std/min/max/q01/q99 of every column
    over all frames, in float32."""
    table = pa.concat_tables(tables)
    stats = {}
    for key in table.column_names:
        values = np.vstack([np.asarray(v, dtype=np.float32) for v in table[key].to_pylist()])
        if values.shape[0] == 1:
            values = values.T
        stats[key] = {
            "mean": np.mean(values, axis=0).tolist(),
            "std": np.std(values, axis=0).tolist(),
            "min": np.min(values, axis=0).tolist(),
            "max": np.max(values, axis=0).tolist(),
            "q01": np.quantile(values, 0.01, axis=0).tolist(),
            "q99": np.quantile(values, 0.99, axis=0).tolist(),
        }
    return stats


def _write_model(path: Path, xml: str) -> None:
    """``model.xml.gz`` as ``save_extra_demo_info`` writes it: indented, with a declaration."""
    root = ET.fromstring(xml)
    ET.indent(ET.ElementTree(root), space="  ")
    with gzip.open(path, "wb") as f:
        f.write(ET.tostring(root, encoding="utf-8", xml_declaration=True))


def _ep_meta(episode: int) -> dict:
    return {
        "layout_id": 1,
        "style_id": 2,
        "object_cfgs": [],
        "fixtures": {FIXTURE: {"cls": "HingeCabinet"}},
        "gen_textures": {},
        "lang": TASK,
        "fixture_refs": {"fxtr": FIXTURE},
        "cam_configs": {},
        "init_robot_base_pos": [-0.1, 0.03 * episode, 0.0],
        "init_robot_base_ori": [0.0, 0.0, 0.4],
    }


def _write_meta(root: Path, tables: list[pa.Table], task: str) -> None:
    from lerobot.datasets.compute_stats import compute_episode_stats

    features = _features()
    frames = sum(t.num_rows for t in tables)
    info = {
        "codebase_version": "v2.1",
        "robot_type": ROBOT_TYPE,
        "total_episodes": len(tables),
        "total_frames": frames,
        "total_tasks": 2,
        "total_videos": 0,
        "total_chunks": 1,
        "chunks_size": 1000,
        "fps": 20,
        "splits": {"train": f"0:{len(tables)}"},
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
        "features": features,
    }
    meta = root / "meta"
    meta.mkdir(parents=True)
    (meta / "info.json").write_text(json.dumps(info, indent=4))
    tasks = [{"task_index": 0, "task": task}, {"task_index": 1, "task": "OpenCabinet"}]
    (meta / "tasks.jsonl").write_text("".join(json.dumps(t) + "\n" for t in tasks))
    episodes, stats_rows = [], []
    for table in tables:
        index = table["episode_index"][0].as_py()
        episodes.append({"episode_index": index, "tasks": [task], "length": table.num_rows})
        columns = {k: np.asarray(table[k].to_pylist(), dtype=np.float64) for k in features}
        columns = {k: v if v.ndim > 1 else v[:, None] for k, v in columns.items()}
        stats = compute_episode_stats(columns, features)
        stats = {k: {s: np.asarray(v).tolist() for s, v in st.items()} for k, st in stats.items()}
        stats_rows.append({"episode_index": index, "stats": stats})
    (meta / "episodes.jsonl").write_text("".join(json.dumps(e) + "\n" for e in episodes))
    (meta / "episodes_stats.jsonl").write_text("".join(json.dumps(s) + "\n" for s in stats_rows))
    (meta / "stats.json").write_text(json.dumps(groot_stats(tables), indent=4))
    (meta / "modality.json").write_text(json.dumps(MODALITY, indent=4))
    (meta / "embodiment.json").write_text(json.dumps(EMBODIMENT, indent=4))


def scene_model() -> mujoco.MjModel:
    """The scene's kinematics (its textures and meshes are files of the recording machine)."""
    from demoforge.extractors.scene import kinematic_xml

    return mujoco.MjModel.from_xml_string(kinematic_xml(MODEL_XML))


def write_v21(
    root: Path,
    model_xml: str,
    episodes: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
    ep_metas: list[dict],
    task: str = TASK,
) -> Path:
    """A RoboCasa v2.1 dataset at ``root`` from ``episodes`` of ``(states (T, 1+nq+nv),
    observation.state (T, 16), action (T, 12))`` on the model ``model_xml``, one
    ``ep_meta.json`` each; returns ``root``."""
    tables, start = [], 0
    extras = root / "extras"
    for episode, ((states, observed, actions), ep_meta) in enumerate(
        zip(episodes, ep_metas, strict=True)
    ):
        table = _episode_table(episode, start, observed, actions)
        path = root / "data" / "chunk-000" / f"episode_{episode:06d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, path)
        folder = extras / f"episode_{episode:06d}"
        folder.mkdir(parents=True)
        np.savez_compressed(folder / "states.npz", states=states)
        (folder / "ep_meta.json").write_text(json.dumps({**ep_meta, "lang": task}, indent=4))
        _write_model(folder / "model.xml.gz", model_xml)
        tables.append(table)
        start += table.num_rows
    env_args = {"env_name": "OpenCabinet", "type": 1, "env_kwargs": {"robots": ROBOT_TYPE}}
    dataset_meta = {"env_args": env_args, "total": len(episodes)}
    (extras / "dataset_meta.json").write_text(json.dumps(dataset_meta, indent=4))
    _write_meta(root, tables, task)
    return root


def write_robocasa_dataset(root: Path, episodes: int = 2, seed: int = 0) -> Path:
    """The dataset described in this module's docstring at ``root``; returns ``root``."""
    model = scene_model()
    rng = np.random.default_rng(seed)
    recorded = []
    for episode in range(episodes):
        states, observed = episode_states(model, episode)
        recorded.append((states, observed, rng.normal(size=(len(states), 12))))
    return write_v21(root, MODEL_XML, recorded, [_ep_meta(e) for e in range(episodes)])
