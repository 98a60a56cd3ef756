"""robosuite's Door task as demoforge records and evaluates it.

One place defines the environment settings, the 16-d proprioceptive state, the 7-d action
and the camera frames, so that ``collect`` and ``eval sim`` can never disagree.
"""

from __future__ import annotations

import contextlib
import logging
import os
from dataclasses import asdict, dataclass, field

import numpy as np

from demoforge.errors import OptionError
from demoforge.options import NAMES, option
from demoforge.registry import Registry

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

STATE_NAMES: list[str] = (
    ["eef_pos_x", "eef_pos_y", "eef_pos_z"]
    + ["eef_quat_x", "eef_quat_y", "eef_quat_z", "eef_quat_w"]
    + ["gripper_qpos_left", "gripper_qpos_right"]
    + [f"joint_pos_{i}" for i in range(1, 8)]
)
ACTION_NAMES: list[str] = [
    "delta_eef_x",
    "delta_eef_y",
    "delta_eef_z",
    "delta_eef_rot_x",
    "delta_eef_rot_y",
    "delta_eef_rot_z",
    "gripper",
]
STATE_UNITS = "m (eef_pos), xyzw quaternion (eef_quat), m (gripper_qpos), rad (joint_pos)"
ACTION_UNITS = (
    "OSC_POSE delta in [-1, 1]: x 0.05 m, rotation x 0.5 rad per step; gripper -1 open, +1 close"
)
# door placement ranges (x m, y m, yaw rad), relative to the table centre. "default": a little
# wider than robosuite's own; "wide": wide enough that a policy blind to the door cannot
# memorise where the handle is. Measured with benchmarks/placement_success.py (200 steps max):
# the scripted expert opens the door (>= 0.9) in 20/20 default and 19/20 wide episodes of seeds
# 1000-1019, 37/40 wide of seeds 0-39; a blind policy (one expert episode's actions replayed
# open loop on the other seeds, twice) in 20/36 default, 5/36 and 8/76 wide.
PLACEMENTS: dict[str, tuple[tuple[float, float], tuple[float, float], tuple[float, float]]] = {
    "default": ((0.05, 0.11), (-0.04, 0.04), (-np.pi / 2.0 - 0.25, -np.pi / 2.0 + 0.05)),
    "wide": ((0.03, 0.21), (-0.26, 0.26), (-np.pi / 2.0 - 0.30, -np.pi / 2.0 + 0.30)),
}


def _visual_shifts() -> tuple[str, ...]:
    from demoforge.evaluators.visual_shift import VISUAL_SHIFTS

    return VISUAL_SHIFTS


@dataclass(frozen=True)
class DoorEnvConfig:
    """Settings of the Door task. ``cameras`` empty means no rendering at all."""

    cameras: tuple[str, ...] = option(
        ("agentview",),
        "Comma-separated robosuite cameras, e.g. agentview,robot0_eye_in_hand.",
        codec=NAMES,
    )
    image_size: int = option(128, "Square camera resolution in pixels.", minimum=16)
    use_latch: bool = option(False, "Use the Door's latch (the handle must be turned).")
    control_freq: int = option(20, cli=False)
    horizon: int = option(500, cli=False)
    robot: str = option("Panda", cli=False)
    placement: str = option(  # the door's x, y and yaw ranges
        "default", "Placement ranges: default or wide.", choices=lambda: tuple(PLACEMENTS)
    )
    visual_shift: str = option(  # applied at each reset
        "none", "Rendering shift: none, light, camera or texture.", choices=_visual_shifts
    )
    env_name: str = field(default="Door", init=False)

    def __post_init__(self) -> None:
        if self.placement not in PLACEMENTS:
            raise OptionError(
                f"unknown placement {self.placement!r}; choose one of: {', '.join(PLACEMENTS)}"
            )

    @property
    def placement_ranges(self) -> dict[str, tuple[float, float]]:
        """``{"x": (lo, hi) m, "y": (lo, hi) m, "yaw": (lo, hi) rad}`` of the door placement."""
        x, y, yaw = PLACEMENTS[self.placement]
        return {"x": x, "y": y, "yaw": yaw}

    def to_dict(self) -> dict:
        d = asdict(self)
        d["cameras"] = list(self.cameras)
        d["placement_ranges"] = {k: list(v) for k, v in self.placement_ranges.items()}
        return d


# cabinet placement ranges (x m of the cabinet front, y m, yaw rad) about the robot's front.
# Measured with the cabinet expert (see evaluators/cabinet_env.py and benchmarks/expert_success.py).
CABINET_PLACEMENTS: dict[
    str, tuple[tuple[float, float], tuple[float, float], tuple[float, float]]
] = {
    "default": ((-0.08, -0.02), (-0.33, -0.27), (-np.pi / 2.0 + 0.45, -np.pi / 2.0 + 0.75)),
    "wide": ((-0.13, -0.03), (-0.37, -0.25), (-np.pi / 2.0 + 0.45, -np.pi / 2.0 + 0.85)),
}


@dataclass(frozen=True)
class CabinetEnvConfig(DoorEnvConfig):
    """Settings of the two-door cabinet task (evaluators.cabinet_env); ``placement`` names a
    ``CABINET_PLACEMENTS`` entry; ``use_latch`` does not apply."""

    env_name: str = field(default="TwoDoorCabinet", init=False)

    def __post_init__(self) -> None:
        if self.placement not in CABINET_PLACEMENTS:
            raise OptionError(
                f"unknown placement {self.placement!r}; choose one of: "
                + ", ".join(CABINET_PLACEMENTS)
            )
        if self.use_latch:
            raise OptionError("the cabinet's doors have no latch (--use-latch is for door)")
        if self.visual_shift == "texture":  # it swaps the Door's and the table's materials
            raise OptionError("--visual-shift texture needs the Door's materials: not on cabinet")

    @property
    def placement_ranges(self) -> dict[str, tuple[float, float]]:
        """``{"x": (lo, hi) m, "y": (lo, hi) m, "yaw": (lo, hi) rad}`` of the cabinet."""
        x, y, yaw = CABINET_PLACEMENTS[self.placement]
        return {"x": x, "y": y, "yaw": yaw}


ENV_CONFIGS: Registry[type[DoorEnvConfig]] = Registry("env")
ENV_CONFIGS.add("door", DoorEnvConfig, "robosuite's Door (one door, Panda)")
ENV_CONFIGS.add(
    "cabinet", CabinetEnvConfig, "a two-door hinge cabinet with RoboCasa's HingeCabinet names"
)
SUPPORTED_ENVS = ENV_CONFIGS.names()


def env_config(env: str, **kwargs) -> DoorEnvConfig:
    """The config of a ``SUPPORTED_ENVS`` task (``door``, ``cabinet``) with ``kwargs`` set."""
    return ENV_CONFIGS.get(env)(**kwargs)


def env_key(cfg: DoorEnvConfig) -> str:
    """The ``SUPPORTED_ENVS`` name of a config (``door`` or ``cabinet``)."""
    return next(k for k, c in ENV_CONFIGS.items() if type(cfg) is c)


def _quiet_robosuite() -> None:
    """Import robosuite with its import-time warnings (no private macro file, no
    robosuite_models, no mink) kept off stderr, where they break up the progress display;
    an import error is still raised. Its later warnings are kept at ERROR."""
    import sys

    if "robosuite" not in sys.modules:
        saved, devnull = os.dup(2), os.open(os.devnull, os.O_WRONLY)
        try:
            os.dup2(devnull, 2)
            import robosuite  # noqa: F401
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            os.close(devnull)
    for name in ("robosuite", "robosuite_logs"):
        logging.getLogger(name).setLevel(logging.ERROR)


def _render_in_own_context() -> None:
    """Make robosuite's offscreen renderer use its own GL context (installed once).

    robosuite's ``MjRenderContext`` makes its EGL context current only when it is created, and
    its ``__del__`` frees its GL objects in whichever context is current, then calls
    ``eglReleaseThread``. Every hard reset leaves the previous context in a reference cycle; when
    the garbage collector frees it in the middle of an episode, the live context is released and
    every later frame of that episode is read with no context current: uninitialised memory
    (noise, or a stale frame). Here rendering and reading make their own context current first,
    and a context is freed inside itself.
    """
    from robosuite.utils import binding_utils

    context_class = binding_utils.MjRenderContext
    if getattr(context_class, "_demoforge_own_context", False):
        return
    render, read_pixels, delete = (
        context_class.render,
        context_class.read_pixels,
        context_class.__del__,
    )

    def render_current(self, *args, **kwargs):
        self.gl_ctx.make_current()
        return render(self, *args, **kwargs)

    def read_pixels_current(self, *args, **kwargs):
        self.gl_ctx.make_current()
        return read_pixels(self, *args, **kwargs)

    def delete_in_own_context(self):
        if getattr(getattr(self, "gl_ctx", None), "_context", None):
            with contextlib.suppress(Exception):  # at exit the EGL display is already gone
                self.gl_ctx.make_current()
        delete(self)

    context_class.render, context_class.read_pixels = render_current, read_pixels_current
    context_class.__del__ = delete_in_own_context
    context_class._demoforge_own_context = True


def robosuite_kwargs(cfg: DoorEnvConfig) -> dict:
    """The robosuite environment arguments every task here shares: the robot, offscreen
    rendering only for the configured cameras, the control rate and horizon."""
    return {
        "robots": cfg.robot,
        "has_renderer": False,
        "has_offscreen_renderer": bool(cfg.cameras),
        "use_camera_obs": bool(cfg.cameras),
        "camera_names": list(cfg.cameras) or "agentview",
        "camera_heights": cfg.image_size,
        "camera_widths": cfg.image_size,
        "control_freq": cfg.control_freq,
        "horizon": cfg.horizon,
        "ignore_done": True,
        "hard_reset": True,
    }


def arm_controller(robot: str) -> dict:
    """robosuite's BASIC composite controller of ``robot`` with its right arm only (OSC_POSE
    delta): the controller of every env here."""
    from robosuite.controllers import load_composite_controller_config

    controller = load_composite_controller_config(controller="BASIC", robot=robot)
    controller["body_parts"] = {"right": controller["body_parts"]["right"]}
    return controller


def placement_sampler(cfg: DoorEnvConfig, **kwargs):
    """robosuite's uniform placement sampler over ``cfg.placement_ranges`` (x, y, yaw about z);
    ``kwargs``: the sampler's other arguments (objects, validity check, reference)."""
    from robosuite.utils.placement_samplers import UniformRandomSampler

    ranges = cfg.placement_ranges
    return UniformRandomSampler(
        name="ObjectSampler",
        x_range=list(ranges["x"]),
        y_range=list(ranges["y"]),
        rotation=ranges["yaw"],
        rotation_axis="z",
        ensure_object_boundary_in_range=False,
        **kwargs,
    )


def make_door_env(cfg: DoorEnvConfig, soft_reset: bool = False):
    """A robosuite Door env with a Panda arm and the default OSC_POSE delta controller; a
    ``CabinetEnvConfig`` gives the two-door cabinet env (``evaluators.cabinet_env``).
    ``soft_reset``: a reset re-samples the placement into the same model instead of rebuilding
    it and its renderer (robosuite's ``hard_reset=False``)."""
    if isinstance(cfg, CabinetEnvConfig):
        from demoforge.evaluators.cabinet_env import make_cabinet_env

        env = make_cabinet_env(cfg)
        env.hard_reset = not soft_reset
        return env
    _quiet_robosuite()
    import robosuite

    _render_in_own_context()
    _quiet_robosuite()
    env = robosuite.make(
        "Door",
        controller_configs=arm_controller(cfg.robot),
        use_latch=cfg.use_latch,
        **robosuite_kwargs(cfg),
    )
    env.placement_initializer = placement_sampler(
        cfg, mujoco_objects=env.door, ensure_valid_placement=True, reference_pos=env.table_offset
    )
    env.demoforge_visual_shift = cfg.visual_shift
    env.hard_reset = not soft_reset
    return env


def reset_door_env(env, seed: int) -> dict:
    """Reset with the door placement and robot noise drawn from ``seed`` (robosuite draws
    from numpy's global generator, so seeding it makes the episode reproducible)."""
    np.random.seed(seed)
    obs = env.reset()
    shift = getattr(env, "demoforge_visual_shift", "none")
    if shift != "none":
        from demoforge.evaluators.visual_shift import apply_visual_shift

        apply_visual_shift(env, shift, seed)
        env.sim.forward()  # camera poses are derived quantities
        obs = observe(env)
    return obs


def robosuite_success(env) -> bool:
    """robosuite's own success of the task (Door: hinge > 0.3 rad)."""
    return bool(env._check_success())


def proprio_state(env) -> np.ndarray:
    """The 16-d ``observation.state`` (float32, ``STATE_NAMES`` order) of the current state.

    Read from the simulator after ``mj_kinematics`` rather than from robosuite's observables,
    which are computed before the last physics substep integrates and so lag the saved state
    by one substep (about 1-2 mm of eef motion); this keeps the recorded state and a replay of
    the saved ``[time, qpos, qvel]`` identical.
    """
    import mujoco

    model, data = mujoco_of(env)
    mujoco.mj_kinematics(model, data)
    robot = env.robots[0]
    eef_site = robot.eef_site_id["right"]
    eef_body = mujoco.mj_name2id(
        model, mujoco.mjtObj.mjOBJ_BODY, robot.robot_model.eef_name["right"]
    )
    quat_wxyz = data.xquat[eef_body]
    return np.concatenate(
        [
            data.site_xpos[eef_site],
            quat_wxyz[[1, 2, 3, 0]],
            data.qpos[robot._ref_gripper_joint_pos_indexes["right"]],
            data.qpos[robot._ref_joint_pos_indexes],
        ]
    ).astype(np.float32)


def camera_frames(obs: dict, cameras: tuple[str, ...]) -> dict[str, np.ndarray]:
    """``{camera: (H, W, 3) uint8}`` upright images (robosuite renders them upside down)."""
    return {cam: np.ascontiguousarray(obs[f"{cam}_image"][::-1]) for cam in cameras}


def flat_state(env) -> np.ndarray:
    """robosuite's flattened MjSimState ``[time, qpos, qvel]`` (1+nq+nv,), float64."""
    return np.asarray(env.sim.get_state().flatten(), dtype=np.float64)


def door_placement(env) -> dict:
    """Where the door (or cabinet) body ended up this episode: world position (m), yaw (rad)."""
    import mujoco

    model, data = mujoco_of(env)
    name = getattr(env, "placement_body", "Door_main")
    body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
    xmat = data.xmat[body].reshape(3, 3)
    return {"pos": data.xpos[body].tolist(), "yaw": float(np.arctan2(xmat[1, 0], xmat[0, 0]))}


def env_target_door(env, doors: list) -> int | None:
    """Index into ``doors`` (``extractors.doors.Door``) of the env's own target door, for envs
    that draw one per episode (the cabinet's ``target_door_joint``); None for the Door env."""
    joint = getattr(env, "target_door_joint", None)
    if joint is None:
        return None
    return next(i for i, d in enumerate(doors) if d.joint_name == joint)


def episode_meta(env) -> dict:
    """The env's own per-episode metadata (the cabinet: RoboCasa's ep_meta keys), or {}."""
    meta = getattr(env, "episode_meta", None)
    return meta() if callable(meta) else {}


def mujoco_of(env) -> tuple:
    """The raw ``(mujoco.MjModel, mujoco.MjData)`` under a robosuite env: the one place that
    reaches into robosuite's wrappers for them."""
    return env.sim.model._model, env.sim.data._data


def observe(env) -> dict:
    """robosuite's observations of the env's current state, recomputed (after a state was
    set directly, e.g. a replayed one)."""
    return env._get_observations(force_update=True)


def set_state(env, state: np.ndarray) -> None:
    """Set the sim to one saved ``[time, qpos, qvel]`` state of its current model (derived
    quantities recomputed)."""
    env.sim.set_state_from_flattened(np.asarray(state, dtype=np.float64))
    env.sim.forward()


def reset_to_state(env, model_xml: str, state: np.ndarray) -> dict:
    """Move the env to a saved episode: its model and one ``[time, qpos, qvel]`` state (as
    robomimic's ``EnvBase.reset_to``); returns the observations there. The controllers are
    refreshed: they cached the pose of the reset before the state was set, and without this
    the first delta is applied to that stale pose and a replay is offset by ~5 mm."""
    env.reset_from_xml_string(model_xml)
    set_state(env, state)
    for robot in env.robots:
        for controller in robot.composite_controller.part_controllers.values():
            controller.update(force=True)
            controller.reset_goal()
    return observe(env)


def arm_delta_frame(env) -> tuple[np.ndarray, np.ndarray]:
    """How the first robot's OSC delta controller reads an arm action: ``scale`` (6,), the
    position (m) and rotation (rad) one unit of action asks for, and ``base`` (3, 3), the
    rotation from the controller's reference frame (the robot base) to the world."""
    controller = env.robots[0].composite_controller.part_controllers["right"]
    span = np.asarray(controller.output_max) - np.asarray(controller.output_min)
    scale = np.broadcast_to(span / (controller.input_max - controller.input_min), (6,))
    base = controller.origin_ori
    return scale.astype(np.float64), np.eye(3) if base is None else np.asarray(base)
