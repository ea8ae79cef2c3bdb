"""Synthetic RGBD frames with known answers, for tests, the bench and tools without the sim.

A ray-cast scene of spheres and boxes in front of a pinhole camera: a hand (palm, fingers,
thumb, forearm) of skin colour, an optional held object, optional robot-gripper spheres and a far
wall. Every pixel knows its label (0 background, 1 hand, 2 object, 3 robot: the sim's
`GroundTruth` convention), so crop, projection and labelling can be checked exactly. It is not a
stand-in for the sim's renderer (no lighting, no sensor noise beyond what you ask for).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from common import messages as m
from common.geometry import matrix_to_pose

HAND, OBJECT, ROBOT = 1, 2, 3
COLORS = {0: (120, 120, 125), HAND: (205, 150, 120), OBJECT: (40, 90, 200), ROBOT: (235, 235, 235)}


@dataclass
class Scene:
    """Primitives in the camera frame: spheres (center, radius, label) and boxes (lo, hi, label)."""

    spheres: list[tuple[np.ndarray, float, int]] = field(default_factory=list)
    boxes: list[tuple[np.ndarray, np.ndarray, int]] = field(default_factory=list)
    wall_z: float = 2.5
    keypoints: dict[str, np.ndarray] = field(default_factory=dict)
    colors: dict[int, tuple[int, int, int]] = field(default_factory=lambda: dict(COLORS))
    noise: float = 0.0  # colour noise std (uint8 levels)

    def rotated(self, R: np.ndarray, about: np.ndarray) -> "Scene":
        """The spheres and keypoints turned by R about a point (boxes stay axis-aligned)."""
        rot = lambda p: about + R @ (np.asarray(p) - about)  # noqa: E731
        return Scene([(rot(c), r, k) for c, r, k in self.spheres], list(self.boxes), self.wall_z,
                     {k: rot(v) for k, v in self.keypoints.items()}, dict(self.colors), self.noise)


def intrinsics(width: int, height: int, hfov_deg: float = 70.0) -> m.Intrinsics:
    fx = width / 2 / np.tan(np.radians(hfov_deg) / 2)
    return m.Intrinsics(width=width, height=height, fx=fx, fy=fx, cx=(width - 1) / 2, cy=(height - 1) / 2)


def hand_scene(palm=(0.05, 0.02, 0.8), with_object: bool = True, with_robot: bool = False, scale: float = 1.0) -> Scene:
    """A flat hand facing the camera, fingers up-right, forearm going down; object in front of the fingers."""
    palm = np.asarray(palm, dtype=np.float64)
    s = Scene()
    up = np.array([0.0, -1.0, 0.0])  # image up (camera y points down)
    right = np.array([1.0, 0.0, 0.0])
    s.spheres.append((palm, 0.045 * scale, HAND))
    wrist = palm - up * 0.07 * scale
    for k in range(8):  # forearm: wrist and 0.25 m back
        s.spheres.append((wrist - up * 0.03 * k * scale, 0.035 * scale, HAND))
    for f in range(4):  # fingers
        base = palm + up * 0.045 * scale + right * (f - 1.5) * 0.022 * scale
        for j in range(4):
            s.spheres.append((base + up * 0.018 * j * scale, 0.011 * scale, HAND))
    thumb = palm + right * 0.05 * scale + up * 0.01 * scale
    for j in range(3):
        s.spheres.append((thumb + (right + up) * 0.015 * j * scale, 0.012 * scale, HAND))
    tip = palm + up * (0.045 + 0.054) * scale
    s.keypoints = {"wrist": wrist, "palm": palm, "hand_tip": tip, "thumb": thumb + (right + up) * 0.03 * scale}
    if with_object:
        c = palm + up * 0.06 * scale + np.array([0.0, 0.0, -0.06]) * scale
        half = np.array([0.06, 0.03, 0.025]) * scale
        s.boxes.append((c - half, c + half, OBJECT))
    if with_robot:
        g = palm + up * 0.06 * scale + np.array([0.0, 0.0, -0.13]) * scale
        for k in range(4):
            s.spheres.append((g + np.array([0.0, 0.0, -0.025 * k]), 0.02, ROBOT))
    return s


def render(scene: Scene, intr: m.Intrinsics) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """-> (depth uint16 mm, color rgb8, labels uint8) by casting one ray per pixel."""
    u = np.arange(intr.width, dtype=np.float64)
    v = np.arange(intr.height, dtype=np.float64)
    dx = ((u - intr.cx) / intr.fx)[None, :].repeat(intr.height, 0)
    dy = ((v - intr.cy) / intr.fy)[:, None].repeat(intr.width, 1)
    a = dx * dx + dy * dy + 1.0
    z = np.full(dx.shape, scene.wall_z)
    lab = np.zeros(dx.shape, dtype=np.uint8)
    for c, r, label in scene.spheres:
        b = dx * c[0] + dy * c[1] + c[2]
        disc = b * b - a * (c @ c - r * r)
        hit = disc >= 0
        t = np.where(hit, (b - np.sqrt(np.maximum(disc, 0))) / a, np.inf)
        closer = hit & (t > 0) & (t < z)
        z[closer] = t[closer]
        lab[closer] = label
    for lo, hi, label in scene.boxes:
        d = (dx, dy, np.ones_like(dx))
        tmin = np.full(dx.shape, -np.inf)
        tmax = np.full(dx.shape, np.inf)
        for k in range(3):
            with np.errstate(divide="ignore", invalid="ignore"):
                t1 = lo[k] / d[k]
                t2 = hi[k] / d[k]
            tmin = np.maximum(tmin, np.minimum(t1, t2))
            tmax = np.minimum(tmax, np.maximum(t1, t2))
        closer = (tmax >= tmin) & (tmin > 0) & (tmin < z)
        z[closer] = tmin[closer]
        lab[closer] = label
    depth = np.round(z * 1000).astype(np.uint16)
    color = np.zeros(dx.shape + (3,), dtype=np.uint8)
    for label, rgb in scene.colors.items():
        color[lab == label] = rgb
    if scene.noise > 0:
        rng = np.random.default_rng(int(depth.sum()) % (2**32))
        color = np.clip(color + rng.normal(0, scene.noise, color.shape), 0, 255).astype(np.uint8)
    return depth, color, lab


def frame_messages(
    scene: Scene,
    width: int = 640,
    height: int = 360,
    stamp_ns: int = 1_000_000_000,
    T_base_cam: np.ndarray | None = None,
) -> tuple[m.RgbdFrame, m.BodyFrame, np.ndarray]:
    """The scene as the bus would carry it: (RgbdFrame, BodyFrame, ground-truth labels)."""
    intr = intrinsics(width, height)
    depth, color, lab = render(scene, intr)
    T = np.eye(4) if T_base_cam is None else T_base_cam
    hdr = m.Header(stamp_ns=stamp_ns, frame_id="camera")
    frame = m.RgbdFrame(
        header=hdr,
        color=m.Image(encoding="rgb8", width=width, height=height, data=color),
        depth=depth,
        intrinsics=intr,
        camera_pose=matrix_to_pose(T),
    )
    body = m.BodyFrame(
        header=hdr,
        tracked=True,
        keypoints={k: m.Keypoint(position=tuple(float(x) for x in p), confidence=1.0) for k, p in scene.keypoints.items()},
    )
    return frame, body, lab


def random_hand_scene(rng: np.random.Generator, with_object: bool) -> Scene:
    """A hand at a random place, size, roll and skin tone; the object (if any) in a random colour."""
    palm = np.array([rng.uniform(-0.25, 0.25), rng.uniform(-0.12, 0.12), rng.uniform(0.6, 1.1)])
    scene = hand_scene(palm, with_object=with_object, scale=rng.uniform(0.85, 1.15))
    a = rng.uniform(-0.6, 0.6)
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])
    scene = scene.rotated(R, palm)
    skin = np.array([205, 150, 120]) * rng.uniform(0.55, 1.1) + rng.uniform(-15, 15, 3)
    scene.colors[HAND] = tuple(int(v) for v in np.clip(skin, 0, 255))
    scene.colors[OBJECT] = tuple(int(v) for v in rng.integers(0, 256, 3))
    scene.colors[0] = tuple(int(v) for v in rng.integers(60, 200, 3))
    scene.wall_z = rng.uniform(1.6, 3.0)
    scene.noise = 6.0
    return scene


def write_recording(path, n_frames: int = 20, seed: int = 0, with_object: bool = False, width: int = 320,
                    height: int = 180, fps: float = 15.0, body_latency_s: float = 0.2, truth: bool = True,
                    cell: str = "cell0") -> None:
    """A synthetic MCAP recording in the recorder's format: camera/rgbd, camera/body (late by
    ``body_latency_s`` in log time, stamped with the image's capture time) and sim/truth."""
    from mcap.writer import CompressionType, Writer

    from common import codec
    from common.keys import Keys

    keys = Keys(cell)
    rng = np.random.default_rng(seed)
    events: list[tuple[int, str, m.Message]] = []
    t0 = 1_000_000_000
    for k in range(n_frames):
        stamp = t0 + int(k * 1e9 / fps)
        scene = random_hand_scene(rng, with_object)
        frame, body, lab = frame_messages(scene, width, height, stamp_ns=stamp)
        events.append((stamp, keys.rgbd, frame))
        events.append((stamp + int(body_latency_s * 1e9), keys.body, body))
        if truth:
            events.append((stamp + 1000, keys.truth, m.GroundTruth(
                header=m.Header(stamp_ns=stamp), segmentation=lab, camera_stamp_ns=stamp)))
    events.sort(key=lambda e: e[0])
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="", library="handover-synthetic")
        channels: dict[str, int] = {}
        for t, key, msg in events:
            if key not in channels:
                sid = w.register_schema(type(msg).__name__, "jsonschema", b"{}")
                channels[key] = w.register_channel(key, "msgpack", sid)
            w.add_message(channels[key], log_time=t, publish_time=msg.header.stamp_ns, data=codec.encode(msg))
        w.finish()
