"""The Franka Hand: the one definition of the gripper shared by grasping, planner, control and sim.

Convention (DESIGN.md): a grasp pose is the pose (4, 4) of frame `hand` in `base` at the moment
the fingers close. In the hand frame the gripper approaches along +z and the fingers close along
y; the hand frame is the flange turned -45 degrees about z, and `tcp` (between the finger pads)
is HAND_TCP_OFFSET along the hand's z. These are Franka's own axes, so a grasp pose is directly
an IK target for frame "hand" (common/robot/ik.py).

6-DOF GraspNet (and ACRONYM) put the fingers along x with the origin at the gripper base, which
is our hand frame turned about z by 90 degrees: `graspnet_to_ours` / `ours_to_graspnet` are the
only place that turn happens, and `control_points` gives GraspNet's six Panda control points
already expressed in our frame, so networks trained on theirs can be fed ours.

Geometry (metres, hand frame): the palm is a box from the flange face up to where the fingers
start; each finger is a box FINGER_WIDTH (x) by FINGER_THICKNESS (y) by FINGER_LENGTH (z) whose
inner face is at y = +-width/2; panda.xml uses the same boxes (its left_pad / right_pad geoms
are the fingers), and the tests keep the two equal. All functions take one pose (4, 4) or a
batch (N, 4, 4) and return results with the same leading shape.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "HAND_TCP_OFFSET",
    "FLANGE_TO_HAND_YAW",
    "MAX_WIDTH",
    "FINGER_BASE_Z",
    "FINGER_LENGTH",
    "FINGER_WIDTH",
    "FINGER_THICKNESS",
    "PALM_CENTER",
    "PALM_HALF_EXTENTS",
    "GRASPNET_CONTROL_POINTS",
    "CONTROL_POINTS",
    "HandBox",
    "gripper_boxes",
    "closing_region",
    "points_in_closing_region",
    "PINCH_STRAY_POINTS",
    "pinches",
    "in_palm_footprint",
    "gripper_collision",
    "gripper_min_distance",
    "control_points",
    "grasp_to_tcp",
    "tcp_to_grasp",
    "standoff",
    "flip_about_z",
    "graspnet_to_ours",
    "ours_to_graspnet",
]

HAND_TCP_OFFSET = 0.1034  # tcp along the hand's z (Franka: 0.1034 m beyond the flange)
FLANGE_TO_HAND_YAW = -np.pi / 4  # the hand is the flange turned -45 deg about z
MAX_WIDTH = 0.08  # m, opening between the finger pads, two fingers of 0..0.04 m each
FINGER_BASE_Z = 0.0584  # finger frames (and the bottom of the finger boxes) on the hand's z
FINGER_LENGTH = 0.054  # along z: fingertips at FINGER_BASE_Z + FINGER_LENGTH = 0.1124
FINGER_WIDTH = 0.022  # along x (HandoverSim's pad region: +-11 mm)
FINGER_THICKNESS = 0.018  # along y, outward from the inner face (pad region +-9 mm about its centre)
PALM_CENTER = np.array([0.0, 0.0, FINGER_BASE_Z / 2])
PALM_HALF_EXTENTS = np.array([0.03, 0.1, FINGER_BASE_Z / 2])

# 6-DOF GraspNet's Panda control points in their gripper frame (fingers along x): two at the
# base, then finger midpoints and fingertips (Mousavian et al. 2019; REFERENCES.md).
GRASPNET_CONTROL_POINTS = np.array([
    [0.0, 0.0, 0.0],
    [0.0, 0.0, 0.0],
    [0.05269, -6e-5, 0.07527],
    [-0.05269, 6e-5, 0.07527],
    [0.05269, -6e-5, 0.10527],
    [-0.05269, 6e-5, 0.10527],
])
GRASPNET_CONTROL_POINTS.setflags(write=False)

_RZ90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # RotZ(+90 deg)
# T_ours = T_theirs @ RotZ(+90): a point p fixed to the gripper has p_ours = RotZ(-90) p_theirs.
CONTROL_POINTS = GRASPNET_CONTROL_POINTS @ _RZ90  # row-vector form of RotZ(90)^T p
CONTROL_POINTS.setflags(write=False)


@dataclass(frozen=True, eq=False)
class HandBox:
    """An axis-aligned box in the hand frame: centre (3,) and half extents (3,)."""

    name: str
    center: np.ndarray
    half_extents: np.ndarray


def _check_width(width: float) -> float:
    if not 0.0 <= width <= MAX_WIDTH + 1e-9:
        raise ValueError(f"gripper width must be in [0, {MAX_WIDTH}] m, got {width}")
    return float(width)


def gripper_boxes(width: float = MAX_WIDTH) -> tuple[HandBox, HandBox, HandBox]:
    """Palm, left finger (+y) and right finger (-y) as boxes in the hand frame at `width`."""
    width = _check_width(width)
    z = FINGER_BASE_Z + FINGER_LENGTH / 2
    finger_half = np.array([FINGER_WIDTH / 2, FINGER_THICKNESS / 2, FINGER_LENGTH / 2])
    y = width / 2 + FINGER_THICKNESS / 2
    return (
        HandBox("palm", PALM_CENTER.copy(), PALM_HALF_EXTENTS.copy()),
        HandBox("left_finger", np.array([0.0, y, z]), finger_half),
        HandBox("right_finger", np.array([0.0, -y, z]), finger_half.copy()),
    )


def closing_region(width: float = MAX_WIDTH) -> HandBox:
    """The volume swept by the finger pads as they close from `width`, as a box in the hand frame.

    A grasp holds an object when object points lie in it; its pose in base is the grasp pose
    itself (the box is axis-aligned in the hand frame).
    """
    width = _check_width(width)
    return HandBox(
        "closing_region",
        np.array([0.0, 0.0, FINGER_BASE_Z + FINGER_LENGTH / 2]),
        np.array([FINGER_WIDTH / 2, width / 2, FINGER_LENGTH / 2]),
    )


# ------------------------------------------------------------------------------ pose helpers


def _as_poses(T: np.ndarray) -> tuple[np.ndarray, bool]:
    T = np.asarray(T, dtype=np.float64)
    if T.shape == (4, 4):
        return T[None], True
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"expected a pose (4, 4) or poses (N, 4, 4), got {T.shape}")
    return T, False


def _local_transform(R: np.ndarray | None = None, t: np.ndarray | None = None) -> np.ndarray:
    M = np.eye(4)
    if R is not None:
        M[:3, :3] = R
    if t is not None:
        M[:3, 3] = t
    return M


def _right_multiply(T: np.ndarray, M: np.ndarray) -> np.ndarray:
    poses, single = _as_poses(T)
    out = poses @ M
    return out[0] if single else out


def grasp_to_tcp(grasps: np.ndarray) -> np.ndarray:
    """Pose of `tcp` for grasp poses of `hand`: HAND_TCP_OFFSET further along the approach."""
    return _right_multiply(grasps, _local_transform(t=[0.0, 0.0, HAND_TCP_OFFSET]))


def tcp_to_grasp(tcp_poses: np.ndarray) -> np.ndarray:
    """Inverse of grasp_to_tcp."""
    return _right_multiply(tcp_poses, _local_transform(t=[0.0, 0.0, -HAND_TCP_OFFSET]))


def standoff(grasps: np.ndarray, distance: float) -> np.ndarray:
    """Grasp poses moved back by `distance` metres along their approach axis (-z of the hand)."""
    return _right_multiply(grasps, _local_transform(t=[0.0, 0.0, -float(distance)]))


def flip_about_z(grasps: np.ndarray) -> np.ndarray:
    """The same grasp with the fingers swapped: turned 180 degrees about the approach axis."""
    return _right_multiply(grasps, _local_transform(R=np.diag([-1.0, -1.0, 1.0])))


def graspnet_to_ours(T: np.ndarray) -> np.ndarray:
    """A 6-DOF GraspNet / ACRONYM gripper pose (fingers along x) as our hand pose (fingers along y)."""
    return _right_multiply(T, _local_transform(R=_RZ90))


def ours_to_graspnet(T: np.ndarray) -> np.ndarray:
    """Inverse of graspnet_to_ours."""
    return _right_multiply(T, _local_transform(R=_RZ90.T))


def control_points(grasps: np.ndarray) -> np.ndarray:
    """GraspNet's six Panda control points (N, 6, 3) in base for grasp poses (N, 4, 4) ((6, 3) for one)."""
    poses, single = _as_poses(grasps)
    pts = CONTROL_POINTS @ poses[:, :3, :3].transpose(0, 2, 1) + poses[:, None, :3, 3]
    return pts[0] if single else pts


# ------------------------------------------------------------------------------ point queries


def _points_in_hand(poses: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points (P, 3) in base expressed in each hand frame, as coordinate arrays x, y, z (N, P).

    One (N, 3) x (3, P) product per axis; float32, because these arrays are large (200 grasps x
    5000 points) and millimetre questions do not need more.
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"expected points of shape (P, 3), got {points.shape}")
    R = poses[:, :3, :3]
    t = poses[:, :3, 3]
    pts_t = points.T.astype(np.float32)
    out = []
    for axis in range(3):
        # x_local = R[:, :, axis] . (p - t)
        column = R[:, :, axis]
        out.append(column.astype(np.float32) @ pts_t - np.einsum("nc,nc->n", column, t).astype(np.float32)[:, None])
    return out[0], out[1], out[2]


def _inside_box(local: tuple[np.ndarray, np.ndarray, np.ndarray], box: HandBox, margin: float) -> np.ndarray:
    inside = None
    for axis in range(3):
        test = np.abs(local[axis] - np.float32(box.center[axis])) <= np.float32(box.half_extents[axis] + margin)
        inside = test if inside is None else inside & test
    return inside


def _box_signed_distance(local: tuple[np.ndarray, np.ndarray, np.ndarray], box: HandBox) -> np.ndarray:
    q = [np.abs(local[a] - np.float32(box.center[a])) - np.float32(box.half_extents[a]) for a in range(3)]
    outside = np.sqrt(sum(np.maximum(qa, 0.0) ** 2 for qa in q))
    inside = np.minimum(np.maximum(np.maximum(q[0], q[1]), q[2]), 0.0)
    return outside + inside


def in_palm_footprint(local: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """(...,) bool: points given in the hand frame (..., 3) lie within the palm's x-y extent grown
    by ``margin``, i.e. the palm meets them if the hand moves far enough along its z."""
    local = np.asarray(local)
    return ((np.abs(local[..., 0]) <= PALM_HALF_EXTENTS[0] + margin)
            & (np.abs(local[..., 1]) <= PALM_HALF_EXTENTS[1] + margin))


def points_in_closing_region(grasps: np.ndarray, points: np.ndarray,
                             width: float = MAX_WIDTH, margin: float = 0.0) -> np.ndarray:
    """(N, P) bool: which points lie between the fingers of each grasp ((P,) for one grasp),
    the region grown by `margin` on every side."""
    poses, single = _as_poses(grasps)
    inside = _inside_box(_points_in_hand(poses, points), closing_region(width), margin)
    return inside[0] if single else inside


# A closing region holding more hand points than this pinches the hand: a stray depth point or two
# (flying pixels at the hand's silhouette) is tolerated. Grasping's hand filter and the planner's
# closing check both count with it.
PINCH_STRAY_POINTS = 2


def pinches(grasps: np.ndarray, points: np.ndarray, margin: float = 0.0,
            width: float = MAX_WIDTH) -> np.ndarray:
    """(N,) bool (a bool for one grasp): more than PINCH_STRAY_POINTS of `points` (the giver's
    hand) lie where the pads close, the closing region grown by `margin`: closing there would
    pinch a thumb or finger beside the object."""
    inside = np.asarray(points_in_closing_region(grasps, points, width, margin))
    return np.count_nonzero(inside, axis=-1) > PINCH_STRAY_POINTS


def points_in_gripper(grasps: np.ndarray, points: np.ndarray, width: float = MAX_WIDTH,
                      margin: float = 0.0) -> np.ndarray:
    """(N, P) bool: which points lie in the palm or a finger (boxes grown by margin) of each
    grasp ((P,) for one grasp)."""
    poses, single = _as_poses(grasps)
    local = _points_in_hand(poses, points)
    hit = np.zeros(local[0].shape, dtype=bool)
    for box in gripper_boxes(width):
        hit |= _inside_box(local, box, margin)
    return hit[0] if single else hit


def gripper_collision(grasps: np.ndarray, points: np.ndarray, width: float = MAX_WIDTH,
                      margin: float = 0.0) -> np.ndarray:
    """(N,) bool: does any point lie in the palm or a finger (boxes grown by margin) of each grasp."""
    return np.asarray(points_in_gripper(grasps, points, width, margin)).any(axis=-1)


def gripper_min_distance(grasps: np.ndarray, points: np.ndarray,
                         width: float = MAX_WIDTH) -> np.ndarray:
    """(N,) clearance: min over points of the signed distance to palm and fingers (< 0 inside).

    +inf where there are no points.
    """
    poses, single = _as_poses(grasps)
    points = np.asarray(points, dtype=np.float64)
    if points.shape[0] == 0:
        result = np.full(poses.shape[0], np.inf)
        return result[0] if single else result
    local = _points_in_hand(poses, points)
    d = None
    for box in gripper_boxes(width):
        db = _box_signed_distance(local, box)
        d = db if d is None else np.minimum(d, db)
    result = d.min(axis=1).astype(np.float64)
    return result[0] if single else result
