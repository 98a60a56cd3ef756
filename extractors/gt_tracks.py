"""Ground-truth point tracks from the simulator: camera projection with depth and
segmentation occlusion, in the manner of Kubric's point-tracking generator.

Given the full model of an episode (meshes kept: occlusion needs them), its joint positions
per frame and the query pixels on frame 0 of a clip, each query pixel is back-projected to
3-D with the rendered depth, attached to the body under it (the rendered segmentation) in
that body's local frame, and projected through the camera on every frame.

Conventions:

- Pixels: ``(x, y)``, x right, y down, ``(0, 0)`` the top-left corner of the top-left pixel
  (pixel centres at ``i + 0.5``) of the upright image, the same vertical flip as the
  recorded video (robosuite's renders are bottom-up; the dataset stores them upright, as
  ``mujoco.Renderer`` returns them).
- Camera: MuJoCo's, looking along its local -z with y up; intrinsics from ``cam_fovy``
  (vertical field of view) and the image size, square pixels, principal point at the image
  centre ``(W/2, H/2)``; extrinsics from ``cam_xpos`` / ``cam_xmat``.
- Depth: metric distance along the optical axis (camera -z), metres. ``mujoco.Renderer``'s
  depth rendering linearises MuJoCo's z-buffer to exactly this, so rendered and projected
  depths compare like with like.
- Visibility at frame t: the point is in front of the camera (depth > ``znear``), inside the
  image, the rendered depth (the max over the 4 pixels whose centres surround the projected
  point) is at least ``DEPTH_RATIO`` x the point's depth, and one of those 4 pixels shows the
  point's own body. Otherwise it is occluded.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from demoforge.errors import DemoforgeError

DEPTH_RATIO = 0.99  # Kubric's tolerance: occluded when rendered depth < 0.99 x point depth
# robosuite's camera renders hide group 0 (collision geoms) unless render_collision_mesh is set
ROBOSUITE_HIDDEN_GEOM_GROUPS = (0,)


class GroundTruthError(DemoforgeError, ValueError):
    """A camera or input the ground-truth renderer cannot use."""


@dataclass
class CameraPoses:
    """Per-frame camera poses. pos: (T, 3) float64 world metres; rot: (T, 3, 3) float64
    camera-to-world rotation (columns: camera x, y, z axes in world)."""

    pos: np.ndarray
    rot: np.ndarray


@dataclass
class RenderedFrames:
    """What the camera sees on each of T frames at H x W, rows top to bottom.

    depth: (T, H, W) float32, metres along the optical axis (``far`` where nothing is hit).
    body: (T, H, W) int32, the MuJoCo body id of the geom under each pixel, -1 for none.
    body_pos: (T, nbody, 3) float64 world body positions; body_rot: (T, nbody, 3, 3) float64.
    camera: the camera pose per frame; far: the far clipping distance, metres.
    """

    depth: np.ndarray
    body: np.ndarray
    body_pos: np.ndarray
    body_rot: np.ndarray
    camera: CameraPoses
    far: float


@dataclass
class GroundTruthTracks:
    """Ground-truth tracks of N query points over T frames.

    tracks: (N, T, 2) float32 pixel (x, y) (module convention); NaN behind the camera and
        for points without ground truth.
    visible: (N, T) bool; False for points without ground truth.
    query_valid: (N,) bool, the query pixel hit a body (else no ground truth).
    body: (N,) int32 body id each point is attached to (-1 if invalid).
    local: (N, 3) float64 the point in its body's frame, metres.
    point_depth: (N, T) float32 the point's depth along the optical axis, metres.
    """

    tracks: np.ndarray
    visible: np.ndarray
    query_valid: np.ndarray
    body: np.ndarray
    local: np.ndarray
    point_depth: np.ndarray


def camera_id(model: mujoco.MjModel, camera: str) -> int:
    """The id of camera ``camera``; the error lists the model's cameras."""
    cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    if cam < 0:
        names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)]
        raise GroundTruthError(f"camera {camera!r} is not in the model; it has {names}")
    return cam


def focal_length(model: mujoco.MjModel, cam: int, height: int) -> float:
    """Focal length in pixels of camera ``cam`` rendered ``height`` pixels high (from fovy)."""
    if np.any(model.cam_sensorsize[cam] > 0):
        raise GroundTruthError("cameras with sensorsize/focal intrinsics are not supported")
    return 0.5 * height / np.tan(np.deg2rad(model.cam_fovy[cam]) / 2.0)


def project(
    points: np.ndarray, cam_pos: np.ndarray, cam_rot: np.ndarray, focal: float, size: tuple
) -> tuple[np.ndarray, np.ndarray]:
    """Project world points through a camera.

    points: (..., 3) world metres; cam_pos: (3,); cam_rot: (3, 3) camera-to-world.
    focal: pixels; size: (width, height) pixels.
    Returns pixel (x, y) (..., 2) float64 (module convention) and depth (...,) float64 along
    the optical axis, metres (negative behind the camera).
    """
    width, height = size
    local = (np.asarray(points) - cam_pos) @ cam_rot  # world -> camera frame
    depth = -local[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        x = width / 2.0 + focal * local[..., 0] / depth
        y = height / 2.0 - focal * local[..., 1] / depth
    return np.stack([x, y], axis=-1), depth


def back_project(
    xy: np.ndarray, depth: np.ndarray, cam_pos: np.ndarray, cam_rot: np.ndarray, focal: float, size
) -> np.ndarray:
    """World points (N, 3) metres of pixels ``xy`` (N, 2) (module convention) at ``depth``
    (N,) metres along the optical axis; the inverse of ``project``."""
    width, height = size
    local = np.stack(
        [
            (xy[:, 0] - width / 2.0) / focal * depth,
            -(xy[:, 1] - height / 2.0) / focal * depth,
            -depth,
        ],
        axis=1,
    )
    return cam_pos + local @ cam_rot.T


class SceneRenderer:
    """Depth and body-segmentation renders of one camera of a full (meshes kept) model."""

    def __init__(
        self,
        model: mujoco.MjModel,
        camera: str,
        width: int,
        height: int,
        hidden_geom_groups: tuple[int, ...] = ROBOSUITE_HIDDEN_GEOM_GROUPS,
    ):
        self.model, self.camera, self.size = model, camera_id(model, camera), (width, height)
        self.option = mujoco.MjvOption()
        for group in hidden_geom_groups:
            self.option.geomgroup[group] = 0
        self.option.sitegroup[:] = 0  # sites are markers, not surfaces: keep them out of depth
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, height)
        self.data = mujoco.MjData(model)
        self.renderer = mujoco.Renderer(model, height=height, width=width)
        self.far = float(model.vis.map.zfar * model.stat.extent)
        self.near = float(model.vis.map.znear * model.stat.extent)

    def close(self) -> None:
        self.renderer.close()

    def render(self, qpos: np.ndarray) -> RenderedFrames:
        """Render every frame of ``qpos`` (T, nq) joint positions."""
        model, data, r = self.model, self.data, self.renderer
        t_count, (w, h) = len(qpos), self.size
        depth = np.empty((t_count, h, w), np.float32)
        body = np.empty((t_count, h, w), np.int32)
        body_pos, body_rot = (
            np.empty((t_count, model.nbody, 3)),
            np.empty((t_count, model.nbody, 9)),
        )
        cam_pos, cam_rot = np.empty((t_count, 3)), np.empty((t_count, 9))
        geom_body = np.append(model.geom_bodyid, -1).astype(np.int32)
        for t in range(t_count):
            data.qpos[:] = qpos[t]
            mujoco.mj_kinematics(model, data)
            mujoco.mj_comPos(model, data)
            mujoco.mj_camlight(model, data)
            r.update_scene(data, camera=self.camera, scene_option=self.option)
            r.enable_depth_rendering()
            depth[t] = r.render()
            r.disable_depth_rendering()
            r.enable_segmentation_rendering()
            seg = r.render()
            r.disable_segmentation_rendering()
            geom = np.where(seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), seg[..., 0], -1)
            body[t] = geom_body[geom]
            body_pos[t], body_rot[t] = data.xpos, data.xmat
            cam_pos[t], cam_rot[t] = data.cam_xpos[self.camera], data.cam_xmat[self.camera]
        return RenderedFrames(
            depth,
            body,
            body_pos,
            body_rot.reshape(t_count, -1, 3, 3),
            CameraPoses(cam_pos, cam_rot.reshape(t_count, 3, 3)),
            self.far,
        )


def attach_queries(
    frames: RenderedFrames, queries: np.ndarray, focal: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Back-project ``queries`` (N, 2) pixel (x, y) on frame 0 onto the body under each.

    Returns body ids (N,) int32 (-1: nothing hit), points in body frames (N, 3) metres, and
    the validity mask (N,) bool.
    """
    _, h, w = frames.depth.shape
    cols = np.clip(np.floor(queries[:, 0]).astype(int), 0, w - 1)
    rows = np.clip(np.floor(queries[:, 1]).astype(int), 0, h - 1)
    depth = frames.depth[0, rows, cols].astype(np.float64)
    body = frames.body[0, rows, cols]
    valid = (body >= 0) & (depth < 0.999 * frames.far)
    cam = frames.camera
    world = back_project(queries.astype(np.float64), depth, cam.pos[0], cam.rot[0], focal, (w, h))
    safe = np.where(valid, body, 0)
    pos, rot = frames.body_pos[0, safe], frames.body_rot[0, safe]
    local = np.einsum("nji,nj->ni", rot, world - pos)  # R^T (p - x)
    return np.where(valid, body, -1).astype(np.int32), local, valid


def _neighbours(xy: np.ndarray, w: int, h: int) -> tuple[np.ndarray, np.ndarray]:
    """Rows and columns (..., 4) of the 4 pixels whose centres surround ``xy`` (..., 2)."""
    col0 = np.floor(np.nan_to_num(xy[..., 0]) - 0.5).astype(int)
    row0 = np.floor(np.nan_to_num(xy[..., 1]) - 0.5).astype(int)
    cols = np.clip(np.stack([col0, col0 + 1, col0, col0 + 1], -1), 0, w - 1)
    rows = np.clip(np.stack([row0, row0, row0 + 1, row0 + 1], -1), 0, h - 1)
    return rows, cols


def ground_truth_tracks(
    frames: RenderedFrames, queries: np.ndarray, focal: float, near: float = 0.0
) -> GroundTruthTracks:
    """Ground-truth tracks of ``queries`` (N, 2) float pixel (x, y) on frame 0 over the T
    rendered ``frames``; see the module docstring for the visibility rule."""
    t_count, h, w = frames.depth.shape
    body, local, valid = attach_queries(frames, np.asarray(queries, np.float64), focal)
    safe = np.where(valid, body, 0)
    # world position of every point on every frame: x_b(t) + R_b(t) @ local
    world = frames.body_pos[:, safe] + np.einsum("tnij,nj->tni", frames.body_rot[:, safe], local)
    cam = frames.camera
    xy, depth = zip(
        *(project(world[t], cam.pos[t], cam.rot[t], focal, (w, h)) for t in range(t_count)),
        strict=True,
    )
    xy, depth = np.stack(xy, axis=1), np.stack(depth, axis=1)  # (N, T, 2), (N, T)
    in_front = depth > max(near, 1e-9)
    inside = in_front & (xy[..., 0] >= 0) & (xy[..., 0] < w) & (xy[..., 1] >= 0) & (xy[..., 1] < h)
    rows, cols = _neighbours(xy, w, h)
    frame_index = np.arange(t_count)[None, :, None]
    rendered_depth = frames.depth[frame_index, rows, cols].max(-1)
    same_body = (frames.body[frame_index, rows, cols] == body[:, None, None]).any(-1)
    visible = inside & (rendered_depth >= DEPTH_RATIO * depth) & same_body & valid[:, None]
    xy[~in_front] = np.nan
    xy[~valid] = np.nan
    return GroundTruthTracks(
        tracks=xy.astype(np.float32),
        visible=visible,
        query_valid=valid,
        body=body,
        local=local,
        point_depth=depth.astype(np.float32),
    )
