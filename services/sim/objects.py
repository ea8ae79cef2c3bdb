"""The objects of the simulated cell: the paper's 28 household and systematic-evaluation objects,
clutter for the bin, and a user's own mesh.

Where it sits: services/sim/world.py builds the MuJoCo scene and calls `add_object` for the
object the giver holds (and for the clutter in the bin); the camera reads `ObjectHandle` to know
which geoms are the object (segmentation truth) and which surfaces lose depth (dark or shiny);
the judge finds object contacts by the geom-name prefix.

Each object is built in code from MuJoCo primitives (boxes, capsules, cylinders, ellipsoids), at
its real size and mass, keeping the parts that make it hard to grasp: the mug's handle and thin
wall (a ring of boxes, so it is hollow for the physics), the scissors' finger rings, the spoon's
bowl, the card's 0.76 mm. A user's OBJ/STL mesh collides through MuJoCo's convex hull of it.

Deformables (towel, T-shirt, pillow, newspaper, magazine) are compliant chains: a few panels
joined by soft, damped hinges, so they fold and hang when held by one end while every part stays
an ordinary named geom (segmentation, contact checks and the judge need nothing special).
MuJoCo's flex cloth was measured first: a 9 x 6 towel grid (162 dof) costs 0.92 ms per 1 ms step
on this machine before the robot and the camera, so the cell could not run in real time with it.

Conventions
  * object frame: origin at the centre of the object's bounding box in its resting pose, z up,
    x along the longest horizontal side. `ObjectSpec.extents` are that box's full sizes (m).
  * names: the root body is `name` (default "object"), every geom is "name/<part>", child bodies
    of deformables "name/<panel>", the free joint "name/free". Segmentation and contact checks
    find an object by that prefix.
  * collision bits: object geoms have contype OBJECT_CONTYPE (2) and conaffinity
    OBJECT_CONAFFINITY (3) so they meet the robot and the table (bit 1) and each other (bit 2),
    but not the human hand (services/sim/human.py: contype 4, conaffinity 1), which holds the
    object through a weld and must not fight it.
  * `oracle_grasp`: a grasp the tests (and a scripted oracle policy) can use: the point between
    the pads, the approach direction and the closing direction, all in the object frame; see
    `oracle_grasp_pose`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import mujoco
import numpy as np

from common.errors import HandoverError
from common.geometry import make_transform, matrix_to_quat

Group = Literal["household_a", "household_b", "systematic", "clutter", "user"]

OBJECT_CONTYPE = 2
OBJECT_CONAFFINITY = 3
# Where the grasp point sits along the hand's z (approach) axis: the pads span 0.0584..0.1124 m
# in common/robot/panda.xml; 0.095 leaves 17 mm of pad beyond the point and keeps the palm
# 37 mm short of it.
GRASP_DEPTH = 0.095
GRIPS = ("pinch_top", "side", "palm_up", "end")
# Contact of every object geom unless its builder says otherwise: hard objects must not let a
# 30-70 N pinch push the pads through a 0.76 mm card or a 2 mm letter (MuJoCo's default
# solimp/solref let them sink ~1 mm per side). Priority 1 so these win over the other geom's
# parameters. solref 0.002 is MuJoCo's floor at a 1 ms step (2 dt).
STIFF_CONTACT = {"solref": (0.002, 1.0), "solimp": (0.99, 0.999, 0.0005), "priority": 1}


class ObjectLoadError(HandoverError):
    """An object that cannot be built: unknown name, or a mesh file that is missing or unreadable."""


@dataclass(frozen=True)
class OracleGrasp:
    """A known-good parallel-jaw grasp in the object frame."""

    point: tuple[float, float, float]      # midway between the pads
    approach: tuple[float, float, float]   # direction the hand moves in (hand +z)
    closing: tuple[float, float, float]    # direction the fingers close along (hand y)


@dataclass(frozen=True)
class ObjectSpec:
    name: str
    group: Group
    mass: float                              # kg
    extents: tuple[float, float, float]      # full bounding-box sizes in the object frame, m
    dark: bool                               # mostly dark surfaces: the depth camera loses them
    shiny: bool                              # specular or transparent surfaces: likewise
    deformable: bool
    modelled_as: str                         # one line for the README's object table
    rgba: tuple[float, float, float, float]  # main colour
    grips: tuple[str, ...] = ("side",)       # human grips that suit it; the first is the default
    oracle_grasp: OracleGrasp | None = None
    shape: str = ""                          # builder key; "" = name
    mesh_path: str | None = None             # user objects: the OBJ/STL file (metres)


@dataclass(frozen=True)
class ObjectHandle:
    """What add_object built, by name. Frames: origin at the bounding-box centre, z up."""

    name: str                      # the prefix of every body and geom
    root_body: str                 # the body with the free joint
    bodies: tuple[str, ...]        # root first
    geoms: tuple[str, ...]
    joint: str | None              # the free joint ("" when added fixed)
    dark_geoms: tuple[str, ...]    # geoms the depth camera should drop
    shiny_geoms: tuple[str, ...]
    spec: ObjectSpec
    # The body that carries the oracle grasp point and the grasp (the `hand` pose) in that
    # body's frame: for a deformable the grasped panel moves on its own.
    oracle_body: str = ""
    oracle_in_body: np.ndarray | None = field(default=None, compare=False, repr=False)


def default_grip(obj: ObjectSpec) -> str:
    return obj.grips[0] if obj.grips else "side"


def oracle_grasp_pose(obj: ObjectSpec) -> np.ndarray:
    """(4, 4) pose of the Franka `hand` frame in the object frame for obj.oracle_grasp."""
    if obj.oracle_grasp is None:
        raise ObjectLoadError(f"object {obj.name!r} has no oracle grasp")
    g = obj.oracle_grasp
    z = np.asarray(g.approach, float)
    z /= np.linalg.norm(z)
    y = np.asarray(g.closing, float)
    y = y - z * (y @ z)
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    return make_transform(np.stack([x, y, z], axis=1), np.asarray(g.point, float) - GRASP_DEPTH * z)


# ---------------------------------------------------------------------------------------------
# Geometry builder: parts in the object's root frame at rest, centred on their bounding box
# before they are emitted into the MjSpec.


def _rot(axis: str, deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _z_to(direction) -> np.ndarray:
    """A rotation taking local z onto `direction` (for cylinders and capsules)."""
    z = np.asarray(direction, float)
    z = z / np.linalg.norm(z)
    helper = np.array([1.0, 0, 0]) if abs(z[0]) < 0.9 else np.array([0, 1.0, 0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


@dataclass
class _Geom:
    body: int
    name: str
    kind: int
    size: tuple
    pos: np.ndarray        # in the root frame at rest
    rot: np.ndarray
    rgba: tuple
    surface: str | None    # "dark", "shiny" or None (inherit the object's flags)
    volume: float
    contact: dict = field(default_factory=dict)
    vertices: np.ndarray | None = None
    faces: np.ndarray | None = None


@dataclass
class _Body:
    name: str
    parent: int
    pos: np.ndarray        # in the root frame at rest (the hinge sits at the body origin)
    joints: list           # (axis, stiffness, damping, range_deg)


class _Shape:
    def __init__(self, rgba):
        self.rgba = tuple(rgba)
        self.geoms: list[_Geom] = []
        self.bodies: list[_Body] = [_Body("", -1, np.zeros(3), [])]

    def body(self, name, parent, pos, joints):
        self.bodies.append(_Body(name, parent, np.asarray(pos, float), joints))
        return len(self.bodies) - 1

    def _add(self, name, kind, size, pos, rot, rgba, surface, volume, body, contact):
        self.geoms.append(_Geom(body, name, kind, tuple(float(s) for s in size), np.asarray(pos, float),
                                np.eye(3) if rot is None else np.asarray(rot, float),
                                tuple(rgba or self.rgba), surface, volume, contact or {}))

    def box(self, name, half, pos, rot=None, rgba=None, surface=None, body=0, contact=None):
        self._add(name, mujoco.mjtGeom.mjGEOM_BOX, half, pos, rot, rgba, surface,
                  8 * half[0] * half[1] * half[2], body, contact)

    def cyl(self, name, r, half_len, pos, axis=(0, 0, 1), rgba=None, surface=None, body=0, contact=None):
        self._add(name, mujoco.mjtGeom.mjGEOM_CYLINDER, (r, half_len), pos, _z_to(axis), rgba, surface,
                  math.pi * r * r * 2 * half_len, body, contact)

    def capsule(self, name, p0, p1, r, rgba=None, surface=None, body=0, contact=None):
        p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
        half = np.linalg.norm(p1 - p0) / 2
        self._add(name, mujoco.mjtGeom.mjGEOM_CAPSULE, (r, half), (p0 + p1) / 2, _z_to(p1 - p0), rgba,
                  surface, math.pi * r * r * 2 * half + 4 / 3 * math.pi * r ** 3, body, contact)

    def ellipsoid(self, name, radii, pos, rot=None, rgba=None, surface=None, body=0, contact=None):
        self._add(name, mujoco.mjtGeom.mjGEOM_ELLIPSOID, radii, pos, rot, rgba, surface,
                  4 / 3 * math.pi * radii[0] * radii[1] * radii[2], body, contact)

    def sphere(self, name, r, pos, rgba=None, surface=None, body=0, contact=None):
        self._add(name, mujoco.mjtGeom.mjGEOM_SPHERE, (r,), pos, None, rgba, surface,
                  4 / 3 * math.pi * r ** 3, body, contact)

    def mesh(self, name, vertices, faces, rgba=None):
        hull = np.ptp(vertices, axis=0)
        self._add(name, mujoco.mjtGeom.mjGEOM_MESH, (0, 0, 0), (0, 0, 0), None, rgba, None,
                  float(np.prod(np.maximum(hull, 1e-4))), 0, None)
        self.geoms[-1].vertices = vertices
        self.geoms[-1].faces = faces

    def ring(self, name, n, r_bottom, r_top, z_bottom, z_top, thickness, rgba=None, surface=None, body=0):
        """A thin wall of revolution (mug, bowl, plate rim) as n boxes: hollow for the physics."""
        dr, dz = r_top - r_bottom, z_top - z_bottom
        length = math.hypot(dr, dz)
        tilt = math.degrees(math.atan2(dr, dz))        # from vertical, outward positive
        half_w = max(r_bottom, r_top) * math.tan(math.pi / n) * 1.05
        for i in range(n):
            phi = 360.0 * i / n
            rm = (r_bottom + r_top) / 2
            c, s = math.cos(math.radians(phi)), math.sin(math.radians(phi))
            rot = _rot("z", phi) @ _rot("y", tilt)
            self.box(f"{name}{i:02d}", (thickness / 2, half_w, length / 2),
                     (rm * c, rm * s, (z_bottom + z_top) / 2), rot, rgba, surface, body)

    def aabb(self) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
        for g in self.geoms:
            c, h = _geom_aabb(g)
            lo, hi = np.minimum(lo, c - h), np.maximum(hi, c + h)
        return lo, hi

    def centre(self):
        lo, hi = self.aabb()
        c = (lo + hi) / 2
        for g in self.geoms:
            g.pos = g.pos - c
        for b in self.bodies[1:]:
            b.pos = b.pos - c


def _geom_aabb(g: _Geom) -> tuple[np.ndarray, np.ndarray]:
    """World-aligned half extents of a geom in the root frame (the same formulas MuJoCo uses)."""
    R, s = g.rot, g.size
    if g.kind == mujoco.mjtGeom.mjGEOM_BOX:
        return g.pos, np.abs(R) @ np.asarray(s)
    if g.kind == mujoco.mjtGeom.mjGEOM_ELLIPSOID:
        return g.pos, np.sqrt((R * np.asarray(s)) ** 2 @ np.ones(3))
    if g.kind == mujoco.mjtGeom.mjGEOM_SPHERE:
        return g.pos, np.full(3, s[0])
    if g.kind == mujoco.mjtGeom.mjGEOM_CYLINDER:
        a = np.abs(R[:, 2])
        return g.pos, a * s[1] + s[0] * np.sqrt(np.clip(1 - a * a, 0, 1))
    if g.kind == mujoco.mjtGeom.mjGEOM_CAPSULE:
        return g.pos, np.abs(R[:, 2]) * s[1] + s[0]
    lo, hi = g.vertices.min(0), g.vertices.max(0)
    return g.pos + (lo + hi) / 2, (hi - lo) / 2


# ---------------------------------------------------------------------------------------------
# The objects. Each builder draws its object in a convenient frame; _Shape.centre() moves the
# origin to the bounding-box centre afterwards.

WHITE = (0.92, 0.92, 0.90, 1)
STEEL = (0.75, 0.76, 0.78, 1)
BLACK = (0.06, 0.06, 0.07, 1)


def _hinge_chain(s: _Shape, prefix, n, length, width, thick, stiffness, damping, twist=False,
                 rgba=None, contact=None):
    """n panels along x, each hinged to the previous one at its -x edge (about y, optionally x too)."""
    seg = length / n
    parent = 0
    for i in range(n):
        body = 0 if i == 0 else s.body(f"{prefix}{i}", parent, (i * seg, 0, 0),
                                        [((0, 1, 0), stiffness, damping, 160)]
                                        + ([((1, 0, 0), stiffness, damping, 60)] if twist else []))
        s.box(f"{prefix}{i}", (seg / 2 * 0.98, width / 2, thick / 2), (i * seg + seg / 2, 0, 0),
              rgba=rgba, body=body, contact=contact)
        parent = body
    return seg


def _build_newspaper(s):
    # A broadsheet folded twice: 0.38 x 0.29, ~6 mm of paper; three panels with soft hinges.
    _hinge_chain(s, "panel", 3, 0.38, 0.29, 0.006, stiffness=0.25, damping=0.01)


def _build_magazine(s):
    # A glossy magazine: stiffer than the newspaper, it bends but does not fold.
    _hinge_chain(s, "panel", 3, 0.275, 0.21, 0.005, stiffness=1.2, damping=0.02)


def _build_hand_towel(s):
    # A hand towel laid out (0.50 x 0.30, 4 mm): six panels, each hinged in fold and twist; it
    # hangs almost straight down when held by one end.
    _hinge_chain(s, "panel", 6, 0.50, 0.30, 0.004, stiffness=0.01, damping=0.01, twist=True)


def _build_t_shirt(s):
    # A T-shirt folded in half lengthwise (0.56 x 0.24, 8 mm double layer), four torso panels
    # and the two stacked sleeves as a flap hinged to the shoulder panel.
    seg = _hinge_chain(s, "torso", 4, 0.56, 0.24, 0.008, stiffness=0.015, damping=0.01, twist=True)
    sleeve = s.body("sleeve", 0, (seg / 2, 0.12, 0), [((1, 0, 0), 0.01, 0.003, 150)])
    s.box("sleeve", (0.07, 0.06, 0.003), (seg / 2, 0.12 + 0.06, 0), body=sleeve)


def _build_small_pillow(s):
    # A small cushion: a puffy middle (10 cm) and flatter seams at the ends (5 cm, where people
    # and grippers pinch it), hinged softly; soft contact lets the fingers sink in.
    soft = {"solref": (0.01, 1.0), "solimp": (0.9, 0.99, 0.004), "priority": 1}
    s.box("middle", (0.115, 0.125, 0.05), (0, 0, 0.05), contact=soft)
    for side, sign in (("end_a", 1), ("end_b", -1)):
        b = s.body(side, 0, (sign * 0.115, 0, 0.04), [((0, 1, 0), 0.6, 0.02, 60)])
        s.box(side, (0.06, 0.12, 0.025), (sign * (0.115 + 0.06), 0, 0.04), body=b, contact=soft)


def _build_medicine_box(s):
    s.box("box", (0.055, 0.03, 0.015), (0, 0, 0))


def _build_mug(s):
    R, h, t = 0.041, 0.095, 0.004
    s.cyl("base", R - 0.001, 0.003, (0, 0, 0.003))
    # The wall starts inside the base so only the base touches a table (4 contacts, not 68).
    s.ring("wall", 16, R - t / 2, R - t / 2, 0.003, h, t)
    # The handle: a C of three capsules on +x, open towards the wall.
    x0, x1, r = R - 0.003, R + 0.030, 0.0055
    top, bot = h - 0.018, 0.022
    s.capsule("handle_top", (x0, 0, top), (x1, 0, top - 0.004), r)
    s.capsule("handle_side", (x1, 0, top - 0.004), (x1, 0, bot + 0.004), r)
    s.capsule("handle_bottom", (x1, 0, bot + 0.004), (x0, 0, bot), r)


def _build_plate(s):
    # Flat centre, sloped rim, flat lip at the edge (where a hand or a gripper pinches it).
    s.cyl("base", 0.085, 0.003, (0, 0, 0.003))
    s.ring("rim", 24, 0.083, 0.11, 0.004, 0.0155, 0.005)
    s.ring("lip", 24, 0.108, 0.131, 0.0175, 0.0175, 0.005)


def _build_dish_bowl(s):
    # Foot, a flaring lower wall and a steeper upper wall, as a turned bowl.
    s.cyl("foot", 0.04, 0.003, (0, 0, 0.003))
    s.ring("wall_low", 20, 0.040, 0.068, 0.003, 0.036, 0.005)
    s.ring("wall_up", 20, 0.068, 0.075, 0.035, 0.066, 0.005)


def _build_toothpaste(s):
    s.box("tube", (0.07, 0.0225, 0.0125), (0, 0, 0))
    s.box("crimp", (0.012, 0.025, 0.002), (-0.082, 0, 0.0))
    s.cyl("cap", 0.0125, 0.0125, (0.0825, 0, 0), axis=(1, 0, 0), rgba=WHITE)


def _build_pen(s):
    s.capsule("barrel", (-0.065, 0, 0), (0.065, 0, 0), 0.005)
    s.box("clip", (0.02, 0.0015, 0.001), (-0.045, 0, 0.0062))


def _build_spoon(s):
    # Handle on +x: the giver holds the bowl end and offers the handle.
    s.ellipsoid("bowl", (0.03, 0.02, 0.005), (0, 0, 0), surface="shiny")
    s.box("handle", (0.06, 0.006, 0.001), (0.088, 0, 0.0075), _rot("y", 7))
    s.box("neck", (0.012, 0.004, 0.001), (0.032, 0, 0.002), _rot("y", 10))


def _build_remote(s):
    s.box("body", (0.095, 0.025, 0.011), (0, 0, 0))
    for i in range(3):
        s.box(f"button{i}", (0.006, 0.015, 0.001), (0.05 - 0.02 * i, 0, 0.0115), rgba=(0.5, 0.1, 0.1, 1))


def _build_scissors(s):
    # Closed blades along +x from the pivot, finger rings on -x: the rings are the hard part.
    for side, sign in (("a", 1), ("b", -1)):
        s.box(f"blade_{side}", (0.06, 0.007, 0.001), (0.058, sign * 0.003, sign * 0.0011),
              _rot("z", -sign * 3), rgba=STEEL, surface="shiny")
        s.box(f"shank_{side}", (0.02, 0.004, 0.0025), (-0.02, sign * 0.008, 0), _rot("z", sign * 20),
              rgba=BLACK, surface="dark")
        cx, cy, rr = -0.055, sign * 0.02, 0.016
        for k in range(8):
            a0, a1 = 2 * math.pi * k / 8, 2 * math.pi * (k + 1) / 8
            s.capsule(f"ring_{side}{k}", (cx + rr * math.cos(a0), cy + rr * math.sin(a0), 0),
                      (cx + rr * math.cos(a1), cy + rr * math.sin(a1), 0), 0.003, rgba=BLACK, surface="dark")
    s.cyl("pivot", 0.004, 0.003, (0.0, 0, 0), rgba=STEEL, surface="shiny")


def _build_disposable_bottle(s):
    s.cyl("body", 0.0325, 0.08, (0, 0, 0.08))
    s.cyl("shoulder", 0.024, 0.012, (0, 0, 0.172))
    s.cyl("neck", 0.0135, 0.008, (0, 0, 0.192))
    s.cyl("cap", 0.015, 0.007, (0, 0, 0.207), rgba=(0.1, 0.3, 0.8, 1), surface="")


def _build_credit_card(s):
    # 85.60 x 53.98 x 0.76 mm (ISO/IEC 7810 ID-1). Margin 0 (the default) so it does not float
    # above the table; STIFF_CONTACT keeps a 30 N pinch from squeezing the pads through it.
    s.box("card", (0.0428, 0.027, 0.00038), (0, 0, 0))


def _build_fork(s):
    s.box("handle", (0.06, 0.006, 0.00125), (0.075, 0, 0.0045), _rot("y", 5))
    s.box("neck", (0.012, 0.004, 0.00125), (0.005, 0, 0.0))
    s.box("head", (0.0075, 0.0125, 0.001), (-0.0145, 0, 0))
    for k in range(4):
        s.box(f"tine{k}", (0.0175, 0.00175, 0.001), (-0.0395, -0.0105 + k * 0.007, 0))


def _build_table_knife(s):
    s.box("handle", (0.05, 0.009, 0.005), (0.05, 0, 0), rgba=BLACK, surface="dark")
    s.box("blade", (0.06, 0.01, 0.00075), (-0.06, 0.001, -0.002), rgba=STEEL, surface="shiny")


def _build_pump_bottle(s):
    s.cyl("body", 0.035, 0.07, (0, 0, 0.07))
    s.cyl("collar", 0.018, 0.0075, (0, 0, 0.1475), rgba=WHITE, surface="")
    s.cyl("stem", 0.006, 0.0125, (0, 0, 0.1675), rgba=WHITE, surface="")
    s.box("head", (0.018, 0.01, 0.0075), (0.008, 0, 0.1875), rgba=WHITE, surface="")
    s.cyl("nozzle", 0.004, 0.012, (0.035, 0, 0.19), axis=(1, 0, 0), rgba=WHITE, surface="")


def _build_plastic_container(s):
    s.box("tub", (0.085, 0.06, 0.03), (0, 0, 0.03))
    s.box("lid", (0.0875, 0.0625, 0.004), (0, 0, 0.064), rgba=(0.2, 0.5, 0.85, 1), surface="")


def _build_letter(s):
    s.box("envelope", (0.12, 0.055, 0.001), (0, 0, 0))


def _build_cell_phone(s):
    s.box("body", (0.0735, 0.0355, 0.0035), (0, 0, 0))
    s.box("screen", (0.07, 0.032, 0.0005), (0, 0, 0.004))


def _build_book(s):
    s.box("pages", (0.113, 0.075, 0.013), (0.002, 0, 0), rgba=(0.95, 0.93, 0.85, 1))
    s.box("cover_front", (0.115, 0.0775, 0.001), (0, 0, 0.014))
    s.box("cover_back", (0.115, 0.0775, 0.001), (0, 0, -0.014))
    s.box("spine", (0.001, 0.0775, 0.015), (-0.114, 0, 0))


def _build_toothbrush(s):
    s.capsule("handle", (-0.09, 0, 0), (0.035, 0, 0.0), 0.0065)
    s.box("neck", (0.012, 0.004, 0.003), (0.05, 0, 0.0))
    s.box("head", (0.0135, 0.0055, 0.0025), (0.075, 0, 0.0))
    s.box("bristles", (0.012, 0.005, 0.005), (0.075, 0, 0.0075), rgba=(0.9, 0.95, 1.0, 1))


def _build_hand_sanitizer(s):
    s.box("bottle", (0.0275, 0.0175, 0.055), (0, 0, 0.055))
    s.cyl("cap", 0.012, 0.0125, (0, 0, 0.1225), rgba=(0.9, 0.9, 0.9, 1), surface="")


def _build_banana(s):
    # YCB 011: a plastic banana ~19 cm along its chord, lying on its side: five capsules on an
    # arc of radius 0.16 m, thicker in the middle, plus the stem.
    R, span, radii = 0.16, math.radians(66), (0.012, 0.016, 0.0175, 0.016, 0.012)
    pts = [(R * math.sin(a), R - R * math.cos(a), 0) for a in np.linspace(-span / 2, span / 2, 6)]
    for i in range(5):
        s.capsule(f"seg{i}", pts[i], pts[i + 1], radii[i])
    end = np.asarray(pts[-1])
    s.capsule("stem", end, end + (0.012, 0.006, 0), 0.005, rgba=(0.35, 0.3, 0.1, 1))


def _build_mayo_bottle(s):
    # A toy squeeze bottle: stadium cross-section 68 x 38 mm, 10 cm tall, with its cap.
    s.box("body", (0.015, 0.019, 0.05), (0, 0, 0.05))
    for side, x in (("left", -0.015), ("right", 0.015)):
        # 1 mm short of the bottom: the box alone stands on the table (fewer contacts).
        s.cyl(f"body_{side}", 0.019, 0.0495, (x, 0, 0.0505))
    s.cyl("cap", 0.016, 0.015, (0, 0, 0.115), rgba=(0.15, 0.35, 0.75, 1))


def _build_cereal_box(s):
    s.box("box", (0.095, 0.0325, 0.135), (0, 0, 0))


def _build_clutter_can(s):
    s.cyl("can", 0.033, 0.061, (0, 0, 0))


def _build_clutter_block(s):
    s.box("block", (0.025, 0.025, 0.025), (0, 0, 0))


def _build_clutter_sponge(s):
    s.box("sponge", (0.045, 0.03, 0.012), (0, 0, 0), rgba=(0.95, 0.85, 0.2, 1))
    s.box("scourer", (0.045, 0.03, 0.003), (0, 0, 0.015), rgba=(0.1, 0.45, 0.15, 1))


_BUILDERS = {k[len("_build_"):]: v for k, v in globals().items() if k.startswith("_build_")}


def _g(point, approach, closing):
    return OracleGrasp(tuple(point), tuple(approach), tuple(closing))


DOWN, X, Y, Z = (0, 0, -1), (1, 0, 0), (0, 1, 0), (0, 0, 1)
MINUS_X, MINUS_Y = (-1, 0, 0), (0, -1, 0)


def _spec(name, group, mass, extents, rgba, modelled_as, *, dark=False, shiny=False, deformable=False,
          grips=("side",), grasp=None):
    return ObjectSpec(name=name, group=group, mass=mass, extents=extents, dark=dark, shiny=shiny,
                      deformable=deformable, modelled_as=modelled_as, rgba=rgba, grips=grips,
                      oracle_grasp=grasp)


_LIST = [
    # Household-A
    _spec("newspaper", "household_a", 0.20, (0.38, 0.29, 0.006), (0.85, 0.85, 0.82, 1),
          "3 panels (folded broadsheet) on soft hinges", deformable=True, grips=("end",),
          grasp=_g((0.365, 0, 0), MINUS_X, Z)),
    _spec("medicine_box", "household_a", 0.04, (0.11, 0.06, 0.03), (0.95, 0.95, 0.97, 1),
          "box", grips=("end",), grasp=_g((0.03, 0, 0), DOWN, Y)),
    _spec("mug", "household_a", 0.33, (0.118, 0.082, 0.095), BLACK,
          "16-box hollow wall, disc base, 3-capsule handle", dark=True, shiny=True,
          grips=("palm_up",), grasp=_g((-0.039, 0, 0.075), DOWN, X)),
    _spec("plate", "household_a", 0.50, (0.262, 0.262, 0.022), WHITE,
          "disc base, 24-box sloped rim, 24-box flat lip", shiny=True, grips=("end", "palm_up"),
          grasp=_g((0.129, 0, 0.0175), MINUS_X, Z)),
    _spec("toothpaste", "household_a", 0.12, (0.19, 0.05, 0.025), (0.9, 0.25, 0.25, 1),
          "box tube, crimp, cylinder cap", grips=("end",),
          grasp=_g((0.05, 0, 0), DOWN, Y)),
    _spec("pen", "household_a", 0.012, (0.14, 0.01, 0.0122), BLACK,
          "capsule barrel, box clip", dark=True, grips=("end",),
          grasp=_g((0.05, 0, 0), DOWN, Y)),
    _spec("spoon", "household_a", 0.035, (0.178, 0.04, 0.021), STEEL,
          "ellipsoid bowl, tilted box handle", shiny=True, grips=("end",),
          grasp=_g((0.088, 0, 0.0075), MINUS_Y, (-0.122, 0, 0.993))),
    _spec("remote", "household_a", 0.12, (0.19, 0.05, 0.0235), BLACK,
          "box with buttons", dark=True, grips=("end",),
          grasp=_g((0.05, 0, 0), DOWN, Y)),
    _spec("scissors", "household_a", 0.08, (0.192, 0.078, 0.006), STEEL,
          "2 box blades, 16-capsule finger rings, pivot", shiny=True, grips=("end",),
          grasp=_g((0.05, 0, 0), DOWN, Y)),
    _spec("hand_towel", "household_a", 0.10, (0.50, 0.30, 0.004), (0.35, 0.55, 0.8, 1),
          "6 panels on soft fold + twist hinges", deformable=True, grips=("end",),
          grasp=_g((0.485, 0, 0), MINUS_X, Z)),
    # Household-B
    _spec("disposable_bottle", "household_b", 0.52, (0.065, 0.065, 0.214), (0.75, 0.85, 0.95, 1),
          "cylinders: body, shoulder, neck, cap", shiny=True, grips=("side",),
          grasp=_g((0, 0, 0.2), DOWN, X)),
    _spec("dish_bowl", "household_b", 0.30, (0.155, 0.155, 0.066), (0.9, 0.88, 0.8, 1),
          "disc foot, 2 rings of 20 boxes (hollow wall)", shiny=True, grips=("palm_up",),
          grasp=_g((-0.0665, 0, 0.05), DOWN, X)),
    _spec("credit_card", "household_b", 0.005, (0.0856, 0.054, 0.00076), (0.15, 0.35, 0.65, 1),
          "box 0.76 mm thick", grips=("end",),
          grasp=_g((0.036, 0, 0), MINUS_X, Z)),
    _spec("fork", "household_b", 0.045, (0.192, 0.025, 0.0125), STEEL,
          "box handle, head and 4 tines", shiny=True, grips=("end",),
          grasp=_g((0.075, 0, 0.0045), MINUS_Y, (-0.087, 0, 0.996))),
    _spec("table_knife", "household_b", 0.08, (0.22, 0.021, 0.01), STEEL,
          "box handle (dark), thin box blade (shiny)", shiny=True, grips=("end",),
          grasp=_g((0.06, 0, 0), DOWN, Y)),
    _spec("pump_bottle", "household_b", 0.35, (0.082, 0.07, 0.195), (0.55, 0.75, 0.55, 1),
          "cylinder body, collar, stem, box head, nozzle", grips=("palm_up",),
          grasp=_g((0, 0.005, 0.07), MINUS_Y, X)),
    _spec("plastic_container", "household_b", 0.15, (0.175, 0.125, 0.068), (0.92, 0.94, 0.95, 1),
          "box tub with lid", shiny=True, grips=("end",),
          grasp=_g((0.07, 0, 0.034), MINUS_X, Z)),
    _spec("letter", "household_b", 0.015, (0.24, 0.11, 0.002), (0.97, 0.96, 0.92, 1),
          "box 2 mm thick", grips=("end",), grasp=_g((0.1, 0, 0), MINUS_X, Z)),
    _spec("cell_phone", "household_b", 0.17, (0.147, 0.071, 0.008), BLACK,
          "box body, glass screen box", dark=True, shiny=True, grips=("end",),
          grasp=_g((0.05, 0, 0.0005), MINUS_X, Z)),
    _spec("book", "household_b", 0.40, (0.23, 0.155, 0.03), (0.6, 0.15, 0.15, 1),
          "boxes: pages, covers, spine", grips=("end",),
          grasp=_g((0.098, 0, 0), MINUS_X, Z)),
    _spec("toothbrush", "household_b", 0.02, (0.185, 0.013, 0.019), (0.2, 0.7, 0.6, 1),
          "capsule handle, box head, bristles", grips=("end",),
          grasp=_g((0.02, 0, 0), DOWN, Y)),
    _spec("magazine", "household_b", 0.25, (0.275, 0.21, 0.005), (0.8, 0.5, 0.3, 1),
          "3 panels on stiffer hinges", deformable=True, grips=("end",),
          grasp=_g((0.26, 0, 0), MINUS_X, Z)),
    _spec("hand_sanitizer", "household_b", 0.12, (0.055, 0.035, 0.135), (0.7, 0.85, 0.95, 1),
          "box bottle, cylinder cap", shiny=True, grips=("palm_up",),
          grasp=_g((0.006, 0, 0.05), MINUS_X, Y)),
    _spec("small_pillow", "household_b", 0.25, (0.47, 0.25, 0.10), (0.75, 0.6, 0.8, 1),
          "3 boxes on soft hinges, compliant contact", deformable=True, grips=("palm_up",),
          grasp=_g((0.22, 0, 0.04), MINUS_X, Z)),
    _spec("t_shirt", "household_b", 0.16, (0.56, 0.36, 0.008), (0.85, 0.2, 0.2, 1),
          "4 torso panels + sleeve flap on soft hinges", deformable=True, grips=("end",),
          grasp=_g((0.545, 0, 0), MINUS_X, Z)),
    # The systematic evaluation
    _spec("banana", "systematic", 0.066, (0.203, 0.054, 0.035), (0.95, 0.85, 0.25, 1),
          "5 capsules on an arc, stem", grips=("end",),
          grasp=_g((0.055, 0.009, 0), DOWN, Y)),
    _spec("mayo_bottle", "systematic", 0.06, (0.068, 0.038, 0.13), (0.95, 0.93, 0.85, 1),
          "box + 2 cylinders (stadium body), cap", grips=("pinch_top",),
          grasp=_g((0.006, 0, 0.05), MINUS_X, Y)),
    _spec("cereal_box", "systematic", 0.15, (0.19, 0.065, 0.27), (0.85, 0.55, 0.15, 1),
          "box", grips=("side",), grasp=_g((0, 0, 0.115), DOWN, Y)),
    # Clutter for the bin
    _spec("clutter_can", "clutter", 0.015, (0.066, 0.066, 0.122), (0.8, 0.8, 0.82, 1),
          "cylinder (empty can)", shiny=True, grasp=_g((0.004, 0, 0), MINUS_X, Y)),
    _spec("clutter_block", "clutter", 0.08, (0.05, 0.05, 0.05), (0.7, 0.5, 0.3, 1),
          "box (wooden block)", grasp=_g((0, 0, 0.01), DOWN, Y)),
    _spec("clutter_sponge", "clutter", 0.012, (0.09, 0.06, 0.03), (0.95, 0.85, 0.2, 1),
          "2 boxes (sponge, scourer)", grasp=_g((0, 0, 0), DOWN, Y)),
]

OBJECTS: dict[str, ObjectSpec] = {o.name: o for o in _LIST}
HOUSEHOLD_A = tuple(o.name for o in _LIST if o.group == "household_a")
HOUSEHOLD_B = tuple(o.name for o in _LIST if o.group == "household_b")
SYSTEMATIC = ("banana", "mayo_bottle", "cereal_box")
PAPER_OBJECTS = HOUSEHOLD_A + HOUSEHOLD_B + SYSTEMATIC
# What the bin can hold: the clutter-only objects and a few small household ones.
CLUTTER = tuple(o.name for o in _LIST if o.group == "clutter") + (
    "medicine_box", "toothpaste", "remote", "pen", "plastic_container", "toothbrush", "mug")


def get_object(name: str) -> ObjectSpec:
    try:
        return OBJECTS[name]
    except KeyError:
        raise ObjectLoadError(
            f"unknown object {name!r}; known objects: {', '.join(sorted(OBJECTS))}; "
            "or pass --object PATH.obj/.stl with a mass for your own mesh") from None


# ---------------------------------------------------------------------------------------------
# User meshes


def _read_obj(path: Path) -> tuple[np.ndarray, np.ndarray]:
    verts, faces = [], []
    for line in path.read_text(errors="replace").splitlines():
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "v":
            verts.append([float(v) for v in parts[1:4]])
        elif parts[0] == "f":
            idx = [int(p.split("/")[0]) for p in parts[1:]]
            idx = [i - 1 if i > 0 else len(verts) + i for i in idx]
            faces.extend([idx[0], idx[k], idx[k + 1]] for k in range(1, len(idx) - 1))
    return np.asarray(verts, float), np.asarray(faces, np.int64)


def _read_stl(path: Path) -> tuple[np.ndarray, np.ndarray]:
    data = path.read_bytes()
    if len(data) >= 84:
        n = struct.unpack_from("<I", data, 80)[0]
        if 84 + 50 * n == len(data):
            rec = np.frombuffer(data, dtype=np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")]),
                                count=n, offset=84)
            tri = rec["v"].reshape(-1, 3).astype(float)
            return tri, np.arange(len(tri)).reshape(-1, 3)
    text = data.decode("ascii", errors="replace")
    tri = [[float(v) for v in line.split()[1:4]] for line in text.splitlines() if line.strip().startswith("vertex")]
    tri = np.asarray(tri, float)
    return tri, np.arange(len(tri) // 3 * 3).reshape(-1, 3)


@functools.lru_cache(maxsize=8)
def _load_mesh(path: str, mtime: float) -> tuple[np.ndarray, np.ndarray]:
    p = Path(path)
    try:
        if p.suffix.lower() == ".obj":
            v, f = _read_obj(p)
        elif p.suffix.lower() == ".stl":
            v, f = _read_stl(p)
        else:
            raise ObjectLoadError(f"mesh {p}: only .obj and .stl files are supported, not {p.suffix!r}")
    except (OSError, ValueError, IndexError, struct.error) as exc:
        raise ObjectLoadError(f"mesh {p} could not be read ({exc}); give an OBJ or STL file in metres") from None
    if len(v) < 4 or len(f) < 4 or not np.all(np.isfinite(v)) or (len(f) and f.max() >= len(v)):
        raise ObjectLoadError(f"mesh {p} has no usable triangles (vertices {len(v)}, faces {len(f)}); "
                              "give a closed OBJ or STL surface in metres")
    size = np.ptp(v, axis=0)
    if size.max() > 2.0 or size.max() < 0.005:
        raise ObjectLoadError(f"mesh {p} is {size.round(4).tolist()} m across: is it in metres? "
                              "Scale it to metres (a handover object is 5 mm to 2 m across)")
    return v, f


def _mesh(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    p = Path(path)
    if not p.is_file():
        raise ObjectLoadError(f"mesh file {p} does not exist; pass the path of an OBJ or STL file in metres")
    return _load_mesh(str(p.resolve()), p.stat().st_mtime)


def mesh_object_spec(path: str | Path, mass: float) -> ObjectSpec:
    """A user's object from an OBJ/STL mesh in metres; its collision shape is the convex hull."""
    if not (0.001 <= mass <= 10.0):
        raise ObjectLoadError(f"mass {mass} kg for {path} is not between 0.001 and 10 kg")
    v, _ = _mesh(path)
    ext = np.ptp(v, axis=0)
    # A top grasp across the thinner horizontal side, 1 cm below the top.
    closing = Y if ext[1] <= ext[0] else X
    return ObjectSpec(name=Path(path).stem, group="user", mass=float(mass), extents=tuple(float(e) for e in ext),
                      dark=False, shiny=False, deformable=False, modelled_as="user mesh, convex hull",
                      rgba=(0.6, 0.6, 0.65, 1), grips=("palm_up",),
                      oracle_grasp=_g((0, 0, ext[2] / 2 - 0.01), DOWN, closing), shape="mesh",
                      mesh_path=str(Path(path).resolve()))


# ---------------------------------------------------------------------------------------------
# Emission into an MjSpec


def _shape_of(obj: ObjectSpec) -> _Shape:
    s = _Shape(obj.rgba)
    if obj.mesh_path is not None:
        v, f = _mesh(obj.mesh_path)
        s.mesh("mesh", v - (v.min(0) + v.max(0)) / 2, f)
    else:
        key = obj.shape or obj.name
        if key not in _BUILDERS:
            raise ObjectLoadError(f"object {obj.name!r} has no builder {key!r}; known: {sorted(_BUILDERS)}")
        _BUILDERS[key](s)
    s.centre()
    return s


def object_aabb(obj: ObjectSpec) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) of the built geometry in the object frame at rest (for checks and placement)."""
    return _shape_of(obj).aabb()


def add_object(spec: mujoco.MjSpec, parent: mujoco.MjsBody, obj: ObjectSpec, name: str = "object",
               rng: np.random.Generator | None = None, pos=(0.0, 0.0, 0.0), quat=(1.0, 0.0, 0.0, 0.0),
               free: bool = True) -> ObjectHandle:
    """Add `obj` under `parent` as body `name` (with a free joint unless free=False).

    rng, when given, varies the colours slightly (a few percent) so clutter does not look cloned;
    it never changes which surfaces are dark or shiny.
    """
    s = _shape_of(obj)
    tint = 1.0 if rng is None else float(rng.uniform(0.92, 1.08))
    root = parent.add_body(name=name, pos=list(pos), quat=list(quat))
    joint = None
    if free:
        joint = f"{name}/free"
        root.add_freejoint(name=joint)
    mj_bodies = [root]
    body_names = [name]
    for b in s.bodies[1:]:
        par = mj_bodies[b.parent]
        rel = b.pos - s.bodies[b.parent].pos
        child = par.add_body(name=f"{name}/{b.name}", pos=rel.tolist())
        for k, (axis, stiffness, damping, rng_deg) in enumerate(b.joints):
            j = child.add_joint(name=f"{name}/{b.name}_hinge{k}", type=mujoco.mjtJoint.mjJNT_HINGE, axis=list(axis))
            j.stiffness[0] = stiffness
            j.damping[0] = damping
            j.armature = 1e-5
            # Joint ranges are read in the spec's angle unit (MjSpec defaults to degrees).
            limit = rng_deg if spec.compiler.degree else math.radians(rng_deg)
            j.range = [-limit, limit]
            j.limited = mujoco.mjtLimited.mjLIMITED_TRUE
        mj_bodies.append(child)
        body_names.append(f"{name}/{b.name}")

    total_volume = sum(g.volume for g in s.geoms)
    geoms, dark, shiny = [], [], []
    for g in s.geoms:
        body = mj_bodies[g.body]
        gname = f"{name}/{g.name}"
        rgba = list(g.rgba)
        rgba[:3] = [min(1.0, c * tint) for c in rgba[:3]]
        kwargs = dict(name=gname, type=g.kind, pos=(g.pos - s.bodies[g.body].pos).tolist(),
                      quat=matrix_to_quat(g.rot).tolist(), rgba=rgba,
                      contype=OBJECT_CONTYPE, conaffinity=OBJECT_CONAFFINITY)
        if g.kind == mujoco.mjtGeom.mjGEOM_MESH:
            mesh = spec.add_mesh(name=f"{gname}_mesh")
            mesh.uservert = g.vertices.astype(np.float32).ravel().tolist()
            mesh.userface = g.faces.astype(np.int32).ravel().tolist()
            mesh.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_CONVEX
            kwargs["meshname"] = mesh.name
        else:
            size = list(g.size) + [0.0] * (3 - len(g.size))
            kwargs["size"] = size
        geom = body.add_geom(**kwargs)
        geom.mass = obj.mass * g.volume / total_volume
        for key, value in (g.contact or STIFF_CONTACT).items():
            if key == "solimp":
                value = list(value) + [0.5, 2.0][: 5 - len(value)]
            setattr(geom, key, list(value) if isinstance(value, tuple) else value)
        geoms.append(gname)
        surface = g.surface if g.surface is not None else ("dark" if obj.dark else "shiny" if obj.shiny else "")
        if surface == "dark" or (g.surface is None and obj.dark):
            dark.append(gname)
        if surface == "shiny" or (g.surface is None and obj.shiny):
            shiny.append(gname)
    oracle_body, oracle_in_body = name, None
    if obj.oracle_grasp is not None:
        k = _body_containing(s, np.asarray(obj.oracle_grasp.point))
        oracle_body = body_names[k]
        oracle_in_body = make_transform(np.eye(3), -s.bodies[k].pos) @ oracle_grasp_pose(obj)
    return ObjectHandle(name=name, root_body=name, bodies=tuple(body_names), geoms=tuple(geoms),
                        joint=joint, dark_geoms=tuple(dark), shiny_geoms=tuple(shiny),
                        spec=obj, oracle_body=oracle_body, oracle_in_body=oracle_in_body)


def _body_containing(s: _Shape, point: np.ndarray) -> int:
    """Index of the body whose geom bounding box is nearest to `point` (inside it: distance 0)."""
    best, best_d = 0, np.inf
    for g in s.geoms:
        c, h = _geom_aabb(g)
        dist = np.linalg.norm(np.maximum(np.abs(point - c) - h, 0))
        if dist < best_d - 1e-9:
            best, best_d = g.body, dist
    return best


def _grasps_in_object_frame() -> None:
    """The oracle grasps above are written in each builder's drawing frame; move them into the
    object frame (bounding-box centre) once, at import."""
    for key, obj in list(OBJECTS.items()):
        s = _Shape(obj.rgba)
        _BUILDERS[obj.shape or obj.name](s)
        lo, hi = s.aabb()
        c = (lo + hi) / 2
        g = obj.oracle_grasp
        point = tuple(float(v) for v in np.asarray(g.point) - c)
        OBJECTS[key] = dataclasses.replace(obj, oracle_grasp=dataclasses.replace(g, point=point))


_grasps_in_object_frame()
