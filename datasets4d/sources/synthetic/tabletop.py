"""Synthetic tabletop manipulation episodes with exact 4D ground truth.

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

# --- scene constants (metres) -------------------------------------------------
TABLE_HALF = np.array([0.8, 0.6, 0.375])  # table box half extents
TABLE_CENTER = np.array([0.0, 0.0, -0.375])  # table top at z = 0
ROOM_LO = np.array([-2.5, -2.5, -0.75])  # room (floor at the table's feet)
ROOM_HI = np.array([2.5, 2.5, 2.0])
FINGER_HALF = np.array([0.01, 0.007, 0.04])  # gripper finger box half extents
PALM_HALF = np.array([0.01, 0.05, 0.012])
STEM_HALF = np.array([0.01, 0.016, 0.2])
WORKSPACE = 0.35  # objects and gripper stay this close to the table centre
TEX_SIZE = 512  # texels per texture side (power of 2)
OCCLUSION_TOL = 1e-6  # metres, |ray-cast depth - z of X'|
COLOURS = {
    "red": (0.80, 0.12, 0.10),
    "green": (0.15, 0.62, 0.20),
    "blue": (0.12, 0.25, 0.80),
    "yellow": (0.88, 0.78, 0.12),
    "orange": (0.92, 0.45, 0.08),
    "purple": (0.52, 0.18, 0.65),
}

# Gripper script: key times (s) of approach, descend, push, lift.
KEY_TIMES = np.array([0.0, 1.0, 1.5, 2.7, 3.2])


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
class TabletopScene:
    """Everything sampled from the seed: bodies, motion scripts, camera, textures."""

    seed: int
    fps: float
    names: list[str]  # object names, e.g. "red cube" (object id = index + 1)
    object_half: np.ndarray  # (N, 3) box half extents
    object_pos0: np.ndarray  # (N, 2) initial xy
    object_yaw0: np.ndarray  # (N,)
    drift: np.ndarray  # (N, 4) circular drift: radius, rate, phase, yaw rate
    pushed: int  # index of the pushed object
    reference: int  # index of the reference object of the task
    push_dir: np.ndarray  # (2,) unit xy push direction
    push_gap: float  # gripper travel before contact
    push_dist: float  # total gripper push travel
    gripper_keys: np.ndarray  # (5, 5) state at KEY_TIMES
    hover: np.ndarray  # (2, 4) amplitude and rate of the post-script hover (x, y, z, yaw)
    camera: np.ndarray  # (10,) orbit parameters, see camera_pose
    textures: np.ndarray  # (T, S, S, 3) float32 periodic RGB textures
    prim_texture: np.ndarray  # (P,) texture index per primitive
    prim_object_id: np.ndarray  # (P,) uint8 object id per primitive
    prim_texel: np.ndarray  # (P,) texel size in metres
    face_offset: np.ndarray  # (P, 6, 2) texture offset per face (metres)
    face_shade: np.ndarray  # (P, 6) baked Lambertian factor per face
    task: str

    @property
    def num_objects(self) -> int:
        """Number of movable objects N (ids 1..N)."""
        return len(self.names)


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


# --- small geometry helpers ----------------------------------------------------------


def smoothstep(x: np.ndarray | float) -> np.ndarray | float:
    """C1 ease in/out on [0, 1] (zero velocity at both ends: piecewise-smooth motion)."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def rot_z(yaw: float) -> np.ndarray:
    """Rotation about world z by yaw radians."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rigid(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """4x4 homogeneous transform from R and t."""
    T = np.eye(4)
    T[:3, :3] = rotation
    T[:3, 3] = translation
    return T


def mul3(points: np.ndarray, M: np.ndarray) -> np.ndarray:
    """Points (..., 3) @ M (3x3) elementwise: no BLAS threads, bit-identical everywhere."""
    return points[..., 0:1] * M[0] + points[..., 1:2] * M[1] + points[..., 2:3] * M[2]


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Camera-to-world pose (OpenCV axes) at eye looking at target with world z up."""
    forward = target - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    return rigid(np.stack([right, down, forward], axis=1), eye)


def intrinsics(width: int, height: int) -> np.ndarray:
    """Pinhole K with a ~60 degree horizontal field of view, principal point at the centre."""
    f = 0.85 * width
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def footprint_support(half: np.ndarray, yaw: float, direction: np.ndarray) -> float:
    """Extent of a yawed box footprint along a unit xy direction (for contact distance)."""
    a = np.array([np.cos(yaw), np.sin(yaw)])
    b = np.array([-np.sin(yaw), np.cos(yaw)])
    return float(abs(direction @ a) * half[0] + abs(direction @ b) * half[1])


def segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Distance from point p to segment ab (2D)."""
    ab = b - a
    s = np.clip((p - a) @ ab / max(ab @ ab, 1e-12), 0.0, 1.0)
    return float(np.linalg.norm(p - (a + s * ab)))


# --- textures ------------------------------------------------------------------------


def band_noise(
    rng: np.random.Generator, channels: int, min_wl: float, max_wl: float, stretch: float = 1.0
) -> np.ndarray:
    """Periodic band-limited 1/f noise (TEX_SIZE^2 x channels, unit std); wavelengths in texels.

    stretch > 1 elongates the features along x (wood grain).
    """
    n = TEX_SIZE
    white = rng.standard_normal((channels, n, n))
    fy = np.fft.fftfreq(n)[:, None]
    fx = np.fft.rfftfreq(n)[None, :] * stretch
    f = np.sqrt(fx * fx + fy * fy)
    f[0, 0] = 1.0
    gain = np.exp(-((f * min_wl) ** 4)) * (1.0 - np.exp(-((f * max_wl) ** 2))) / f  # sharp high cut
    gain[0, 0] = 0.0
    noise = np.fft.irfft2(np.fft.rfft2(white) * gain, s=(n, n))
    noise /= noise.std(axis=(1, 2), keepdims=True)
    return np.moveaxis(noise, 0, -1)


def make_texture(
    rng: np.random.Generator,
    base: tuple[float, float, float],
    contrast: float,
    texel: float,
    min_wl: float,
    max_wl: float,
) -> np.ndarray:
    """RGB texture: base colour modulated by luminance noise plus faint chroma noise (wavelengths in m)."""
    lum = band_noise(rng, 1, min_wl / texel, max_wl / texel)
    chroma = band_noise(rng, 3, 2 * min_wl / texel, max_wl / texel)
    tex = np.asarray(base) * (1.0 + contrast * lum) + 0.02 * chroma
    return np.clip(tex, 0.0, 1.0).astype(np.float32)


def make_wood_texture(
    rng: np.random.Generator,
    base: tuple[float, float, float],
    texel: float,
    min_wl: float,
    groove: float,
    plank: int = 64,
) -> np.ndarray:
    """Table texture: planks along x with soft grooves, wood grain and isotropic noise."""
    grain = band_noise(rng, 1, min_wl / texel, 0.6 / texel, stretch=4.0)
    fine = band_noise(rng, 1, min_wl / texel, 0.12 / texel)
    y = np.arange(TEX_SIZE)[:, None, None] * texel
    period = plank * texel
    to_groove = np.abs((y + period / 2) % period - period / 2)  # metres to the nearest plank edge
    lum = (1.0 + 0.22 * grain + 0.12 * fine) * (1.0 - 0.25 * np.exp(-((to_groove / groove) ** 2)))
    tex = np.asarray(base) * lum + 0.015 * band_noise(rng, 3, 2 * min_wl / texel, 0.6 / texel)
    return np.clip(tex, 0.0, 1.0).astype(np.float32)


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


# --- scene sampling ------------------------------------------------------------------


def sample_objects(rng: np.random.Generator, n: int) -> tuple[list[str], np.ndarray, list[str]]:
    """Sizes, unique colour names and shape names of n boxes."""
    colours = [str(c) for c in rng.permutation(list(COLOURS))[:n]]
    half = np.column_stack(
        [rng.uniform(0.025, 0.045, n), rng.uniform(0.025, 0.045, n), rng.uniform(0.02, 0.045, n)]
    )  # below the palm while pushing
    cube = rng.random(n) < 0.5
    half[cube] = half[cube, :1]  # some exact cubes
    shapes = []
    for h in half:
        ratio = h.max() / h.min()
        shapes.append("cube" if ratio < 1.2 else "flat block" if h[2] < 0.7 * h[:2].min() else "block")
    return colours, half, shapes


def sample_layout(rng: np.random.Generator, half: np.ndarray) -> dict:
    """Place pushed/reference objects, the push, and clear room for the rest (rejection sampling)."""
    n = len(half)
    radius = np.linalg.norm(half[:, :2], axis=1)
    for _ in range(1000):
        yaw0 = rng.uniform(-np.pi, np.pi, n)
        pos0 = np.zeros((n, 2))
        pos0[0] = rng.uniform(-0.1, 0.1, 2)
        angle = rng.uniform(-np.pi, np.pi)
        d0 = np.array([np.cos(angle), np.sin(angle)])
        pos0[1] = pos0[0] + d0 * rng.uniform(0.22, 0.3)
        towards = bool(rng.random() < 0.5)
        direction = d0 if towards else -d0
        clear = np.linalg.norm(pos0[1] - pos0[0]) - radius[0] - radius[1] - 0.04
        displacement = clear if towards else rng.uniform(0.08, 0.14)
        gap = rng.uniform(0.01, 0.03)
        contact = footprint_support(half[0], yaw0[0], direction) + FINGER_HALF[0]
        prepush = pos0[0] - direction * (contact + gap)
        end = pos0[0] + direction * displacement
        drift = np.zeros((n, 4))
        points = np.array([pos0[0], pos0[1], prepush, end])
        if displacement < 0.04 or np.any(np.linalg.norm(points, axis=1) > WORKSPACE):
            continue
        ok = True
        for i in range(2, n):
            if rng.random() < 0.6:  # drifting object; the rest stay still
                drift[i] = [
                    rng.uniform(0.015, 0.035),
                    rng.choice([-1, 1]) * rng.uniform(0.8, 1.6),
                    rng.uniform(-np.pi, np.pi),
                    rng.uniform(-0.6, 0.6),
                ]
            r, a = WORKSPACE * np.sqrt(rng.random()), rng.uniform(-np.pi, np.pi)  # uniform in the disc
            pos0[i] = r * np.array([np.cos(a), np.sin(a)])
            reach = radius[i] + 2 * drift[i, 0] + 0.03
            ok &= segment_distance(pos0[i], prepush, end) > reach + max(radius[0], PALM_HALF[1] + 0.01)
            ok &= np.linalg.norm(pos0[i] - pos0[1]) > reach + radius[1]
            ok &= all(np.linalg.norm(pos0[i] - pos0[j]) > reach + radius[j] + 2 * drift[j, 0] for j in range(2, i))
        if ok:
            return dict(
                pos0=pos0,
                yaw0=yaw0,
                drift=drift,
                towards=towards,
                direction=direction,
                gap=gap,
                push_dist=displacement + gap,
                prepush=prepush,
            )
    raise RuntimeError("could not place the objects")


def sample_gripper_script(rng: np.random.Generator, layout: dict) -> tuple[np.ndarray, np.ndarray]:
    """Key states (x, y, z, yaw, opening) of approach, descend, push and lift, plus hover motion."""
    d, prepush = layout["direction"], layout["prepush"]
    yaw = float(np.arctan2(d[1], d[0]))
    home = np.array([*rng.uniform([-0.2, -0.2], [0.2, 0.0]), 0.30, yaw + rng.uniform(-1, 1), 0.07])
    z_push = 0.012
    end = prepush + d * layout["push_dist"]
    keys = np.array(
        [
            home,
            [prepush[0], prepush[1], 0.20, yaw, 0.07],
            [prepush[0], prepush[1], z_push, yaw, 0.02],
            [end[0], end[1], z_push, yaw, 0.02],
            [end[0] - 0.03 * d[0], end[1] - 0.03 * d[1], 0.22, yaw, 0.07],
        ]
    )
    hover = np.array([[0.03, 0.03, 0.03, 0.3], rng.uniform(0.6, 1.2, 4)])
    return keys, hover


def sample_camera(rng: np.random.Generator) -> np.ndarray:
    """Orbit parameters: azimuth0, rate, radius, height, bob amp/rate/phase, sway amp/rate/phase."""
    return np.array(
        [
            rng.uniform(-np.pi / 2 - 0.6, -np.pi / 2 + 0.6),
            rng.choice([-1, 1]) * rng.uniform(0.15, 0.3),
            rng.uniform(0.5, 0.6),
            rng.uniform(0.55, 0.65),  # never inside the workspace
            rng.uniform(0.01, 0.03),
            rng.uniform(0.5, 1.0),
            rng.uniform(-np.pi, np.pi),
            rng.uniform(0.005, 0.02),
            rng.uniform(0.5, 1.0),
            rng.uniform(-np.pi, np.pi),
        ]
    )


def sample_scene(seed: int, fps: float = 10.0, width: int = 320) -> TabletopScene:
    """Sample a full scene deterministically from the seed (texture detail adapted to width).

    The textures are band-limited to wavelengths of at least ~8 pixels at the typical viewing
    distance, so bilinear resampling of the rendered images (warping by the flow) is accurate;
    the random draws do not depend on width, only the smoothing does.
    """
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 5))
    colours, half, shapes = sample_objects(rng, n)
    layout = sample_layout(rng, half)
    keys, hover = sample_gripper_script(rng, layout)
    camera = sample_camera(rng)
    names = [f"{c} {s}" for c, s in zip(colours, shapes)]
    verb = "towards" if layout["towards"] else "away from"
    task = f"push the {names[0]} {verb} the {names[1]}"

    # Textures (room, table, objects, gripper) with their texel sizes in metres.
    pixel = 1.0 / intrinsics(width, 1)[0, 0]  # pixel footprint 1 m away (far side of the table)
    detail = 8.0 * pixel  # shortest texture wavelength
    prim_texel = np.array([0.008, 0.003, *[0.001] * n, *[0.0015] * 4])
    textures = [
        make_texture(rng, (0.70, 0.70, 0.72), 0.12, 0.008, max(0.05, 4 * detail), 1.6),
        make_wood_texture(rng, (0.62, 0.44, 0.27), 0.003, max(0.02, detail), groove=max(0.004, detail / 6)),
    ]
    textures += [make_texture(rng, COLOURS[c], 0.3, 0.001, max(0.01, detail), 0.12) for c in colours]
    textures.append(make_texture(rng, (0.35, 0.36, 0.40), 0.3, 0.0015, max(0.01, detail), 0.15))
    num_prims = 2 + n + 4
    prim_texture = np.array([0, 1, *range(2, 2 + n), *[2 + n] * 4])
    prim_object_id = np.array([0, 0, *range(1, n + 1), *[n + 1] * 4], dtype=np.uint8)
    face_offset = rng.uniform(0.0, 1.0, (num_prims, 6, 2))
    # Baked Lambertian per face (-x, +x, -y, +y, -z, +z): light from above, slightly +x -y.
    light = np.array([0.3, -0.4, 0.87])
    normals = np.array([[-1, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0], [0, 0, -1], [0, 0, 1]], float)
    face_shade = np.tile(0.35 + 0.65 * np.clip(normals @ light, 0.0, None), (num_prims, 1))
    face_shade[0] = [0.75, 0.75, 0.8, 0.8, 0.6, 0.9]  # room walls and floor, seen from inside
    return TabletopScene(
        seed=seed,
        fps=fps,
        names=names,
        object_half=half,
        object_pos0=layout["pos0"],
        object_yaw0=layout["yaw0"],
        drift=layout["drift"],
        pushed=0,
        reference=1,
        push_dir=layout["direction"],
        push_gap=layout["gap"],
        push_dist=layout["push_dist"],
        gripper_keys=keys,
        hover=hover,
        camera=camera,
        textures=np.stack(textures),
        prim_texture=prim_texture,
        prim_object_id=prim_object_id,
        prim_texel=prim_texel,
        face_offset=face_offset,
        face_shade=face_shade.astype(np.float32),
        task=task,
    )


# --- trajectories ----------------------------------------------------------------------


def gripper_state(scene: TabletopScene, t: float) -> np.ndarray:
    """Gripper state (x, y, z, yaw, opening) at time t seconds, float64."""
    keys = scene.gripper_keys
    if t >= KEY_TIMES[-1]:
        amp, rate = scene.hover
        tau = t - KEY_TIMES[-1]
        state = keys[-1].copy()
        state[:4] += amp * (1.0 - np.cos(rate * tau))  # starts at rest, keeps moving
        return state
    i = int(np.searchsorted(KEY_TIMES, t, side="right")) - 1
    s = smoothstep((t - KEY_TIMES[i]) / (KEY_TIMES[i + 1] - KEY_TIMES[i]))
    return keys[i] + (keys[i + 1] - keys[i]) * s


def object_pose(scene: TabletopScene, i: int, t: float) -> tuple[np.ndarray, float]:
    """Object i's (xyz centre, yaw) at time t: pushed by the gripper, drifting, or still."""
    pos = scene.object_pos0[i].copy()
    yaw = float(scene.object_yaw0[i])
    if i == scene.pushed:
        s = smoothstep((t - KEY_TIMES[2]) / (KEY_TIMES[3] - KEY_TIMES[2]))
        pos = pos + scene.push_dir * max(0.0, scene.push_dist * s - scene.push_gap)
    radius, rate, phase, yaw_rate = scene.drift[i]
    if radius:
        pos = pos + radius * np.array(
            [np.cos(rate * t + phase) - np.cos(phase), np.sin(rate * t + phase) - np.sin(phase)]
        )
        yaw += yaw_rate * t
    return np.array([pos[0], pos[1], scene.object_half[i, 2]]), yaw


def gripper_parts(state: np.ndarray) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(centre, rotation, half extents) of stem, palm and two fingers for a gripper state."""
    R = rot_z(state[3])
    y_finger = state[4] / 2.0 + FINGER_HALF[1]
    palm_z = 2 * FINGER_HALF[2] + PALM_HALF[2]
    local = [
        (np.array([0.0, 0.0, palm_z + PALM_HALF[2] + STEM_HALF[2]]), STEM_HALF),
        (np.array([0.0, 0.0, palm_z]), PALM_HALF),
        (np.array([0.0, y_finger, FINGER_HALF[2]]), FINGER_HALF),
        (np.array([0.0, -y_finger, FINGER_HALF[2]]), FINGER_HALF),
    ]
    return [(state[:3] + R @ c, R, h) for c, h in local]


def scene_primitives(scene: TabletopScene, t: float) -> Primitives:
    """Boxes at time t: room, table, objects 1..N, gripper stem/palm/fingers."""
    boxes = [((ROOM_LO + ROOM_HI) / 2, np.eye(3), (ROOM_HI - ROOM_LO) / 2), (TABLE_CENTER, np.eye(3), TABLE_HALF)]
    for i in range(scene.num_objects):
        centre, yaw = object_pose(scene, i, t)
        boxes.append((centre, rot_z(yaw), scene.object_half[i]))
    boxes += gripper_parts(gripper_state(scene, t))
    return Primitives(np.array([b[0] for b in boxes]), np.array([b[1] for b in boxes]), np.array([b[2] for b in boxes]))


def body_poses(scene: TabletopScene, t: float) -> np.ndarray:
    """(N+1, 4, 4) body-to-world poses: objects 1..N then the gripper (at its state)."""
    poses = [rigid(rot_z(yaw), c) for c, yaw in (object_pose(scene, i, t) for i in range(scene.num_objects))]
    g = gripper_state(scene, t)
    poses.append(rigid(rot_z(g[3]), g[:3]))
    return np.array(poses)


def camera_pose(scene: TabletopScene, t: float) -> np.ndarray:
    """Camera-to-world pose at time t: a smooth orbit around the table, looking at its centre."""
    az0, rate, radius, height, bob, bob_rate, bob_phase, sway, sway_rate, sway_phase = scene.camera
    az = az0 + rate * t
    h = height + bob * np.sin(bob_rate * t + bob_phase)
    eye = np.array([radius * np.cos(az), radius * np.sin(az), h])
    target = np.array([sway * np.sin(sway_rate * t + sway_phase), sway * np.cos(sway_rate * t + sway_phase), 0.03])
    return look_at(eye, target)


# --- ray casting (arrays of rays are stored as (3, M): one contiguous row per axis) --------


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


# --- preview -------------------------------------------------------------------------------


def flow_to_colour(flow: np.ndarray, max_mag: float | None = None) -> np.ndarray:
    """HSV colour coding of a flow field (hue = direction, value = magnitude; NaN is black)."""
    import cv2

    valid = np.isfinite(flow).all(-1)
    f = np.where(valid[..., None], flow, 0.0)
    mag = np.hypot(f[..., 0], f[..., 1])
    max_mag = max_mag or max(float(np.percentile(mag[valid], 99)) if valid.any() else 0.0, 1e-6)
    hsv = np.zeros(flow.shape[:2] + (3,), np.uint8)
    hsv[..., 0] = ((np.arctan2(f[..., 1], f[..., 0]) + np.pi) / (2 * np.pi) * 179).astype(np.uint8)
    hsv[..., 1] = 255
    hsv[..., 2] = np.where(valid, np.clip(mag / max_mag, 0, 1) * 255, 0).astype(np.uint8)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)


def save_preview(frame: TabletopFrame, path: str) -> None:
    """Write an rgb | depth | flow | object-id montage PNG of one frame."""
    import cv2

    d = frame.depth
    d8 = (255 * (d.max() - d) / max(float(d.max() - d.min()), 1e-6)).astype(np.uint8)
    depth_rgb = cv2.cvtColor(cv2.applyColorMap(d8, cv2.COLORMAP_TURBO), cv2.COLOR_BGR2RGB)
    ids = (frame.object_id.astype(np.int32) * 47 % 256).astype(np.uint8)
    id_rgb = cv2.cvtColor(cv2.applyColorMap(ids, cv2.COLORMAP_JET), cv2.COLOR_BGR2RGB)
    id_rgb[frame.dynamic] = id_rgb[frame.dynamic] // 2 + 127
    montage = np.concatenate([frame.rgb, depth_rgb, flow_to_colour(frame.flow), id_rgb], axis=1)
    cv2.imwrite(path, cv2.cvtColor(montage, cv2.COLOR_RGB2BGR))


if __name__ == "__main__":  # python -m datasets4d.sources.tabletop [seed] [out.png]
    import sys

    episode = render_episode(int(sys.argv[1]) if len(sys.argv) > 1 else 0, num_frames=20)
    print(episode.task)
    for fr in episode.frames:
        if fr.index == 18:
            save_preview(fr, sys.argv[2] if len(sys.argv) > 2 else "/tmp/tabletop_preview.png")
