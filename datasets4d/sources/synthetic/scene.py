"""The tabletop scene: what is sampled from a seed, and how its bodies and camera move.

A textured table in a room, 2-4 rigid boxes and a two-finger gripper that pushes one box
(approach, descend, push, lift, then a slow hover); some other boxes drift on small circles;
the camera orbits the table. Everything is a closed-form function of the seed and time.

World frame: z up, table top at z = 0. Camera frame: OpenCV (x right, y down, z forward).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from datasets4d.sources.synthetic.textures import make_texture, make_wood_texture
from datasets4d.util.geometry import rigid

# --- scene constants (metres) -------------------------------------------------
TABLE_HALF = np.array([0.8, 0.6, 0.375])  # table box half extents
TABLE_CENTER = np.array([0.0, 0.0, -0.375])  # table top at z = 0
ROOM_LO = np.array([-2.5, -2.5, -0.75])  # room (floor at the table's feet)
ROOM_HI = np.array([2.5, 2.5, 2.0])
FINGER_HALF = np.array([0.01, 0.007, 0.04])  # gripper finger box half extents
PALM_HALF = np.array([0.01, 0.05, 0.012])
STEM_HALF = np.array([0.01, 0.016, 0.2])
WORKSPACE = 0.35  # objects and gripper stay this close to the table centre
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


# --- small geometry helpers ----------------------------------------------------------


def smoothstep(x: np.ndarray | float) -> np.ndarray | float:
    """C1 ease in/out on [0, 1] (zero velocity at both ends: piecewise-smooth motion)."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def rot_z(yaw: float) -> np.ndarray:
    """Rotation about world z by yaw radians."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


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
