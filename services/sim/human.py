"""The human giver of the simulated cell: a parametric right hand and forearm, the object pose
in each grip, and the scripted giver behaviour.

Where it sits: services/sim/world.py adds the hand with `add_human` (a mocap body that carries
palm, fingers, thumb, forearm and sleeve), welds the object to it at `object_grip_pose`, and on
every physics step moves the mocap body to `GiverScript.palm_pose(t, robot_moving)`. The judge
calls `GiverScript.release(t)` once both finger pads have touched the object for 0.1 s
(HandoverSim's rule) and turns the weld off; the giver then withdraws. `BareHandScript` moves an
empty open hand around the handover zone for the segmentation-training recordings.

Palm frame (the mocap body "human_palm"): origin at the centre of the palm's inner surface,
+x from the wrist towards the fingers, +z out of the palm (the side the fingers curl to), so the
thumb of this right hand lies on -y. Fingers are static geometry posed for the grip (they have no
joints: the object is welded, not held by friction).

Names: every geom is "human/<part>"; sites "human/wrist", "human/palm", "human/hand_tip",
"human/thumb_tip" and "human/elbow" are the body tracker's joints (Azure Kinect's WRIST, HAND,
HANDTIP, THUMB, ELBOW; the forearm is rigid with the palm here, so the elbow turns with it).

Collision bits: contype HUMAN_CONTYPE (4), conaffinity HUMAN_CONAFFINITY (1): the hand meets
anything with contype bit 1 (the robot, whose geoms keep MuJoCo's 1/1), so robot-hand contacts
exist and the judge can flag them, but not the objects (contype 2, services/sim/objects.py) that
are welded to it, nor itself.

Rates and magnitudes: minimum-jerk reach (Flash and Hogan's profile, the usual model of a
human reach), physiological tremor of a few Hz at mm level (the issue asks 2-3 mm), drift below
1 cm/s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mujoco
import numpy as np

from common.errors import HandoverError
from common.geometry import make_transform, matrix_to_quat
from services.sim.objects import ObjectSpec

HUMAN_CONTYPE = 4
HUMAN_CONAFFINITY = 1
GRIPS = ("pinch_top", "side", "palm_up", "end")
BARE_GRIP = "open"
STATES = ("rest", "reach", "present", "hold", "rotate", "pullback", "release", "withdraw")
PALM_BODY = "human_palm"

# Skin tones spanning light to deep (the ten tones of the Monk Skin Tone scale, sRGB).
SKIN_TONES = ("f6ede4", "f3e7db", "f7ead0", "eadaba", "d7bd96", "a07e56", "825c43", "604134",
              "3a312a", "292420")
SLEEVE_COLOURS = ("1f2a44", "111111", "7a7a7a", "e8e8e8", "a31f2a", "2f5d3a", "c8b48a", "3b5b8c",
                  "5a3d6b", "d9822b")
SLEEVE_LENGTHS = ("short", "three_quarter", "long")


class HumanModelError(HandoverError):
    """A hand or giver script that cannot be built as asked (unknown grip, bad parameters)."""


def _hex(c: str, alpha: float = 1.0) -> tuple[float, float, float, float]:
    return (int(c[0:2], 16) / 255, int(c[2:4], 16) / 255, int(c[4:6], 16) / 255, alpha)


@dataclass(frozen=True)
class HandParams:
    skin_rgba: tuple[float, float, float, float] = _hex("d7bd96")
    scale: float = 1.0                                      # 0.85 .. 1.15 of an adult's hand
    sleeve_rgba: tuple[float, float, float, float] = _hex("1f2a44")
    sleeve_length: str = "long"                             # short | three_quarter | long

    @classmethod
    def sample(cls, rng: np.random.Generator) -> "HandParams":
        tone = np.asarray(_hex(SKIN_TONES[rng.integers(len(SKIN_TONES))])[:3])
        tone = np.clip(tone * rng.uniform(0.95, 1.05), 0, 1)
        sleeve = SLEEVE_COLOURS[rng.integers(len(SLEEVE_COLOURS))]
        return cls(skin_rgba=(*map(float, tone), 1.0), scale=float(rng.uniform(0.85, 1.15)),
                   sleeve_rgba=_hex(sleeve), sleeve_length=SLEEVE_LENGTHS[rng.integers(len(SLEEVE_LENGTHS))])


@dataclass(frozen=True)
class HumanHandle:
    palm_body: str                 # the mocap body
    geoms: tuple[str, ...]         # every hand, arm and sleeve geom ("human/...")
    skin_geoms: tuple[str, ...]
    sleeve_geoms: tuple[str, ...]
    sites: dict = field(default_factory=dict, compare=False)   # tracker joint -> site name
    grip: str = "side"


# --- hand geometry (metres at scale 1, palm frame) --------------------------------------------

# base (MCP joint), segment lengths (proximal, middle, distal), radii, abduction (deg, about z)
_FINGERS = {
    "index": ((0.050, -0.030, -0.012), (0.045, 0.025, 0.020), (0.0095, 0.0085, 0.0078), -4.0),
    "middle": ((0.052, -0.010, -0.012), (0.050, 0.030, 0.022), (0.0098, 0.0088, 0.0080), 0.0),
    "ring": ((0.050, 0.010, -0.012), (0.047, 0.028, 0.021), (0.0092, 0.0083, 0.0076), 4.0),
    "little": ((0.045, 0.029, -0.012), (0.037, 0.021, 0.019), (0.0082, 0.0074, 0.0068), 9.0),
}
_THUMB = ((-0.020, -0.036, -0.014), (0.045, 0.032, 0.026), (0.0120, 0.0105, 0.0092))
_PALM_HALF = (0.05, 0.0425, 0.015)
# How much of an object held in the side grip stands clear above the fist (the thumb's edge of
# the palm): a Franka finger is 5.4 cm long, and the robot keeps 1.5 cm and more off the hand.
SIDE_CLEAR_M = 0.08
_FOREARM_LEN, _FOREARM_R_WRIST, _FOREARM_R_ELBOW = 0.26, 0.028, 0.038


@dataclass(frozen=True)
class _Pose:
    fingers: dict          # name -> (flex1, flex2, flex3) degrees
    thumb_yaw: float       # degrees from +x towards -y, in the palm plane
    thumb_flex: tuple      # degrees, cumulative elevation towards +z


def _lerp(a, b, c):
    return tuple(x + (y - x) * c for x, y in zip(a, b))


def _grip_pose(grip: str, c: float, ct: float | None = None) -> _Pose:
    """The finger pose of a grip at closure c in [0, 1] (0 open, 1 tightly closed); ct, the
    thumb's own closure in the side and end grips (default c)."""
    ct = c if ct is None else ct
    tucked = (70.0, 85.0, 45.0)
    if grip == BARE_GRIP:
        f = {n: (5.0, 6.0, 4.0) for n in _FINGERS}
        return _Pose(f, 55.0, (0.0, 5.0, 5.0))
    if grip == "palm_up":
        f = {n: _lerp((8, 8, 4), (30, 30, 20), c) for n in _FINGERS}
        return _Pose(f, 55.0, (10.0, 12.0, 8.0))
    if grip == "pinch_top":
        # Index and middle bend further at the knuckle while the thumb straightens towards them.
        f = {"index": _lerp((45, 30, 15), (72, 30, 15), c), "middle": _lerp((50, 32, 16), (77, 32, 16), c),
             "ring": tucked, "little": tucked}
        return _Pose(f, 2.0, _lerp((50, 25, 15), (36, 19, 12), c))
    if grip in ("side", "end"):
        # The thumb runs along the fingers and curls across the object's near face.
        f = {n: _lerp((10, 15, 10), (46, 54, 34), c) for n in _FINGERS}
        return _Pose(f, 10.0, _lerp((8, 8, 4), (35, 25, 15), ct))
    raise HumanModelError(f"unknown grip {grip!r}; grips are {GRIPS + (BARE_GRIP,)}")


def _chain(base, lengths, directions):
    pts = [np.asarray(base, float)]
    for L, d in zip(lengths, directions):
        pts.append(pts[-1] + L * d)
    return pts


def _finger_points(name: str, flex) -> list[np.ndarray]:
    base, lengths, _, abd = _FINGERS[name]
    ca, sa = math.cos(math.radians(abd)), math.sin(math.radians(abd))
    dirs, phi = [], 0.0
    for f in flex:
        phi += math.radians(f)
        # Flexion turns the finger from +x towards +z; abduction spreads it about z.
        dirs.append(np.array([math.cos(phi) * ca, math.cos(phi) * sa, math.sin(phi)]))
    return _chain(base, lengths, dirs)


def _thumb_points(pose: _Pose) -> list[np.ndarray]:
    base, lengths, _ = _THUMB
    u = np.array([math.cos(math.radians(pose.thumb_yaw)), -math.sin(math.radians(pose.thumb_yaw)), 0.0])
    dirs, phi = [], 0.0
    for f in pose.thumb_flex:
        phi += math.radians(f)
        dirs.append(math.cos(phi) * u + math.sin(phi) * np.array([0, 0, 1.0]))
    return _chain(base, lengths, dirs)


def _pinch_gap(c: float) -> float:
    pose = _grip_pose("pinch_top", c)
    i, t = _finger_points("index", pose.fingers["index"])[-1], _thumb_points(pose)[-1]
    return float(np.linalg.norm(i - t) - _FINGERS["index"][2][2] - _THUMB[2][2])


def _wrap_reach(grip: str, c: float) -> float:
    pose = _grip_pose(grip, c)
    return float(_finger_points("middle", pose.fingers["middle"])[-1][2])


def _solve_closure(f, target: float) -> float:
    """The closure in [0, 1] whose f(c) is nearest `target` (f is monotonic in c)."""
    lo, hi = 0.0, 1.0
    increasing = f(1.0) > f(0.0)
    if (target <= min(f(0.0), f(1.0))) or (target >= max(f(0.0), f(1.0))):
        return 0.0 if abs(f(0.0) - target) < abs(f(1.0) - target) else 1.0
    for _ in range(30):
        mid = (lo + hi) / 2
        if (f(mid) < target) == increasing:
            lo = mid
        else:
            hi = mid
    return (lo + hi) / 2


def _grip_axes(grip: str, obj: ObjectSpec) -> tuple[np.ndarray, float]:
    """Rotation of the object in the palm frame, and the object's depth along palm z."""
    ex, ey, ez = obj.extents
    X, Y, Z = np.eye(3)
    if grip == "palm_up":
        R = np.stack([X, Y, Z], 1)
    elif grip == "pinch_top":
        # Object up = towards the palm (-z); its thin horizontal side between thumb and fingers (x).
        R = np.stack([X, -Y, -Z], 1) if ex <= ey else np.stack([Y, X, -Z], 1)
    elif grip == "side":
        # Object up along -y (thumb up), its thin horizontal side across the palm (z).
        R = np.stack([X, Z, -Y], 1) if ex >= ey else np.stack([-Z, X, -Y], 1)
    elif grip == "end":
        # The long axis leaves the fist on the thumb side (-y), flat side against the palm.
        R = np.stack([-Y, X, Z], 1)
    else:
        raise HumanModelError(f"unknown grip {grip!r}; grips are {GRIPS}")
    ext_palm = np.abs(R) @ np.asarray(obj.extents)
    return R, float(ext_palm[2])


def _closure(grip: str, obj: ObjectSpec | None, scale: float) -> float:
    if grip == "palm_up":
        return 0.0          # a flat hand under the object
    if obj is None or grip == BARE_GRIP:
        return 0.3
    R, depth = _grip_axes(grip, obj)
    if grip == "pinch_top":
        thin = (np.abs(R) @ np.asarray(obj.extents))[0]
        return _solve_closure(_pinch_gap, thin / scale)
    if depth < 0.02 * scale:
        return 1.0          # a sheet or a thin handle: a closed fist around it
    # Side and end grips: the fingertips reach round to the far face of the object.
    return _solve_closure(lambda c: _wrap_reach(grip, c), 0.85 * depth / scale)


def _thumb_closure(grip: str, obj: ObjectSpec | None, scale: float) -> float | None:
    """Side and end grips: the thumb tip lies on the object's near face (z = its depth)."""
    if obj is None or grip not in ("side", "end"):
        return None
    _, depth = _grip_axes(grip, obj)
    tip_z = lambda ct: float(_thumb_points(_grip_pose(grip, 0.0, ct))[-1][2])
    return _solve_closure(tip_z, depth / scale + _THUMB[2][2])


def _pose_for(grip: str, obj: ObjectSpec | None, scale: float) -> _Pose:
    return _grip_pose(grip, _closure(grip, obj, scale), _thumb_closure(grip, obj, scale))


def object_grip_pose(grip: str, obj: ObjectSpec, params: HandParams) -> np.ndarray:
    """(4, 4) pose of the object frame (bounding-box centre) in the palm frame for this grip."""
    s = params.scale
    R, depth = _grip_axes(grip, obj)
    ext_palm = np.abs(R) @ np.asarray(obj.extents)
    if grip == "palm_up":
        p = np.array([0.02 * s, 0.0, ext_palm[2] / 2 + 0.001])
    elif grip == "pinch_top":
        pose = _pose_for(grip, obj, s)
        tip_i = _finger_points("index", pose.fingers["index"])[-1] * s
        tip_t = _thumb_points(pose)[-1] * s
        mid = (tip_i + tip_t) / 2
        bite = min(0.02 * s, 0.35 * ext_palm[2])            # how far the object's top edge is in
        p = np.array([mid[0], mid[1], mid[2] - bite + ext_palm[2] / 2])
    else:
        # Side and end grips: the object's far side (+x) rests against the curling fingers, just
        # inside their middle joints, and its near side on the palm.
        pose = _pose_for(grip, obj, s)
        pip = _finger_points("middle", pose.fingers["middle"])[1] * s
        x_face = pip[0] - _FINGERS["middle"][2][1] * s
        x = x_face - ext_palm[0] / 2
        if grip == "end" and ext_palm[0] > 0.1 * s and depth < 0.02 * s:
            x = 0.06 * s    # a wide sheet: centred on the fist rather than along the forearm
        if grip == "side":
            # Held below its middle (palm -y is up), so the top stands clear of the thumb; a short
            # object (the mayo bottle) is held by its lower end so that SIDE_CLEAR_M of it stands
            # above the fist for the receiver, as a person offering a bottle does (the paper asks
            # only that the giver hold the object "in a way that is graspable by the robot").
            y = min(-0.15 * ext_palm[1], -_PALM_HALF[1] * s - SIDE_CLEAR_M + ext_palm[1] / 2)
            p = np.array([x, y, depth / 2 + 0.001])
        else:
            # The fist holds the last 35 % (at most a hand's width) of the object's -x end; the
            # rest leaves it on the thumb side.
            length = ext_palm[1]
            y_end = min(0.045 * s, -0.045 * s + 0.35 * length)
            p = np.array([x, y_end - length / 2, depth / 2 + 0.001])
    return make_transform(R, p)


def add_human(spec: mujoco.MjSpec, parent: mujoco.MjsBody, params: HandParams, grip: str,
              obj: ObjectSpec | None = None, name: str = "human") -> HumanHandle:
    """Add the giver's hand and forearm as the mocap body "human_palm" under the world body.

    `obj`, when given, sets how far the fingers close (to the object's thickness); the pose the
    object must be welded at is object_grip_pose(grip, obj, params).
    """
    if grip not in GRIPS + (BARE_GRIP,):
        raise HumanModelError(f"unknown grip {grip!r}; grips are {GRIPS + (BARE_GRIP,)}")
    if parent.name not in ("world", "") and parent != spec.worldbody:
        raise HumanModelError("add_human needs the world body as parent: MuJoCo mocap bodies are children of world")
    if not (0.7 <= params.scale <= 1.3):
        raise HumanModelError(f"hand scale {params.scale} is outside 0.7..1.3")
    s = params.scale
    body = parent.add_body(name=PALM_BODY if name == "human" else f"{name}_palm", mocap=True)
    skin, sleeve, geoms = [], [], []

    def geom(part, kind, rgba, bucket, **kw):
        g = body.add_geom(name=f"{name}/{part}", type=kind, rgba=list(rgba), contype=HUMAN_CONTYPE,
                          conaffinity=HUMAN_CONAFFINITY, density=1000.0, **kw)
        geoms.append(g.name)
        bucket.append(g.name)
        return g

    def capsule(part, p0, p1, r, rgba, bucket):
        geom(part, mujoco.mjtGeom.mjGEOM_CAPSULE, rgba, bucket, fromto=[*p0, *p1], size=[r, 0, 0])

    hx, hy, hz = _PALM_HALF
    geom("palm", mujoco.mjtGeom.mjGEOM_BOX, params.skin_rgba, skin, pos=[0, 0, -hz * s],
         size=[hx * s, hy * s, hz * s])
    # The thenar pad, so the thumb joins the palm.
    geom("thenar", mujoco.mjtGeom.mjGEOM_ELLIPSOID, params.skin_rgba, skin,
         pos=[-0.015 * s, -0.028 * s, -0.012 * s], size=[0.03 * s, 0.016 * s, 0.013 * s])
    pose = _pose_for(grip, obj, s)
    for fname, flex in pose.fingers.items():
        pts = [p * s for p in _finger_points(fname, flex)]
        for k in range(3):
            capsule(f"{fname}{k}", pts[k], pts[k + 1], _FINGERS[fname][2][k] * s, params.skin_rgba, skin)
    tpts = [p * s for p in _thumb_points(pose)]
    for k in range(3):
        capsule(f"thumb{k}", tpts[k], tpts[k + 1], _THUMB[2][k] * s, params.skin_rgba, skin)

    wrist = np.array([-hx * s, 0, -hz * s])
    elbow = wrist + np.array([-_FOREARM_LEN * s, 0, -0.01 * s])
    r_mid = (_FOREARM_R_WRIST + _FOREARM_R_ELBOW) / 2 * s
    capsule("forearm", wrist, elbow, r_mid, params.skin_rgba, skin)
    covered = {"short": 0.15, "three_quarter": 0.55, "long": 0.95}.get(params.sleeve_length)
    if covered is None:
        raise HumanModelError(f"sleeve length {params.sleeve_length!r} is not one of {SLEEVE_LENGTHS}")
    start = elbow + (wrist - elbow) * covered
    capsule("sleeve", elbow + (elbow - wrist) * 0.15, start, r_mid + 0.008 * s, params.sleeve_rgba, sleeve)

    middle_tip = [p * s for p in _finger_points("middle", pose.fingers["middle"])][-1]
    sites = {"wrist": wrist, "palm": np.array([0.01 * s, 0, -hz * s]), "hand_tip": middle_tip, "thumb_tip": tpts[-1],
             "elbow": elbow}
    site_names = {}
    for key, p in sites.items():
        body.add_site(name=f"{name}/{key}", pos=list(map(float, p)), size=[0.005, 0, 0], group=4)
        site_names[key] = f"{name}/{key}"
    return HumanHandle(palm_body=body.name, geoms=tuple(geoms), skin_geoms=tuple(skin),
                       sleeve_geoms=tuple(sleeve), sites=site_names, grip=grip)


# --- scripted motion ---------------------------------------------------------------------------


def min_jerk(x: float) -> float:
    """Minimum-jerk profile 10x^3 - 15x^4 + 6x^5 on [0, 1] (clamped)."""
    x = min(max(x, 0.0), 1.0)
    return x * x * x * (10 - 15 * x + 6 * x * x)


def _axis_angle(axis, angle: float) -> np.ndarray:
    a = np.asarray(axis, float)
    a = a / np.linalg.norm(a)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def _slerp(R0: np.ndarray, R1: np.ndarray, s: float) -> np.ndarray:
    dR = R0.T @ R1
    angle = math.acos(max(-1.0, min(1.0, (np.trace(dR) - 1) / 2)))
    if angle < 1e-9:
        return R1.copy()
    if abs(angle - math.pi) < 1e-6:
        w, v = np.linalg.eigh((dR + dR.T) / 2)
        axis = v[:, np.argmax(w)]
    else:
        axis = np.array([dR[2, 1] - dR[1, 2], dR[0, 2] - dR[2, 0], dR[1, 0] - dR[0, 1]]) / (2 * math.sin(angle))
    return R0 @ _axis_angle(axis, s * angle)


def grip_orientation(grip: str, approach: np.ndarray) -> np.ndarray:
    """Palm orientation (base frame) presenting an object along `approach` (towards the robot)."""
    a = np.asarray(approach, float)
    a = a / np.linalg.norm(a)
    up = np.array([0.0, 0.0, 1.0])
    left = np.cross(up, a)           # left of the approach direction, horizontal
    if grip == "palm_up":
        z, x = up, a
    elif grip == "pinch_top":
        z, x = -up, a
    elif grip == "side":
        z, y = a, -up
        return np.stack([np.cross(y, z), y, z], 1)
    elif grip == "end":
        # Hammer grip: forearm back towards the giver, the object leaves the fist upwards on
        # the thumb side (the hand angle turns it towards the side).
        x, y = a, -up
        return np.stack([x, y, np.cross(x, y)], 1)
    elif grip == BARE_GRIP:
        z, x = -left, a              # open hand, palm facing sideways, fingers to the robot
    else:
        raise HumanModelError(f"unknown grip {grip!r}; grips are {GRIPS + (BARE_GRIP,)}")
    return np.stack([x, np.cross(z, x), z], 1)


@dataclass(frozen=True)
class GiverParams:
    handover_position: tuple[float, float, float] = (0.55, 0.0, 0.40)   # base frame, m
    grip: str = "side"
    hand_angle_deg: float = 0.0             # about the approach axis: 0 flat, 45, 90
    rotate_on_robot_motion_deg: float | None = None   # None, 45 or 90
    pull_back_and_reoffer: bool = False
    reach_duration_s: float = 1.5
    tremor_amplitude_m: float = 0.0025      # peak, all axes together
    drift_speed_mps: float = 0.005          # upper bound of the slow drift's speed
    seed: int = 0
    start_delay_s: float = 0.5              # at rest before the reach
    rest_back_m: float = 0.35               # rest pose: back from the handover pose (away from the robot),
    rest_side_m: float = 0.20               # to the giver's right,
    rest_down_m: float = 0.40               # and down, beside the table
    rotate_duration_s: float = 1.0
    pullback_after_s: float = 1.5           # after the robot starts moving
    pullback_distance_m: float = 0.15
    pullback_pause_s: float = 0.7
    withdraw_duration_s: float = 1.2
    release_pause_s: float = 0.3            # the hand opens before it withdraws
    position_jitter_m: float = 0.0          # seeded offset of the handover position (uniform, each axis)
    angle_jitter_deg: float = 0.0           # seeded offset of the hand angle

    def __post_init__(self):
        if self.grip not in GRIPS:
            raise HumanModelError(f"unknown grip {self.grip!r}; grips are {GRIPS}")
        if self.rotate_on_robot_motion_deg not in (None, 0, 0.0) and abs(self.rotate_on_robot_motion_deg) > 180:
            raise HumanModelError("rotate_on_robot_motion_deg must be within +-180 degrees")
        for key in ("reach_duration_s", "rotate_duration_s", "withdraw_duration_s"):
            if getattr(self, key) <= 0:
                raise HumanModelError(f"{key} must be positive")
        if self.tremor_amplitude_m < 0 or self.drift_speed_mps < 0:
            raise HumanModelError("tremor amplitude and drift speed must be >= 0")


class GiverScript:
    """The giver's palm pose over time: pure given the seed, the time and when the robot first
    moved. Call palm_pose with non-decreasing times."""

    def __init__(self, params: GiverParams):
        self.p = params
        rng = np.random.default_rng(params.seed)
        jitter = rng.uniform(-1, 1, 3) * params.position_jitter_m
        self.handover_position = np.asarray(params.handover_position, float) + jitter
        h = self.handover_position
        out = np.array([h[0], h[1], 0.0])
        self.approach = -out / np.linalg.norm(out) if np.linalg.norm(out) > 1e-6 else np.array([-1.0, 0, 0])
        angle = math.radians(params.hand_angle_deg + rng.uniform(-1, 1) * params.angle_jitter_deg)
        self.R_handover = _axis_angle(self.approach, angle) @ grip_orientation(params.grip, self.approach)
        back = -self.approach
        right = np.cross(self.approach, [0, 0, 1.0])           # the giver faces the robot
        self.rest_position = h + params.rest_back_m * back + params.rest_side_m * right - [0, 0, params.rest_down_m]
        # At rest the arm hangs: fingers down, palm towards the body's side.
        z = -right
        x = np.array([0, 0, -1.0])
        self.R_rest = np.stack([x, np.cross(z, x), z], 1)
        # Tremor: two sinusoids per axis at 3-7 Hz; each component a/(2 sqrt 3) so the peak of the
        # 3-vector stays within a. Drift: two per axis at 0.05-0.2 Hz with speeds summing below
        # drift_speed.
        self._tf = rng.uniform(3.0, 7.0, (3, 2))
        self._tp = rng.uniform(0, 2 * math.pi, (3, 2))
        self._ta = params.tremor_amplitude_m / (2 * math.sqrt(3))
        self._df = rng.uniform(0.05, 0.2, (3, 2))
        self._dp = rng.uniform(0, 2 * math.pi, (3, 2))
        self._da = params.drift_speed_mps / (math.sqrt(3) * 2 * 2 * math.pi * self._df)
        self.t_reach = params.start_delay_s
        self.t_present = params.start_delay_s + params.reach_duration_s
        self.robot_moved_at: float | None = None
        self.released_at: float | None = None
        self._t_last = -math.inf

    # -- events ---------------------------------------------------------------------------
    @property
    def presented_at(self) -> float | None:
        """When the hand reached the handover pose and was still (None before that)."""
        return self.t_present if self._t_last >= self.t_present else None

    def release(self, t_s: float) -> None:
        """The judge's word that the robot holds the object: open the hand, then withdraw."""
        if self.released_at is None:
            self.released_at = float(t_s)

    @property
    def state(self) -> str:
        return self.state_at(self._t_last)

    def state_at(self, t: float) -> str:
        p = self.p
        if self.released_at is not None and t >= self.released_at:
            if t < self.released_at + p.release_pause_s:
                return "release"
            if t < self.released_at + p.release_pause_s + p.withdraw_duration_s:
                return "withdraw"
            return "rest"
        if t < self.t_reach:
            return "rest"
        if t < self.t_present:
            return "reach"
        if self.robot_moved_at is None or t < self.robot_moved_at:
            return "present"
        tm = self.robot_moved_at
        if p.rotate_on_robot_motion_deg and t < tm + p.rotate_duration_s:
            return "rotate"
        if p.pull_back_and_reoffer:
            t0 = tm + p.pullback_after_s
            if t0 <= t < t0 + self._pullback_total():
                return "pullback"
        return "hold"

    def _pullback_total(self) -> float:
        return self.p.reach_duration_s * 0.5 + self.p.pullback_pause_s + self.p.reach_duration_s * 0.7

    # -- motion ---------------------------------------------------------------------------
    def tremor(self, t: float) -> np.ndarray:
        if t <= self.t_present:
            return np.zeros(3)
        ramp = min_jerk((t - self.t_present) / 0.3)
        return ramp * self._ta * np.sin(2 * math.pi * self._tf * t + self._tp).sum(1)

    def drift(self, t: float) -> np.ndarray:
        if t <= self.t_present:
            return np.zeros(3)
        tau = t - self.t_present
        ramp = min_jerk(tau / 0.3)
        return ramp * (self._da * (np.sin(2 * math.pi * self._df * tau + self._dp) - np.sin(self._dp))).sum(1)

    def _nominal(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Pose without release and withdrawal."""
        p = self.p
        if t < self.t_reach:
            return self.rest_position.copy(), self.R_rest.copy()
        if t < self.t_present:
            s = min_jerk((t - self.t_reach) / p.reach_duration_s)
            pos = self.rest_position + s * (self.handover_position - self.rest_position)
            return pos, _slerp(self.R_rest, self.R_handover, s)
        pos, R = self.handover_position.copy(), self.R_handover.copy()
        tm = self.robot_moved_at
        if tm is not None and t >= tm:
            if p.rotate_on_robot_motion_deg:
                s = min_jerk((t - tm) / p.rotate_duration_s)
                R = _axis_angle(self.approach, math.radians(p.rotate_on_robot_motion_deg) * s) @ R
            if p.pull_back_and_reoffer:
                t0 = tm + p.pullback_after_s
                back_d, pause = p.reach_duration_s * 0.5, p.pullback_pause_s
                if t >= t0:
                    if t < t0 + back_d:
                        k = min_jerk((t - t0) / back_d)
                    elif t < t0 + back_d + pause:
                        k = 1.0
                    else:
                        k = 1.0 - min_jerk((t - t0 - back_d - pause) / (p.reach_duration_s * 0.7))
                    pos = pos - k * p.pullback_distance_m * self.approach
        return pos + self.tremor(t) + self.drift(t), R

    def palm_pose(self, t_s: float, robot_moving: bool = False) -> np.ndarray:
        """(4, 4) pose of the palm frame in the base frame at time t_s."""
        t = float(t_s)
        self._t_last = max(self._t_last, t)
        if robot_moving and self.robot_moved_at is None and t >= self.t_present and self.released_at is None:
            self.robot_moved_at = t
        if self.released_at is not None and t >= self.released_at:
            pos0, R0 = self._nominal(self.released_at)
            s = min_jerk((t - self.released_at - self.p.release_pause_s) / self.p.withdraw_duration_s)
            return make_transform(_slerp(R0, self.R_rest, s), pos0 + s * (self.rest_position - pos0))
        pos, R = self._nominal(t)
        return make_transform(R, pos)


# --- the bare hand -----------------------------------------------------------------------------


@dataclass(frozen=True)
class BareHandParams:
    centre: tuple[float, float, float] = (0.55, 0.0, 0.40)    # the handover zone, base frame
    half_extent: tuple[float, float, float] = (0.12, 0.18, 0.12)
    seed: int = 0
    move_s: tuple[float, float] = (0.6, 1.4)
    dwell_s: tuple[float, float] = (0.2, 0.8)
    max_roll_deg: float = 90.0               # about the approach axis
    max_tilt_deg: float = 35.0               # approach direction off the nominal one
    duration_s: float = 120.0


class BareHandScript:
    """An empty open hand wandering over the handover zone through seeded random poses (grip
    orientations, rolls and tilts), minimum-jerk between them with short dwells, so recordings
    for the segmentation labels cover many hand appearances."""

    def __init__(self, params: BareHandParams):
        self.p = params
        rng = np.random.default_rng(params.seed)
        c = np.asarray(params.centre, float)
        out = np.array([c[0], c[1], 0.0])
        a0 = -out / np.linalg.norm(out) if np.linalg.norm(out) > 1e-6 else np.array([-1.0, 0, 0])
        self._times, self._poses = [0.0], []
        t = 0.0
        grips = GRIPS + (BARE_GRIP,)
        while t < params.duration_s:
            pos = c + rng.uniform(-1, 1, 3) * np.asarray(params.half_extent)
            tilt_axis = np.cross(a0, rng.normal(size=3))
            a = _axis_angle(tilt_axis, math.radians(rng.uniform(0, params.max_tilt_deg))) @ a0
            R = _axis_angle(a, math.radians(rng.uniform(-1, 1) * params.max_roll_deg)) @ grip_orientation(
                grips[rng.integers(len(grips))], a0)
            self._poses.append((pos, R))
            t += rng.uniform(*params.dwell_s)
            self._times.append(t)            # dwell ends
            t += rng.uniform(*params.move_s)
            self._times.append(t)            # next pose reached
        self._poses.append(self._poses[-1])

    def state_at(self, t: float) -> str:
        k = int(np.searchsorted(self._times, t, side="right")) - 1
        return "present" if k % 2 == 0 else "reach"

    def palm_pose(self, t_s: float, robot_moving: bool = False) -> np.ndarray:
        t = min(max(float(t_s), 0.0), self._times[-1])
        k = int(np.searchsorted(self._times, t, side="right")) - 1
        k = min(k, len(self._times) - 2)
        i = k // 2
        pos0, R0 = self._poses[i]
        if k % 2 == 0:                      # dwelling at pose i
            return make_transform(R0, pos0)
        pos1, R1 = self._poses[min(i + 1, len(self._poses) - 1)]
        s = min_jerk((t - self._times[k]) / (self._times[k + 1] - self._times[k]))
        return make_transform(_slerp(R0, R1, s), pos0 + s * (pos1 - pos0))


def pose_quat(T: np.ndarray) -> tuple[list[float], list[float]]:
    """(pos, wxyz quat) lists of a (4, 4) pose, for d.mocap_pos / d.mocap_quat."""
    return T[:3, 3].tolist(), matrix_to_quat(T[:3, :3]).tolist()
