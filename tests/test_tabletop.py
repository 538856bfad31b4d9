"""Exactness tests of the synthetic tabletop renderer (datasets4d.sources.synthetic: scene, raycast, render)."""

from __future__ import annotations

import types

import cv2
import numpy as np
import pytest

from datasets4d.sources.synthetic.raycast import cast_rays, scene_primitives
from datasets4d.sources.synthetic.render import (
    TabletopEpisode,
    TabletopFrame,
    ego_compensated_sceneflow,
    render_episode,
    sample_texture,
)
from datasets4d.sources.synthetic.scene import TABLE_CENTER, TABLE_HALF, TabletopScene, sample_scene

W, H, N = 160, 120, 6


def find_seed_with_drift() -> int:
    """Smallest seed whose scene has an object that moves from the first frame on."""
    for seed in range(100):
        if (sample_scene(seed).drift[:, 0] > 0).any():
            return seed
    raise AssertionError("no scene with a drifting object")


@pytest.fixture(scope="module")
def episode() -> tuple[TabletopEpisode, list[TabletopFrame]]:
    """One small episode (rendered once for the module) with a moving and a still object."""
    ep = render_episode(find_seed_with_drift(), num_frames=N, width=W, height=H)
    return ep, list(ep.frames)


def pixel_grid(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Float64 column and row coordinate images."""
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    return u, v


def backproject(depth: np.ndarray, K: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Camera-frame points D(p) K^-1 [p, 1] (... x 3)."""
    d = depth.astype(np.float64)
    return np.stack([(u - K[0, 2]) / K[0, 0] * d, (v - K[1, 2]) / K[1, 1] * d, d], axis=-1)


def bilinear(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Float64 bilinear sample of img (HxW[xC]) at in-range positions."""
    h, w = img.shape[:2]
    u0 = np.clip(np.floor(u).astype(int), 0, w - 2)
    v0 = np.clip(np.floor(v).astype(int), 0, h - 2)
    a, b = u - u0, v - v0
    if img.ndim == 3:
        a, b = a[..., None], b[..., None]
    img = img.astype(np.float64)
    return (1 - b) * ((1 - a) * img[v0, u0] + a * img[v0, u0 + 1]) + b * (
        (1 - a) * img[v0 + 1, u0] + a * img[v0 + 1, u0 + 1]
    )


def surface_ids(scene: TabletopScene, frame: TabletopFrame) -> np.ndarray:
    """Per pixel: which face of which box is seen (object ids split further at box edges)."""
    u, v = pixel_grid(*frame.depth.shape)
    hits = cast_rays(scene_primitives(scene, frame.timestamp), frame.intrinsics, frame.pose, u.ravel(), v.ravel())
    return (hits.prim * 6 + hits.face).astype(np.uint8).reshape(frame.depth.shape)


def single_object_neighbourhood(ids: np.ndarray) -> np.ndarray:
    """True where the 3x3 neighbourhood holds a single id (away from object or face edges)."""
    lo = cv2.erode(ids, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_REPLICATE)
    hi = cv2.dilate(ids, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_REPLICATE)
    return lo == hi


def same_id_at_target(
    ids_t: np.ndarray, ids_t1: np.ndarray, u1: np.ndarray, v1: np.ndarray, valid: np.ndarray
) -> np.ndarray:
    """True where all four bilinear neighbours of the flow target at t+1 have the source's id."""
    h, w = ids_t.shape
    u0 = np.clip(np.floor(np.nan_to_num(u1)).astype(int), 0, w - 2)
    v0 = np.clip(np.floor(np.nan_to_num(v1)).astype(int), 0, h - 2)
    ok = valid.copy()
    for dv in (0, 1):
        for du in (0, 1):
            ok &= ids_t1[v0 + dv, u0 + du] == ids_t
    return ok


def test_episode_api(episode):
    ep, frames = episode
    assert isinstance(render_episode(1, num_frames=2, width=32, height=24).frames, types.GeneratorType)
    assert ep.num_frames == N == len(frames) and (ep.width, ep.height) == (W, H)
    assert ep.task.startswith("push the ") and ep.scene.names[0] in ep.task and ep.scene.names[1] in ep.task
    n_obj = ep.scene.num_objects
    assert 2 <= n_obj <= 4
    for i, f in enumerate(frames):
        assert f.index == i and f.timestamp == pytest.approx(i / ep.fps)
        assert f.rgb.shape == (H, W, 3) and f.rgb.dtype == np.uint8
        assert f.depth.shape == (H, W) and f.depth.dtype == np.float32
        assert np.isfinite(f.depth).all() and (f.depth > 0).all()
        assert f.flow.shape == (H, W, 2) and f.flow.dtype == np.float32
        assert f.sceneflow.shape == (H, W, 3) and f.sceneflow.dtype == np.float32
        assert np.array_equal(np.isnan(f.flow).any(-1), np.isnan(f.sceneflow).any(-1))
        assert f.object_id.dtype == np.uint8 and f.object_id.max() <= n_obj + 1
        assert f.dynamic.dtype == bool
        assert f.intrinsics.shape == (3, 3) and f.pose.shape == (4, 4)
        R = f.pose[:3, :3]
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-12) and np.linalg.det(R) == pytest.approx(1.0)
        assert f.state.shape == (5,) and f.action.shape == (5,)
        assert f.state.dtype == np.float32 and f.action.dtype == np.float32
        assert f.object_poses.shape == (n_obj + 1, 4, 4)
    assert all(np.isfinite(f.flow).mean() > 0.8 for f in frames[:-1])
    assert np.isnan(frames[-1].flow).all() and np.isnan(frames[-1].sceneflow).all()
    assert (frames[0].object_id == n_obj + 1).any(), "the gripper should be in view"


def test_determinism():
    a = list(render_episode(7, num_frames=3, width=64, height=48).frames)
    b = list(render_episode(7, num_frames=3, width=64, height=48).frames)
    c = list(render_episode(8, num_frames=3, width=64, height=48).frames)
    for fa, fb in zip(a, b):
        for name in (
            "rgb",
            "depth",
            "flow",
            "sceneflow",
            "object_id",
            "dynamic",
            "intrinsics",
            "pose",
            "state",
            "action",
            "object_poses",
        ):
            x, y = getattr(fa, name), getattr(fb, name)
            assert x.dtype == y.dtype and np.array_equal(x, y, equal_nan=x.dtype.kind == "f"), name
    assert not np.array_equal(a[0].rgb, c[0].rgb)
    assert not np.array_equal(a[0].pose, c[0].pose)


def test_flow_warp_photometric(episode):
    """Sampling frame t+1 at p + flow reproduces frame t (brightness constancy holds exactly).

    Compared away from object and box-face edges, where bilinear resampling mixes surfaces;
    what remains is resampling error of the texture plus uint8 quantisation.
    """
    ep, frames = episode
    u, v = pixel_grid(H, W)
    errors = []
    for f0, f1 in zip(frames[:-1], frames[1:]):
        valid = np.isfinite(f0.flow).all(-1)
        u1, v1 = u + f0.flow[..., 0], v + f0.flow[..., 1]
        s0, s1 = surface_ids(ep.scene, f0), surface_ids(ep.scene, f1)
        mask = valid & single_object_neighbourhood(s0) & same_id_at_target(s0, s1, u1, v1, valid)
        warped = cv2.remap(
            f1.rgb.astype(np.float32),
            np.nan_to_num(u1).astype(np.float32),
            np.nan_to_num(v1).astype(np.float32),
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REPLICATE,
        )
        errors.append(np.abs(warped - f0.rgb.astype(np.float32))[mask])
        # Same objects on both ends of valid flow: nearest pixel at t+1 carries the source id.
        nu = np.clip(np.rint(np.nan_to_num(u1)).astype(int), 0, W - 1)
        nv = np.clip(np.rint(np.nan_to_num(v1)).astype(int), 0, H - 1)
        inner = valid & single_object_neighbourhood(f0.object_id)
        assert (f1.object_id[nv, nu][inner] == f0.object_id[inner]).mean() > 0.99
    err = np.concatenate(errors)
    print(
        f"photometric warp error: mean {err.mean():.3f}, median {np.median(err):.3f}, "
        f"p95 {np.percentile(err, 95):.3f} grey levels over {err.size // 3} pixels"
    )
    assert err.size > 0.5 * (N - 1) * H * W * 3
    assert err.mean() < 1.0


def test_flow_is_exact_on_the_analytic_texture(episode):
    """The baked colour at the exact t+1 surface point hit at p + flow equals the colour at p."""
    ep, frames = episode
    u, v = pixel_grid(H, W)
    for f0, f1 in zip(frames[:-1], frames[1:]):
        valid = np.isfinite(f0.flow).all(-1)
        u1, v1 = (u + f0.flow[..., 0])[valid], (v + f0.flow[..., 1])[valid]
        hits0 = cast_rays(scene_primitives(ep.scene, f0.timestamp), f0.intrinsics, f0.pose, u[valid], v[valid])
        hits1 = cast_rays(
            scene_primitives(ep.scene, f1.timestamp),
            f1.intrinsics,
            f1.pose,
            u1.astype(np.float64),
            v1.astype(np.float64),
        )
        c0, c1 = sample_texture(ep.scene, hits0), sample_texture(ep.scene, hits1)
        assert (hits0.prim == hits1.prim).mean() > 0.999  # float32 flow may cross an edge
        same = hits0.prim == hits1.prim
        assert np.abs(c0 - c1)[same].max() * 255 < 0.05  # float32 flow: ~1e-5 px off


def test_flow_moves_with_camera_on_static_surfaces(episode):
    """Table/room flow equals the flow implied by the camera motion alone."""
    _, frames = episode
    u, v = pixel_grid(H, W)
    for f0, f1 in zip(frames[:-1], frames[1:]):
        K = f0.intrinsics
        static = (f0.object_id == 0) & np.isfinite(f0.flow).all(-1)
        world = backproject(f0.depth, K, u, v) @ f0.pose[:3, :3].T + f0.pose[:3, 3]
        cam1 = (world - f1.pose[:3, 3]) @ f1.pose[:3, :3]
        u1 = K[0, 0] * cam1[..., 0] / cam1[..., 2] + K[0, 2]
        v1 = K[1, 1] * cam1[..., 1] / cam1[..., 2] + K[1, 2]
        ego = np.stack([u1 - u, v1 - v], -1)
        assert np.abs(ego - f0.flow)[static].max() < 1e-3
        assert np.abs(f0.flow[static]).max() > 0.5, "the camera should move"
        # Object motion only: zero on static surfaces, non-zero on the gripper.
        motion = ego_compensated_sceneflow(f0, f1.pose)
        assert np.abs(motion[static]).max() < 1e-4
        gripper = (f0.object_id == f0.object_poses.shape[0]) & np.isfinite(f0.flow).all(-1)
        assert np.linalg.norm(motion[gripper], axis=-1).min() > 1e-4


def test_flow_and_occlusion_from_body_poses(episode):
    """Flow = projection of the point carried by its body's pose; NaN exactly when hidden or out.

    Independent of the renderer's internals: X is moved with the per-frame ``object_poses``
    (objects; the table is static), then projected with the camera of t+1.
    """
    ep, frames = episode
    n = ep.scene.num_objects
    u, v = pixel_grid(H, W)
    occluded_inside = 0
    for f0, f1 in zip(frames[:-1], frames[1:]):
        K = f0.intrinsics
        world = backproject(f0.depth, K, u, v) @ f0.pose[:3, :3].T + f0.pose[:3, 3]
        moved = world.copy()
        for i in range(n):
            sel = f0.object_id == i + 1
            motion = f1.object_poses[i] @ np.linalg.inv(f0.object_poses[i])
            moved[sel] = world[sel] @ motion[:3, :3].T + motion[:3, 3]
        cam1 = (moved - f1.pose[:3, 3]) @ f1.pose[:3, :3]
        u1 = K[0, 0] * cam1[..., 0] / cam1[..., 2] + K[0, 2]
        v1 = K[1, 1] * cam1[..., 1] / cam1[..., 2] + K[1, 2]
        rigid = f0.object_id <= n  # the gripper's fingers move relative to its body pose
        valid = np.isfinite(f0.flow).all(-1)
        inside = (u1 >= 0) & (u1 <= W - 1) & (v1 >= 0) & (v1 <= H - 1)
        assert inside[valid].all()
        assert np.abs(np.stack([u1 - u, v1 - v], -1) - f0.flow)[valid & rigid].max() < 1e-3
        # Invalid but inside the image: a pixel around p' at t+1 sees another body or a nearer
        # surface (occlusion boundaries are thin, so check all four bilinear neighbours).
        hidden = ~valid & inside & rigid & single_object_neighbourhood(f0.object_id)
        u0, v0 = np.floor(u1[hidden]).astype(int), np.floor(v1[hidden]).astype(int)
        other = np.zeros(hidden.sum(), bool)
        for du in (0, 1):
            for dv in (0, 1):
                uu, vv = np.minimum(u0 + du, W - 1), np.minimum(v0 + dv, H - 1)
                other |= f1.object_id[vv, uu] != f0.object_id[hidden]
                other |= f1.depth[vv, uu] < cam1[hidden][:, 2] - 1e-3
        occluded_inside += hidden.sum()
        assert other.all()
    assert occluded_inside > 0, "the episode should contain occlusions"


def test_sceneflow_matches_depth_and_flow(episode):
    """Sceneflow = D_{t+1}(p') K^-1 [p', 1] - D_t(p) K^-1 [p, 1] with p' = p + flow."""
    ep, frames = episode
    u, v = pixel_grid(H, W)
    errors = []
    for f0, f1 in zip(frames[:-1], frames[1:]):
        K = f0.intrinsics
        valid = np.isfinite(f0.flow).all(-1)
        u1, v1 = u + np.nan_to_num(f0.flow[..., 0]), v + np.nan_to_num(f0.flow[..., 1])
        s0, s1 = surface_ids(ep.scene, f0), surface_ids(ep.scene, f1)
        mask = valid & single_object_neighbourhood(s0) & same_id_at_target(s0, s1, u1, v1, valid)
        p0 = backproject(f0.depth, K, u, v)
        p1 = backproject(bilinear(f1.depth, u1, v1), K, u1, v1)
        errors.append(np.linalg.norm(p1 - p0 - f0.sceneflow, axis=-1)[mask])
        # The stored scene flow is exact: X' from (P_t + sceneflow) reprojects onto p + flow.
        q = (p0 + f0.sceneflow)[valid]
        assert np.abs(K[0, 0] * q[:, 0] / q[:, 2] + K[0, 2] - u1[valid]).max() < 1e-3
        assert np.abs(K[1, 1] * q[:, 1] / q[:, 2] + K[1, 2] - v1[valid]).max() < 1e-3
    err = np.concatenate(errors)
    print(
        f"scene flow vs depth+flow: median {1e3 * np.median(err):.4f} mm, "
        f"p95 {1e3 * np.percentile(err, 95):.4f} mm, max {1e3 * err.max():.3f} mm"
    )
    assert np.median(err) < 1e-3 and np.percentile(err, 95) < 5e-3


def box_distance(points: np.ndarray, center: np.ndarray, R: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Unsigned distance of world points (M x 3) to the surface of an oriented box."""
    q = np.abs((points - center) @ R) - half
    return np.abs(np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(-1), 0))


def test_depth_lies_on_scene_surfaces(episode):
    """Back-projected depth lands on the analytic surfaces of the body each pixel is labelled with."""
    ep, frames = episode
    u, v = pixel_grid(H, W)
    for f in frames:
        world = (backproject(f.depth, f.intrinsics, u, v) @ f.pose[:3, :3].T + f.pose[:3, 3]).reshape(-1, 3)
        ids = f.object_id.ravel()
        prims = scene_primitives(ep.scene, f.timestamp)
        dist = np.full(len(ids), np.inf)
        for k, obj in enumerate(ep.scene.prim_object_id):
            sel = ids == obj
            dist[sel] = np.minimum(
                dist[sel], box_distance(world[sel], prims.centers[k], prims.rotations[k], prims.half[k])
            )
        assert dist.max() < 1e-5
        table_top = (ids == 0) & (np.abs(world[:, 0]) < 0.79) & (np.abs(world[:, 1]) < 0.59) & (world[:, 2] > -0.1)
        assert table_top.mean() > 0.3 and np.abs(world[table_top, 2] - TABLE_CENTER[2] - TABLE_HALF[2]).max() < 1e-5
        # Object poses in the frame match the analytic scene: object i rests on the table.
        for i in range(ep.scene.num_objects):
            assert f.object_poses[i, 2, 3] == pytest.approx(ep.scene.object_half[i, 2])


def test_state_action_consistency(episode):
    _, frames = episode
    for f0, f1 in zip(frames[:-1], frames[1:]):
        assert np.allclose(f1.state[:4] - f0.state[:4], f0.action[:4], atol=1e-6)
        assert f0.action[4] == f1.state[4]  # target opening is reached at t+1
        assert np.allclose(f0.object_poses[-1][:3, 3], f0.state[:3], atol=1e-6)
    assert np.array_equal(frames[-1].action, frames[-2].action)
    assert np.abs(np.array([f.action[:3] for f in frames])).max() > 1e-3, "the gripper should move"


def test_dynamic_mask(episode):
    """Gripper and moving objects are dynamic; still objects and the table are not."""
    ep, frames = episode
    n = ep.scene.num_objects
    seen_moving = seen_still = False
    for t, f in enumerate(frames):
        assert not f.dynamic[f.object_id == 0].any()
        assert f.dynamic[f.object_id == n + 1].all()
        for i in range(n):
            pix = f.object_id == i + 1
            if not pix.any():
                continue
            neighbours = [frames[s].object_poses[i] for s in (t - 1, t + 1) if 0 <= s < len(frames)]
            moved = any(not np.array_equal(p, f.object_poses[i]) for p in neighbours)
            assert (f.dynamic[pix] == moved).all(), (t, i, moved)
            seen_moving |= moved
            seen_still |= not moved
    assert seen_moving and seen_still


def test_push_moves_the_target_object():
    """Over a full episode the gripper pushes the task's object along the task's direction."""
    ep = render_episode(find_seed_with_drift(), num_frames=34, width=40, height=30)
    frames = list(ep.frames)
    scene = ep.scene
    start, end = frames[0].object_poses[scene.pushed], frames[-1].object_poses[scene.pushed]
    moved = end[:2, 3] - start[:2, 3]
    assert np.linalg.norm(moved) > 0.03
    assert moved @ scene.push_dir == pytest.approx(np.linalg.norm(moved))
    ref = [f.object_poses[scene.reference] for f in frames]
    assert all(np.array_equal(r, ref[0]) for r in ref)
