"""A two-door hinge cabinet task in robosuite, named as RoboCasa's ``HingeCabinet`` names its
parts, so that every demoforge pipeline meets the scene RoboCasa users have.

The cabinet MJCF is written here (not copied from RoboCasa) from the names and ranges measured on
RoboCasa's fixture. With the fixture name ``cab_1`` the model holds:

- hinges ``cab_1_main_group_leftdoorhinge`` (range -1.57..0 rad) and
  ``cab_1_main_group_rightdoorhinge`` (0..1.57 rad), axis +z, on bodies
  ``cab_1_main_group_{left|right}hingedoor``;
- door panels ``cab_1_main_group_{left|right}_door_door`` on ``..._{left|right}_door_main``;
- handle bodies ``..._{left|right}_door_handle_main`` on the door surface, carrying the site
  ``..._door_handle_default_site`` and the vertical bar geom ``..._door_handle_handle``
  (RoboCasa's ``left_handle_name`` / ``right_handle_name``), held ``BAR_STANDOFF_M`` in front
  of the door by two connectors, as RoboCasa's ``BarHandle`` does.

In the cabinet's own frame its front faces -x (toward the robot at yaw 0). Each episode draws
the target door (left or right) and the cabinet pose from numpy's global generator, so
``evaluators.sim_env.reset_door_env(env, seed)`` makes an episode reproducible.
"""

from __future__ import annotations

import os
import tempfile

import numpy as np

from demoforge.evaluators.sim_env import CabinetEnvConfig, _quiet_robosuite

_quiet_robosuite()  # before robosuite's first import: its import-time warnings stay quiet
from robosuite.environments.manipulation.manipulation_env import ManipulationEnv  # noqa: E402
from robosuite.models.arenas import EmptyArena  # noqa: E402
from robosuite.models.objects import MujocoXMLObject  # noqa: E402
from robosuite.models.tasks import ManipulationTask  # noqa: E402

FIXTURE = "cab_1"  # RoboCasa's ep_meta["fixture_refs"]["fxtr"] of the cabinet
GROUP = f"{FIXTURE}_main_group"
SIDES = ("left", "right")
HINGE_RANGES = {"left": (-1.57, 0.0), "right": (0.0, 1.57)}  # rad, as RoboCasa's HingeCabinet
BAR_STANDOFF_M = 0.05  # bar axis in front of the door surface (RoboCasa's BarHandle conn_len)
WIDTH, DEPTH, HEIGHT = 0.40, 0.30, 0.42  # m, the carcass
CENTRE_Z = 1.0  # m above the floor: the handles' height
PANEL, DOOR_T, GAP = 0.015, 0.018, 0.004  # m: carcass panel, door thickness, door gap
CLEARANCE = 0.003  # m between the closed doors and the carcass front
HANDLE_FROM_HINGE = 0.16  # m along the door from the hinge line to the bar
BAR_HALF = 0.08  # m, half-length of the bar


def hinge_joint(side: str) -> str:
    """Full name of a door's hinge joint, e.g. ``cab_1_main_group_leftdoorhinge``."""
    return f"{GROUP}_{side}doorhinge"


def handle_geom(side: str) -> str:
    """Full name of a door's bar geom, e.g. ``cab_1_main_group_left_door_handle_handle``."""
    return f"{GROUP}_{side}_door_handle_handle"


def _handle_xml(side: str, y: float) -> str:
    """The handle body on the outer door surface at door-local ``y`` (m); its y axis points
    into the door (as robosuite's Door handle and RoboCasa's handle frames do)."""
    d = f"main_group_{side}_door_handle"
    s = BAR_STANDOFF_M
    return f"""
            <body name="{d}_main" pos="{-DOOR_T / 2:.4f} {y:.4f} 0" euler="0 0 -1.5708">
              <site name="{d}_default_site" pos="0 0 0" size="0.003" rgba="0 0 0 0"/>
              <geom name="{d}_handle" type="capsule" size="0.012 {BAR_HALF}" pos="0 {-s} 0"
                    friction="1.5 0.01 0.001" material="cab_metal"/>
              <geom name="{d}_connector_top" type="capsule" size="0.007 {s / 2:.4f}"
                    pos="0 {-s / 2:.4f} {BAR_HALF - 0.01:.3f}" euler="1.5708 0 0" material="cab_metal"/>
              <geom name="{d}_connector_bottom" type="capsule" size="0.007 {s / 2:.4f}"
                    pos="0 {-s / 2:.4f} {-(BAR_HALF - 0.01):.3f}" euler="1.5708 0 0"
                    material="cab_metal"/>
            </body>"""


def _door_xml(side: str) -> str:
    """One door: hinge body on the carcass's front edge, panel, handle near the free edge."""
    sign = 1.0 if side == "left" else -1.0  # left door hinges on +y (the robot's left)
    half = WIDTH / 4 - GAP / 2  # half-width of one door panel
    lo, hi = HINGE_RANGES[side]
    hinge_x, hinge_y = -DOOR_T - CLEARANCE, sign * WIDTH / 2  # the door's outer front edge
    return f"""
        <body name="main_group_{side}hingedoor" pos="{hinge_x:.4f} {hinge_y:.4f} 0">
          <joint name="main_group_{side}doorhinge" type="hinge" axis="0 0 1" pos="0 0 0"
                 range="{lo} {hi}" limited="true" damping="0.5" frictionloss="0.3" armature="0.01"/>
          <body name="main_group_{side}_door_main" pos="{DOOR_T / 2:.4f} {-sign * half:.4f} 0">
            <geom name="main_group_{side}_door_door" type="box"
                  size="{DOOR_T / 2:.4f} {half:.4f} {HEIGHT / 2 - 0.005:.4f}" material="cab_wood"/>{
        _handle_xml(side, sign * (half - HANDLE_FROM_HINGE))
    }
          </body>
        </body>"""


def cabinet_xml() -> str:
    """The cabinet as a robosuite object MJCF (names before robosuite adds ``cab_1_``)."""
    w, d, h, t = WIDTH / 2, DEPTH / 2, HEIGHT / 2, PANEL / 2
    panels = {
        "back": (d * 2 - t, 0, 0, t, w, h),
        "left": (d, w - t, 0, d, t, h),
        "right": (d, -(w - t), 0, d, t, h),
        "top": (d, 0, h - t, d, w, t),
        "bottom": (d, 0, -(h - t), d, w, t),
        "shelf": (d, 0, 0, d - t, w - 2 * t, t),
    }
    geoms = "".join(
        f'\n          <geom name="main_group_{n}" type="box" pos="{x:.4f} {y:.4f} {z:.4f}" '
        f'size="{sx:.4f} {sy:.4f} {sz:.4f}" material="cab_wood"/>'
        for n, (x, y, z, sx, sy, sz) in panels.items()
    )
    plinth_h = (CENTRE_Z - h) / 2
    xml = f"""<mujoco model="hinge_cabinet">
  <asset>
    <material name="cab_wood" rgba="0.62 0.45 0.30 1" specular="0.2" shininess="0.1"/>
    <material name="cab_metal" rgba="0.8 0.8 0.82 1" specular="0.8" shininess="0.6"/>
  </asset>
  <worldbody>
    <body>
      <body name="object">
        <geom name="plinth" type="box" pos="{d:.4f} 0 {plinth_h:.4f}"
              size="{d - 0.02:.4f} {w - 0.02:.4f} {plinth_h:.4f}" material="cab_wood"/>
        <body name="main_group_main" pos="0 0 {CENTRE_Z}">{geoms}{_door_xml("left")}{
        _door_xml("right")
    }
        </body>
      </body>
      <site name="bottom_site" pos="0 0 0" rgba="0 0 0 0" size="0.005"/>
      <site name="top_site" pos="0 0 {CENTRE_Z + h:.4f}" rgba="0 0 0 0" size="0.005"/>
      <site name="horizontal_radius_site" pos="{d:.4f} {w:.4f} 0" rgba="0 0 0 0" size="0.1"/>
    </body>
  </worldbody>
</mujoco>
"""
    return xml.replace("<geom ", '<geom group="0" ')  # collision geoms (robosuite adds visuals)


def cabinet_object(name: str = FIXTURE):
    """The cabinet as a fixed robosuite ``MujocoXMLObject`` (no free joint)."""
    fd, path = tempfile.mkstemp(suffix=".xml", prefix="demoforge_cabinet_")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(cabinet_xml())
        return MujocoXMLObject(path, name=name, joints=None, obj_type="all")
    finally:
        os.unlink(path)


class TwoDoorCabinet(ManipulationEnv):
    """Panda in front of a two-door hinge cabinet; the target door is drawn per episode.

    ``placement_initializer`` (set by ``make_cabinet_env``) places the cabinet. Success
    (``_check_success``): the target door open to ``success_openness`` of its range.
    """

    success_openness = 0.9

    def __init__(self, robots, **kwargs):
        self.placement_initializer = kwargs.pop("placement_initializer", None)
        self.target_side = "left"
        super().__init__(robots=robots, base_types="default", **kwargs)

    def _load_model(self):
        super()._load_model()
        robot = self.robots[0].robot_model
        robot.set_base_xpos(robot.base_xpos_offset["empty"])
        arena = EmptyArena()
        arena.set_origin([0, 0, 0])
        arena.set_camera(
            camera_name="agentview",
            pos=[-0.55, 0.75, 1.65],  # front-left of the cabinet, at (-0.12, -0.18, 0.95)
            quat=[-0.19, -0.1003, 0.4559, 0.8637],
        )
        self.cabinet = cabinet_object()
        if self.placement_initializer is not None:
            self.placement_initializer.reset()
            self.placement_initializer.add_objects(self.cabinet)
        self.model = ManipulationTask(
            mujoco_arena=arena,
            mujoco_robots=[robot],
            mujoco_objects=self.cabinet,
        )

    def _setup_references(self):
        super()._setup_references()
        self.hinge_qpos_addr = {
            side: self.sim.model.get_joint_qpos_addr(hinge_joint(side)) for side in SIDES
        }

    def _reset_internal(self):
        super()._reset_internal()
        if self.deterministic_reset:
            return  # a saved model and state (reset_from_xml_string): keep the target
        self.target_side = SIDES[int(np.random.randint(len(SIDES)))]
        if self.placement_initializer is not None:
            pos, quat, _ = self.placement_initializer.sample()[self.cabinet.name]
            body = self.sim.model.body_name2id(self.cabinet.root_body)
            self.sim.model.body_pos[body] = pos
            self.sim.model.body_quat[body] = quat

    def door_openness(self, side: str) -> float:
        """Openness in [0, 1] of one door: |q| over its range (both ranges touch 0)."""
        lo, hi = HINGE_RANGES[side]
        q = float(self.sim.data.qpos[self.hinge_qpos_addr[side]])
        return abs(q) / (hi - lo)

    @property
    def target_door_joint(self) -> str:
        """The hinge joint name of this episode's target door."""
        return hinge_joint(self.target_side)

    @property
    def placement_body(self) -> str:
        return self.cabinet.root_body

    def reward(self, action=None):
        return float(self._check_success())

    def _check_success(self):
        return self.door_openness(self.target_side) >= self.success_openness

    def episode_meta(self) -> dict:
        """RoboCasa's ep_meta keys for this episode (``fixture_refs``, ``lang``, ...)."""
        robot_base = self.robots[0].robot_model.base_xpos_offset["empty"]
        return {
            "layout_id": None,
            "style_id": None,
            "object_cfgs": [],
            "fixtures": {FIXTURE: {"cls": "HingeCabinet", "name": GROUP}},
            "gen_textures": {},
            "lang": f"open the {self.target_side} door",
            "fixture_refs": {"fxtr": FIXTURE},
            "cam_configs": {},
            "init_robot_base_pos": [float(v) for v in robot_base],
            "init_robot_base_ori": [0.0, 0.0, 0.0],
            "target_door": self.target_side,
            "target_door_joint": self.target_door_joint,
        }


def make_cabinet_env(cfg: CabinetEnvConfig):
    """The two-door cabinet env with a Panda and robosuite's default OSC_POSE delta controller
    (the same controller and rates as ``make_door_env``)."""
    _quiet_robosuite()
    from demoforge.evaluators.sim_env import (
        _render_in_own_context,
        arm_controller,
        placement_sampler,
        robosuite_kwargs,
    )

    _render_in_own_context()
    sampler = placement_sampler(cfg, ensure_valid_placement=False, reference_pos=(0.0, 0.0, 0.0))
    env = TwoDoorCabinet(
        controller_configs=arm_controller(cfg.robot),
        placement_initializer=sampler,
        **robosuite_kwargs(cfg),
    )
    env.demoforge_visual_shift = cfg.visual_shift
    return env
