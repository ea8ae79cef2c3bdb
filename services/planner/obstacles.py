"""The giver as obstacles, and how far a chosen grasp may be pushed in: the planner's geometry.

Where it sits: `planner.Planner` builds, every tick, the points that the checks keep the arm
clear of (the hand cloud, a sphere of points round the palm and a capsule of the giver's
forearm, since the camera sees neither the far side of the palm nor the forearm behind the
object) and the obstacles it sends to control; when a grasp starts it limits the paper's 5 cm
push along the approach so that the palm stops short of the object and of the giver's palm.
Pure numpy over arrays and messages; nothing here touches the bus.
"""

from __future__ import annotations

import numpy as np

from common import messages as m
from common.geometry import pose_to_matrix
from common.robot.gripper import HAND_TCP_OFFSET
from services.planner.config import PlannerConfig


def subsample(points: np.ndarray, n: int) -> np.ndarray:
    """At most n rows of points, evenly strided (deterministic, keeps the cloud's extent)."""
    points = np.asarray(points)
    if len(points) <= n:
        return points
    idx = np.linspace(0, len(points) - 1, n).round().astype(np.int64)
    return points[idx]


def _push_to(grasp: np.ndarray, pushed: np.ndarray, d: float) -> np.ndarray:
    """The pose ``d`` metres from the grasp toward ``pushed`` (``pushed`` itself when d reaches it)."""
    d_push = float(np.linalg.norm(pushed[:3, 3] - grasp[:3, 3]))
    if d >= d_push:
        return pushed
    out = pushed.copy()
    out[:3, 3] = grasp[:3, 3] + (pushed[:3, 3] - grasp[:3, 3]) * (d / d_push)
    return out


def palm_points(palm: np.ndarray, radius_m: float, n: int = 64) -> np.ndarray:
    """(n, 3) float32 points on a sphere of ``radius_m`` about the palm keypoint, spread evenly
    (a Fibonacci lattice): the giver's palm, which holds the object from behind and which the
    camera mostly does not see (seen: a pad met the palm on the cereal box's far face twice in
    one evaluation)."""
    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n
    r = np.sqrt(1.0 - z * z)
    phi = k * np.pi * (3.0 - np.sqrt(5.0))
    unit = np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)
    return (np.asarray(palm, float)[:3, 3] + radius_m * unit).astype(np.float32)


def elbow_direction(clouds: m.HandObjectClouds, min_baseline_m: float = 0.12) -> np.ndarray | None:
    """(3,) unit vector from the tracked elbow to the palm keypoint, or None where the clouds
    carry no elbow or it lies within ``min_baseline_m`` of the palm (a tracking error: the
    forearm is 20-30 cm long)."""
    if clouds.elbow is None:
        return None
    x = np.asarray(clouds.palm.position, float) - np.asarray(clouds.elbow, float)
    n = float(np.linalg.norm(x))
    return x / n if n >= min_baseline_m else None


def forearm_frame(clouds: m.HandObjectClouds) -> np.ndarray:
    """(4, 4) the palm pose with its x along the forearm: `elbow_direction` where there is one,
    else the palm frame's own x (wrist to palm: the same line, from keypoints 6 cm apart). The y
    and z axes are made orthogonal to that x; `forearm_points` and the turn detector use x only."""
    T = pose_to_matrix(clouds.palm)
    x = elbow_direction(clouds)
    if x is None:
        return T
    z = T[:3, 2] - (T[:3, 2] @ x) * x
    if float(np.linalg.norm(z)) < 1e-6:
        z = np.cross(x, [0.0, 0.0, 1.0] if abs(x[2]) < 0.9 else [1.0, 0.0, 0.0])
    z /= np.linalg.norm(z)
    out = T.copy()
    out[:3, 0], out[:3, 1], out[:3, 2] = x, np.cross(z, x), z
    return out


def giver_arm_points(clouds: m.HandObjectClouds, cfg: PlannerConfig,
                     earlier: list[np.ndarray] | tuple = ()) -> np.ndarray:
    """The giver's unseen parts: the palm sphere (`palm_points`, when ``palm_radius_m`` > 0), and
    the forearm cylinders (`forearm_points`) behind this frame's palm (along `forearm_frame`) and
    behind each of the ``earlier`` such frames (4, 4) whose forearm direction differs by
    ``forearm_history_deg`` from the ones already taken (when ``forearm_radius_m`` > 0)."""
    palm_T = forearm_frame(clouds)
    palm = palm_points(palm_T, cfg.palm_radius_m) if cfg.palm_radius_m > 0 else np.zeros((0, 3), np.float32)
    if cfg.forearm_radius_m <= 0:
        return palm
    palms = [palm_T]
    cos_min = np.cos(np.radians(cfg.forearm_history_deg))
    for T in reversed(list(earlier)):
        if all(float(T[:3, 0] @ P[:3, 0]) < cos_min for P in palms):
            palms.append(T)
    return np.concatenate([palm] + [forearm_points(T, cfg.forearm_from_m, cfg.forearm_to_m, cfg.forearm_radius_m)
                                    for T in palms])


def check_points(clouds: m.HandObjectClouds, cfg: PlannerConfig, arm: np.ndarray | None = None) -> np.ndarray:
    """What the candidate checks keep their clearances from: the hand points (downsampled to
    ``max_check_points``) and the giver's forearm. One function, so that every user of the checks
    (the planner, the benchmark's feasibility oracle) sees the same giver."""
    arm = giver_arm_points(clouds, cfg) if arm is None else arm
    return np.concatenate([subsample(np.asarray(clouds.hand_points), cfg.max_check_points), arm])


def with_object_obstacles(obstacles: np.ndarray, object_points: np.ndarray, target: np.ndarray,
                          T_hand: np.ndarray | None, n: int, until_m: float) -> np.ndarray:
    """The obstacles for control on the way to a standoff or the clear pose: the hand's, and up to
    ``n`` object points while the tcp is farther than ``until_m`` from the target's tcp.

    The checks keep the standoff and the joint path clear of the giver; control's motion policy
    moves in task space, not along that joint path, and on the way it can sweep the gripper
    through the object (seen: the palm met a held cereal box's corner and the giver let go).
    Near the standoff the object goes out of the set again: the grasp's approach corridor is
    free of it by construction, and its repulsion there would hold the gripper off the target."""
    if n <= 0 or not len(object_points):
        return obstacles
    if T_hand is not None:
        off = HAND_TCP_OFFSET * (np.asarray(target)[:3, 2] - T_hand[:3, 2])
        if float(np.linalg.norm(np.asarray(target)[:3, 3] - T_hand[:3, 3] + off)) <= until_m:
            return obstacles
    return np.concatenate([obstacles, subsample(object_points, n).astype(np.float32, copy=False)])


def forearm_points(palm: np.ndarray, from_m: float, to_m: float, radius_m: float, step_m: float = 0.02,
                   per_ring: int = 8) -> np.ndarray:
    """(N, 3) float32 points on a cylinder standing in for the giver's forearm, from the palm pose.

    The camera crop (20 cm around the palm) leaves out most of the forearm, and a sleeve is no
    hand to the segmentation, yet the arm is what the robot passes over and beside (seen: the
    robot's palm brushing a sleeve while it tracked the object). The palm frame's x runs from the
    wrist to the palm keypoint (perception's `palm_frame`), so the forearm lies along -x, from
    ``from_m`` to ``to_m`` behind the palm keypoint. Rings of ``per_ring`` points every
    ``step_m`` on the surface of radius ``radius_m``: the checks keep their clearances from it.
    """
    axis = -np.asarray(palm[:3, 0], float)
    axis /= max(float(np.linalg.norm(axis)), 1e-12)
    u = np.cross(axis, [0.0, 0.0, 1.0] if abs(axis[2]) < 0.9 else [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    d = np.arange(from_m, to_m + 1e-9, step_m)
    a = np.linspace(0.0, 2 * np.pi, per_ring, endpoint=False)
    ring = radius_m * (np.cos(a)[:, None] * u + np.sin(a)[:, None] * v)  # (R, 3)
    pts = palm[:3, 3] + d[:, None, None] * axis + ring[None]  # (D, R, 3)
    return pts.reshape(-1, 3).astype(np.float32)


def limit_push(grasp: np.ndarray, pushed: np.ndarray, object_points: np.ndarray, margin_m: float,
               max_backoff_m: float = 0.0, min_pad_overlap_m: float = 0.015) -> np.ndarray:
    """The pushed grasp pose, pulled back so the gripper's palm stops ``margin_m`` short of the object.

    The paper pushes 5 cm past the predicted grasp for a firm grasp. Where the object ends less
    than that beyond the fingers' base (a banana standing on the palm, grasped near its top),
    the full push drives the gripper's palm into the object: the giver (HandoverSim's rule)
    lets go on 0.1 s of such contact while the fingers are still open, and the object falls.
    Object points in front of the palm's face count (|x| and |y| within its extent plus the
    margin: an object end offset from the fingers still meets the palm), the third nearest of
    them (two stray depth points tolerated).

    Where even the grasp pose leaves the palm nearer than the margin (a sheet or a book grasped
    deep: seen in 8 of 11 household drops, the palm met the object 0.1 s before the fingers
    closed), the pose backs off along its z by up to ``max_backoff_m``, as long as the fingertips
    still overlap the object points between the pads by ``min_pad_overlap_m``. The result lies
    on the checked line (standoff -> grasp -> pushed), so no new check is needed.
    """
    from common.robot import gripper as gr

    pts = np.asarray(object_points, dtype=np.float64).reshape(-1, 3)
    d_push = float(np.linalg.norm(pushed[:3, 3] - grasp[:3, 3]))
    if not len(pts):
        return pushed
    R, t = grasp[:3, :3], grasp[:3, 3]
    local = (pts - t) @ R  # the points in the grasp's hand frame
    between = gr.in_palm_footprint(local, margin_m)
    ahead = local[between, 2]
    ahead = ahead[ahead > 0.0]
    if not len(ahead):
        return pushed
    # the third nearest point: two stray depth points (sensor noise) do not cancel the push
    nearest = _third_nearest(ahead)
    room = nearest - gr.FINGER_BASE_Z - margin_m  # how far the palm may still advance
    if room >= 0.0 or max_backoff_m <= 0.0:
        return _push_to(grasp, pushed, float(np.clip(room, 0.0, d_push))) if d_push > 0.0 else pushed
    # back off: the object's near end between the pads must stay under the fingertips
    pads = ((np.abs(local[:, 0]) <= gr.FINGER_WIDTH / 2) & (np.abs(local[:, 1]) <= gr.MAX_WIDTH / 2)
            & (local[:, 2] > 0.0))
    if not pads.any():
        return _push_to(grasp, pushed, 0.0) if d_push > 0.0 else pushed
    tip = gr.FINGER_BASE_Z + gr.FINGER_LENGTH
    allowed = tip - min_pad_overlap_m - _third_nearest(local[pads, 2])
    back = float(np.clip(min(-room, max_backoff_m, allowed), 0.0, None))
    out = np.array(grasp, dtype=np.float64, copy=True)
    out[:3, 3] = t - back * R[:, 2]
    return out


def _third_nearest(z: np.ndarray) -> float:
    k = min(2, len(z) - 1)
    return float(np.partition(z, k)[k])


def limit_push_at_fingers(grasp: np.ndarray, pushed: np.ndarray, object_points: np.ndarray,
                          margin_m: float) -> np.ndarray:
    """The pushed grasp pose, pulled back so the open fingertips stop ``margin_m`` short of the
    object points ahead of them.

    `limit_push` keeps the palm off the object; the fingers reach 5.4 cm further and straddle
    the object only where it lies between them. Where object points lie in front of a finger (a
    plate's face beside its rim, a bowl's wall, cloth lying on the palm), the push drives the
    fingertips into it: the giver lets go once both fingers touch, the fingers still open
    (ours: over 719 recorded attempts, the 45 whose pushed pose put seen object points inside a
    finger succeeded 13 % of the time, those clear 73 %). Points already inside a finger at the
    grasp pose (the checks passed it) leave the grasp unpushed. The third nearest point counts
    (two stray depth points tolerated); the result lies on the checked line. Opt-in
    (``push_finger_margin_m``; the runs with it on did not score above the code without it, README).
    """
    from common.robot import gripper as gr

    pts = np.asarray(object_points, dtype=np.float64).reshape(-1, 3)
    d_push = float(np.linalg.norm(pushed[:3, 3] - grasp[:3, 3]))
    if not len(pts) or d_push <= 0.0:
        return pushed
    local = (pts - grasp[:3, 3]) @ grasp[:3, :3]
    ahead = []
    for box in gr.gripper_boxes()[1:]:
        foot = np.all(np.abs(local[:, :2] - box.center[:2]) <= box.half_extents[:2] + margin_m, axis=1)
        ahead.append(local[foot & (local[:, 2] > gr.FINGER_BASE_Z), 2])
    z = np.concatenate(ahead)
    if not len(z):
        return pushed
    room = _third_nearest(z) - (gr.FINGER_BASE_Z + gr.FINGER_LENGTH) - margin_m
    return _push_to(grasp, pushed, float(np.clip(room, 0.0, d_push)))


def limit_push_at_palm(grasp: np.ndarray, pushed: np.ndarray, palm: np.ndarray, clearance_m: float) -> np.ndarray:
    """The pushed grasp pose, pulled back so the fingertips stay ``clearance_m`` from the giver's palm.

    The push goes on past the grasp "assuming that the human will adapt"; HandoverSim's giver
    does not, and the palm under an object lying on it is hidden from the camera by the object,
    so neither the hand cloud nor the line check sees it (seen: the pads driven into the palm
    under a mayo bottle, 35 N). The palm keypoint of body tracking is seen whatever the object
    hides. The push only ever gets shorter: a fingertip already nearer than the clearance at the
    grasp pose keeps the grasp (the checks passed it) and is not pushed at all.
    """
    from common.robot import gripper as gr

    d_push = float(np.linalg.norm(pushed[:3, 3] - grasp[:3, 3]))
    if d_push <= 0.0 or clearance_m <= 0.0:
        return pushed
    tip = grasp[:3, 3] + (gr.FINGER_BASE_Z + gr.FINGER_LENGTH) * grasp[:3, 2]
    direction = (pushed[:3, 3] - grasp[:3, 3]) / d_push
    steps = np.linspace(0.0, d_push, int(np.ceil(d_push / 0.002)) + 1)
    gap = np.linalg.norm(tip[None] + steps[:, None] * direction[None] - np.asarray(palm, float)[None], axis=1)
    ok = gap >= clearance_m
    if ok.all():
        return pushed
    d = float(steps[np.argmin(ok)] - 0.002) if ok[0] else 0.0  # the last step still clear
    return _push_to(grasp, pushed, max(d, 0.0))
