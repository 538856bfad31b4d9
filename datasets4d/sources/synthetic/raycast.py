"""The ray caster of the tabletop scene: exact nearest hits of camera rays with oriented boxes.

Arrays of rays are stored as (3, M): one contiguous row per axis. Products are written out
elementwise (no BLAS threads), so results are bit-identical everywhere.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from datasets4d.sources.synthetic.scene import (
    ROOM_HI,
    ROOM_LO,
    TABLE_CENTER,
    TABLE_HALF,
    TabletopScene,
    gripper_parts,
    gripper_state,
    object_pose,
    rot_z,
)

OCCLUSION_TOL = 1e-6  # metres, |ray-cast depth - z of X'|


@dataclass
class Primitives:
    """All boxes of the scene at one instant (primitive 0 is the room, seen from inside)."""

    centers: np.ndarray  # (P, 3) world
    rotations: np.ndarray  # (P, 3, 3) local-to-world
    half: np.ndarray  # (P, 3)


@dataclass
class Hits:
    """Nearest ray hits: depth (ray parameter), primitive, face and body-local point."""

    depth: np.ndarray  # (M,) float64, camera z (rays have unit camera z)
    prim: np.ndarray  # (M,) int
    face: np.ndarray  # (M,) int, 2 * axis + (positive side)
    local: np.ndarray  # (3, M) float64, hit point in the primitive's frame
    world: np.ndarray  # (3, M) float64, hit point in the world frame


def scene_primitives(scene: TabletopScene, t: float) -> Primitives:
    """Boxes at time t: room, table, objects 1..N, gripper stem/palm/fingers."""
    boxes = [((ROOM_LO + ROOM_HI) / 2, np.eye(3), (ROOM_HI - ROOM_LO) / 2), (TABLE_CENTER, np.eye(3), TABLE_HALF)]
    for i in range(scene.num_objects):
        centre, yaw = object_pose(scene, i, t)
        boxes.append((centre, rot_z(yaw), scene.object_half[i]))
    boxes += gripper_parts(gripper_state(scene, t))
    return Primitives(np.array([b[0] for b in boxes]), np.array([b[1] for b in boxes]), np.array([b[2] for b in boxes]))


# --- ray casting -----------------------------------------------------------------------------


def rotate(R: np.ndarray, P: np.ndarray) -> np.ndarray:
    """R (3x3) @ P (3 x M) elementwise: no BLAS threads, bit-identical everywhere."""
    return np.stack([R[i, 0] * P[0] + R[i, 1] * P[1] + R[i, 2] * P[2] for i in range(3)])


def pixel_rays(K: np.ndarray, pose: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """World ray directions (3 x M) through pixel positions (u, v), scaled to unit camera z."""
    d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)])
    return rotate(pose[:3, :3], d_cam)


def safe_inverse(d: np.ndarray) -> np.ndarray:
    """1 / d with exact zeros replaced by a tiny number (slab tests stay finite)."""
    return 1.0 / np.where(d == 0.0, 1e-300, d)


def cast_room(origin: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exit distance and face of rays leaving the room box from inside (always finite)."""
    for a in range(3):
        inv = safe_inverse(dirs[a])
        t_far = np.maximum((ROOM_LO[a] - origin[a]) * inv, (ROOM_HI[a] - origin[a]) * inv)
        side = 2 * a + (dirs[a] > 0)
        if a == 0:
            depth, face = t_far, side
        else:
            closer = t_far < depth
            depth, face = np.where(closer, t_far, depth), np.where(closer, side, face)
    return depth, face


def box_candidates(
    prims: Primitives, k: int, K: np.ndarray, pose: np.ndarray, u: np.ndarray, v: np.ndarray, bounds: np.ndarray
) -> np.ndarray | None:
    """Indices of rays whose pixel lies in box k's projected bounding rectangle; None for all rays."""
    signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1)
    corners = prims.centers[k][:, None] + rotate(prims.rotations[k], signs * prims.half[k][:, None])
    cam = rotate(pose[:3, :3].T, corners - pose[:3, 3][:, None])
    if np.any(cam[2] <= 1e-6):
        return None
    pu = K[0, 0] * cam[0] / cam[2] + K[0, 2]
    pv = K[1, 1] * cam[1] / cam[2] + K[1, 2]
    lo_u, hi_u, lo_v, hi_v = pu.min() - 1, pu.max() + 1, pv.min() - 1, pv.max() + 1
    if lo_u <= bounds[0] and hi_u >= bounds[1] and lo_v <= bounds[2] and hi_v >= bounds[3]:
        return None
    return np.flatnonzero((u >= lo_u) & (u <= hi_u) & (v >= lo_v) & (v <= hi_v))


def camera_inside_box(prims: Primitives, point: np.ndarray) -> bool:
    """True if point lies inside any box (rays would start inside a body)."""
    local = np.einsum("kji,kj->ki", prims.rotations[1:], point - prims.centers[1:])
    return bool((np.abs(local) < prims.half[1:]).all(axis=1).any())


def intersect_box(
    origin: np.ndarray, dirs: np.ndarray, center: np.ndarray, R: np.ndarray, half: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Slab test of rays against an oriented box: entry distance, face, hit mask, local origin/dirs."""
    axis_aligned = np.array_equal(R, np.eye(3))
    o_l = origin - center if axis_aligned else R.T @ (origin - center)
    d_l = dirs if axis_aligned else rotate(R.T, dirs)
    for a in range(3):
        inv = safe_inverse(d_l[a])
        t1, t2 = (-half[a] - o_l[a]) * inv, (half[a] - o_l[a]) * inv
        near, far = np.minimum(t1, t2), np.maximum(t1, t2)
        side = 2 * a + (d_l[a] < 0)
        if a == 0:
            t_in, t_out, face = near, far, side
        else:
            enter = near > t_in
            t_in, face = np.where(enter, near, t_in), np.where(enter, side, face)
            t_out = np.minimum(t_out, far)
    return t_in, face, (t_out >= t_in) & (t_in > 1e-9), o_l, d_l


def cast_rays(prims: Primitives, K: np.ndarray, pose: np.ndarray, u: np.ndarray, v: np.ndarray) -> Hits:
    """Nearest analytic hit of the camera rays through pixel positions (u, v) with room and boxes."""
    origin = pose[:3, 3]
    dirs = pixel_rays(K, pose, u, v)
    depth, face = cast_room(origin, dirs)
    local = (origin - prims.centers[0])[:, None] + depth * dirs  # the room frame is axis-aligned
    prim = np.zeros(len(u), dtype=np.int64)
    bounds = np.array([u.min(), u.max(), v.min(), v.max()]) if len(u) else np.zeros(4)
    for k in range(1, len(prims.centers)):
        idx = box_candidates(prims, k, K, pose, u, v, bounds)
        if idx is not None and idx.size == 0:
            continue
        sub = dirs if idx is None else np.take(dirs, idx, axis=1)
        t_in, f, hit, o_l, d_l = intersect_box(origin, sub, prims.centers[k], prims.rotations[k], prims.half[k])
        if idx is None:  # whole image (the table): blend, no gather/scatter
            hit &= t_in < depth
            depth, face, prim = np.where(hit, t_in, depth), np.where(hit, f, face), np.where(hit, k, prim)
            local = np.where(hit, o_l[:, None] + t_in * d_l, local)
            continue
        hit &= t_in < depth[idx]
        j = np.flatnonzero(hit)
        sel = idx[j]
        depth[sel], face[sel], prim[sel] = t_in[j], f[j], k
        local[:, sel] = o_l[:, None] + t_in[j] * d_l[:, j]
    return Hits(depth, prim, face, local, origin[:, None] + depth * dirs)


# --- exact motion ground truth -------------------------------------------------------------


def move_hits(hits: Hits, prims: Primitives, prims_next: Primitives) -> np.ndarray:
    """World positions X' (3 x M) at t+1 of the hit points, each carried rigidly by its primitive."""
    moved = hits.world.copy()  # static primitives: X' = X
    for k in np.unique(hits.prim):
        if np.array_equal(prims.centers[k], prims_next.centers[k]) and np.array_equal(
            prims.rotations[k], prims_next.rotations[k]
        ):
            continue
        sel = hits.prim == k
        moved[:, sel] = rotate(prims_next.rotations[k], hits.local[:, sel]) + prims_next.centers[k][:, None]
    return moved


def project(K: np.ndarray, pose: np.ndarray, world: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera-frame coordinates (3 x M) and pixel positions u, v of world points (3 x M)."""
    cam = rotate(pose[:3, :3].T, world - pose[:3, 3][:, None])
    z = np.where(cam[2] > 1e-9, cam[2], np.nan)  # behind the camera: no pixel
    return cam, K[0, 0] * cam[0] / z + K[0, 2], K[1, 1] * cam[1] / z + K[1, 2]


def visible_at(
    prims_next: Primitives,
    K: np.ndarray,
    pose_next: np.ndarray,
    u: np.ndarray,
    v: np.ndarray,
    z: np.ndarray,
    prim: np.ndarray,
    width: int,
    height: int,
) -> np.ndarray:
    """True where X' (depth z, pixel u, v) is inside image t+1 and is the surface seen there."""
    ok = (u >= 0) & (u <= width - 1) & (v >= 0) & (v <= height - 1)  # NaN compares False
    idx = np.flatnonzero(ok)
    seen = cast_rays(prims_next, K, pose_next, u[idx], v[idx])
    ok[idx] = (seen.prim == prim[idx]) & (np.abs(seen.depth - z[idx]) <= OCCLUSION_TOL)
    return ok


def moving_bodies(scene: TabletopScene, index: int, num_frames: int) -> np.ndarray:
    """Per primitive: does it move between neighbouring frames of [index-1, index+1] in the episode?"""
    now = scene_primitives(scene, index / scene.fps)
    moving = np.zeros(len(now.centers), dtype=bool)
    for other in (index - 1, index + 1):
        if 0 <= other < max(num_frames, 2):
            p = scene_primitives(scene, other / scene.fps)
            moving |= np.abs(p.centers - now.centers).max(axis=1) > 1e-12
            moving |= np.abs(p.rotations - now.rotations).max(axis=(1, 2)) > 1e-12
    return moving
