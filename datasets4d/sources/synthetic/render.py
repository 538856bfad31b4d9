"""Rendering tabletop episodes with exact 4D ground truth: RGB, depth, flow, scene flow, masks, poses.

A pure-numpy ray caster renders a textured table in a room, 2-4 rigid boxes
and a two-finger gripper that pushes one box; the camera orbits the table.
Every quantity is analytic, so the ground truth is exact:

* ``depth``: ray parameter of the nearest hit along the camera z axis.
* ``flow``: each pixel's surface point moved rigidly with its body to t+1 and
  projected with the camera of t+1; NaN when that point leaves the image or is
  hidden at t+1 (checked by an exact ray cast at the sub-pixel target).
* ``sceneflow``: ``P_{t+1} - P_t`` with ``P_t = D_t(p) K^-1 [p, 1]`` (camera
  frame of t) and ``P_{t+1} = D_{t+1}(p') K^-1 [p', 1]`` (camera frame of
  t+1), ``p' = p + flow``.  This is the dataset convention; with a moving
  camera it includes ego-motion.  :func:`ego_compensated_sceneflow` gives the
  object motion only.

Colours are a fixed function of each body's own coordinates (lighting is
baked per face), so brightness constancy holds exactly between frames.

Conventions: flow is valid only where ``p + flow`` lies in ``[0, W-1] x [0, H-1]``
(so bilinear sampling at the target is defined); ``dynamic`` marks the bodies
(objects, gripper) whose world pose changes between frame t and a neighbouring
frame t-1 or t+1 of the episode; ``action[t] = (state[t+1][:4] - state[t][:4],
state[t+1][4])`` and the gripper opening reaches the commanded target in one step.

World frame: z up, table top at z = 0.  Camera frame: OpenCV (x right,
y down, z forward).  Pixel centres sit at integer coordinates (u = column,
v = row).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator

import numpy as np

from datasets4d.sources.synthetic.raycast import (
    Hits,
    camera_inside_box,
    cast_rays,
    move_hits,
    moving_bodies,
    pixel_rays,
    project,
    scene_primitives,
    visible_at,
)
from datasets4d.sources.synthetic.scene import (
    TabletopScene,
    body_poses,
    camera_pose,
    gripper_state,
    intrinsics,
    sample_scene,
)
from datasets4d.sources.synthetic.textures import TEX_SIZE


@dataclass
class TabletopFrame:
    """One rendered frame with its exact ground truth (conventions: module docstring).

    ``sceneflow`` follows the dataset formula ``P_{t+1} - P_t`` with ``P_{t+1}`` in the
    camera frame of t+1, so with the moving camera it includes ego-motion; use
    :func:`ego_compensated_sceneflow` for the object motion alone.
    """

    index: int
    timestamp: float  # seconds, index / fps
    rgb: np.ndarray  # HxWx3 uint8
    depth: np.ndarray  # HxW float32, metres along camera z, all > 0
    flow: np.ndarray  # HxWx2 float32 forward flow t -> t+1 (u, v) px; NaN occluded/out
    sceneflow: np.ndarray  # HxWx3 float32 m, P_{t+1} (cam t+1) - P_t (cam t); NaN where flow is
    object_id: np.ndarray  # HxW uint8: 0 table/room, 1..N objects, N+1 gripper
    dynamic: np.ndarray  # HxW bool: bodies moving within frames [t-1, t+1]
    intrinsics: np.ndarray  # 3x3 float64 K
    pose: np.ndarray  # 4x4 float64 camera-to-world
    state: np.ndarray  # float32 (5,): gripper x, y, z (world), yaw, opening
    action: np.ndarray  # float32 (5,): dx, dy, dz, dyaw to t+1, target opening
    object_poses: np.ndarray | None = None  # (N+1)x4x4 float64 body-to-world: objects 1..N, gripper


@dataclass
class TabletopEpisode:
    """A lazily rendered episode: iterate ``frames`` once."""

    task: str
    fps: float
    width: int
    height: int
    frames: Iterator[TabletopFrame]
    num_frames: int
    seed: int
    scene: TabletopScene | None = None  # analytic ground-truth geometry (tests, debugging)


def sample_texture(scene: TabletopScene, hits: Hits) -> np.ndarray:
    """Baked colour (M x 3 float32 in [0, 1]) at each hit: bilinear, periodic, in body coordinates."""
    k, L = hits.prim, hits.local
    pf = k * 6 + hits.face  # (primitive, face) index
    axis = hits.face // 2  # texture axes: the two local axes spanning the face
    offset = np.take(scene.face_offset.reshape(-1, 2), pf, axis=0)
    texel = np.take(scene.prim_texel, k)
    x = (np.where(axis == 0, L[1], np.where(axis == 1, L[2], L[0])) + offset[:, 0]) / texel
    y = (np.where(axis == 0, L[2], np.where(axis == 1, L[0], L[1])) + offset[:, 1]) / texel
    x0, y0 = np.floor(x), np.floor(y)
    wx, wy = (x - x0).astype(np.float32)[:, None], (y - y0).astype(np.float32)[:, None]
    mask = TEX_SIZE - 1
    i0, j0 = x0.astype(np.int64) & mask, y0.astype(np.int64) & mask
    i1 = (i0 + 1) & mask
    tile = np.take(scene.prim_texture, k) * TEX_SIZE
    row0, row1 = (tile + j0) * TEX_SIZE, (tile + ((j0 + 1) & mask)) * TEX_SIZE
    flat = scene.textures.reshape(-1, 3)
    c00, c01 = np.take(flat, row0 + i0, axis=0), np.take(flat, row0 + i1, axis=0)
    c10, c11 = np.take(flat, row1 + i0, axis=0), np.take(flat, row1 + i1, axis=0)
    top = c00 + wx * (c01 - c00)
    bottom = c10 + wx * (c11 - c10)
    shade = np.take(scene.face_shade.ravel(), pf)[:, None]
    return (top + wy * (bottom - top)) * shade


def mul3(points: np.ndarray, M: np.ndarray) -> np.ndarray:
    """Points (..., 3) @ M (3x3) elementwise: no BLAS threads, bit-identical everywhere."""
    return points[..., 0:1] * M[0] + points[..., 1:2] * M[1] + points[..., 2:3] * M[2]


def ego_compensated_sceneflow(frame_t: TabletopFrame, pose_t1: np.ndarray) -> np.ndarray:
    """Object motion only, X' - X rotated into the camera frame of t (zero on static surfaces).

    Recovers X from (depth, K, pose) of frame t and X' from ``P_t + sceneflow`` and the
    camera-to-world pose of t+1; NaN where the scene flow is NaN.
    """
    h, w = frame_t.depth.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    K = frame_t.intrinsics
    p_t = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    p_t *= frame_t.depth[..., None].astype(np.float64)
    p_t1 = p_t + frame_t.sceneflow.astype(np.float64)
    R0, o0 = frame_t.pose[:3, :3], frame_t.pose[:3, 3]
    x_t = mul3(p_t, R0.T) + o0
    x_t1 = mul3(p_t1, pose_t1[:3, :3].T) + pose_t1[:3, 3]
    return mul3(x_t1 - x_t, R0).astype(np.float32)


# --- frames and episodes ---------------------------------------------------------------------


def gripper_action(scene: TabletopScene, index: int, num_frames: int) -> np.ndarray:
    """Action at a frame: state delta to the next frame and the next opening (last frame repeats)."""
    if num_frames >= 2 and index >= num_frames - 1:
        index = num_frames - 2
    now = gripper_state(scene, index / scene.fps)
    nxt = gripper_state(scene, (index + 1) / scene.fps)
    return np.array([*(nxt[:4] - now[:4]), nxt[4]], dtype=np.float32)


def render_frame(scene: TabletopScene, index: int, width: int, height: int, num_frames: int) -> TabletopFrame:
    """Render frame index of an episode of num_frames frames with all its ground truth."""
    t0, t1 = index / scene.fps, (index + 1) / scene.fps
    K = intrinsics(width, height)
    pose0, pose1 = camera_pose(scene, t0), camera_pose(scene, t1)
    prims0 = scene_primitives(scene, t0)
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    u, v = u.ravel(), v.ravel()
    if camera_inside_box(prims0, pose0[:3, 3]):
        raise RuntimeError(f"seed {scene.seed}: the camera is inside a body at frame {index}")
    hits = cast_rays(prims0, K, pose0, u, v)
    colour = sample_texture(scene, hits)
    rgb = np.clip(np.rint(colour * 255.0), 0, 255).astype(np.uint8).reshape(height, width, 3)

    flow = np.full((height * width, 2), np.nan, dtype=np.float32)
    sceneflow = np.full((height * width, 3), np.nan, dtype=np.float32)
    if index < num_frames - 1:
        prims1 = scene_primitives(scene, t1)
        cam1, u1, v1 = project(K, pose1, move_hits(hits, prims0, prims1))
        ok = visible_at(prims1, K, pose1, u1, v1, cam1[2], hits.prim, width, height)
        cam0 = pixel_rays(K, np.eye(4), u[ok], v[ok]) * hits.depth[ok]  # D_t(p) K^-1 [p, 1]
        flow[ok] = np.stack([u1[ok] - u[ok], v1[ok] - v[ok]], axis=1)
        sceneflow[ok] = (cam1[:, ok] - cam0).T

    ids = scene.prim_object_id[hits.prim]
    moving_ids = np.unique(scene.prim_object_id[moving_bodies(scene, index, num_frames)])
    dynamic = np.isin(ids, moving_ids[moving_ids > 0])
    return TabletopFrame(
        index=index,
        timestamp=t0,
        rgb=rgb,
        depth=hits.depth.astype(np.float32).reshape(height, width),
        flow=flow.reshape(height, width, 2),
        sceneflow=sceneflow.reshape(height, width, 3),
        object_id=ids.reshape(height, width),
        dynamic=dynamic.reshape(height, width),
        intrinsics=K,
        pose=pose0,
        state=gripper_state(scene, t0).astype(np.float32),
        action=gripper_action(scene, index, num_frames),
        object_poses=body_poses(scene, t0),
    )


def render_episode(
    seed: int, num_frames: int = 32, width: int = 320, height: int = 240, fps: float = 10.0
) -> TabletopEpisode:
    """Sample the scene of seed and return an episode whose frames render lazily."""
    scene = sample_scene(seed, fps, width)
    frames = (render_frame(scene, i, width, height, num_frames) for i in range(num_frames))
    return TabletopEpisode(
        task=scene.task,
        fps=fps,
        width=width,
        height=height,
        frames=frames,
        num_frames=num_frames,
        seed=seed,
        scene=scene,
    )
