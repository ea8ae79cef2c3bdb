"""What the robot hides: points of the last frames that the arm now stands in front of.

Where it sits: step 5 of `pipeline.Extractor.process`, after the robot's own points are dropped.
On the way in, the arm comes between the camera and the held object: the object's far side
vanishes from the cloud, grasping refines its grasps on what is left, and a grasp whose
fingers close where the box still is (unseen) looks clear. Seen: the cereal box held at 90
degrees, its near half hidden by the arm for the last 3 s of the approach; the latched grasp's
finger ran into the box in every cloud from before the arm came (and none after), and the box
fell off a pinch on its edge. The planner's clearances have the same blind spot for hand
points behind the arm.

So each cloud (hand and object, one memory each) keeps the points of earlier frames that are
hidden *by the robot* now: the depth at the point's pixel is nearer than the point by more than
``margin_m`` and that nearer surface is the robot's (within the self-filter's margin of its
sphere model). Everything else is the current frame's: a remembered point whose pixel shows
the point's place (or the space behind it) is dropped, so what the camera sees always wins. A
remembered point goes when it is older than ``max_age_s`` since it was last seen, or when the
robot is where it was (the gripper has arrived); all go when the object has moved: the camera
sees past more than ``moved_share`` of the remembered points it can check, or the giver's palm
keypoint is ``palm_still_m`` from where it was.

The pipeline runs it only when asked (`SelfFilterConfig.remember_hidden_hand`,
`remember_hidden_object`, both off by default): the kept near part of an object shortens the
planner's push, and the hand memory is not yet measured over whole suites
(services/perception/README.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from services.perception.cloud import CameraModel, project, transform_points

# (points (N, 3) base) -> (N,) bool: within the robot margin of the robot's collision model now
NearRobot = Callable[[np.ndarray], np.ndarray]

# what this depth image shows at a point's pixel (`look`)
UNKNOWN, IN_FRONT, THERE, BEHIND = 0, 1, 2, 3


@dataclass(frozen=True)
class MemoryParams:
    max_age_s: float = 2.0
    palm_still_m: float = 0.08
    margin_m: float = 0.02
    moved_share: float = 0.3


@dataclass(frozen=True)
class Look:
    """Per point: UNKNOWN (off the image, behind the camera, no depth reading), IN_FRONT (a
    surface nearer than the point by more than the margin), THERE (the depth agrees), BEHIND
    (the camera sees past the point's place: it is empty now); and the nearer surfaces' points in
    base for the IN_FRONT ones, in their order."""

    state: np.ndarray
    front_points: np.ndarray


def look(points: np.ndarray, depth_mm: np.ndarray, cam: CameraModel, T_base_cam: np.ndarray,
         margin_m: float) -> Look:
    """What the depth image shows at each base-frame point's pixel."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    state = np.full(len(pts), UNKNOWN, dtype=np.int8)
    if not len(pts):
        return Look(state, np.zeros((0, 3)))
    p_cam = transform_points(np.linalg.inv(T_base_cam), pts)
    z = p_cam[:, 2]
    front = z > 1e-3
    u = np.full(len(pts), -1, dtype=np.int64)
    v = np.full(len(pts), -1, dtype=np.int64)
    if front.any():
        uv = np.round(project(p_cam[front], cam)).astype(np.int64)
        u[front], v[front] = uv[:, 0], uv[:, 1]
    on = front & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
    d = np.zeros(len(pts), dtype=np.float64)
    d[on] = depth_mm[v[on], u[on]].astype(np.float64) * 1e-3
    seen = on & (d > 0.0)
    state[seen & (d < z - margin_m)] = IN_FRONT
    state[seen & (d > z + margin_m)] = BEHIND
    state[seen & (np.abs(d - z) <= margin_m)] = THERE
    idx = np.flatnonzero(state == IN_FRONT)
    occ_cam = np.stack([(u[idx] - cam.cx) / cam.fx * d[idx], (v[idx] - cam.cy) / cam.fy * d[idx], d[idx]], axis=1)
    return Look(state, transform_points(T_base_cam, occ_cam))


class OcclusionMemory:
    """One cloud's points hidden by the robot, carried from frame to frame (module docstring)."""

    def __init__(self, params: MemoryParams | None = None) -> None:
        self.p = params or MemoryParams()
        self.reset()

    def reset(self) -> None:
        self.points = np.zeros((0, 3), np.float32)
        self.seen_ns = np.zeros(0, np.int64)  # when each point was last seen
        self.palm_then: np.ndarray | None = None  # (3,) the palm position when the carried points were seen

    def moved(self, state: np.ndarray, palm: np.ndarray) -> bool:
        """Has what the points belong to moved since they were seen? The camera sees past more
        than ``moved_share`` of the remembered points it can check (the palm pose of body
        tracking jitters by 2-4 cm and 20-50 degrees frame to frame, so it gates only large
        moves, ``palm_still_m``)."""
        if self.palm_then is None or float(np.linalg.norm(palm - self.palm_then)) > self.p.palm_still_m:
            return True
        behind, there = int((state == BEHIND).sum()), int((state == THERE).sum())
        return behind > max(10, self.p.moved_share * (behind + there))

    def update(self, visible: np.ndarray, stamp_ns: int, palm: np.ndarray, depth_mm: np.ndarray,
               cam: CameraModel, T_base_cam: np.ndarray, near_robot: NearRobot | None) -> tuple[np.ndarray, int]:
        """This frame's ``visible`` points (base) plus the remembered ones the robot hides now;
        and how many were added. ``palm`` is the giver's palm pose (4, 4) in base. With no robot
        model (``near_robot`` None) nothing is remembered."""
        visible = np.asarray(visible, dtype=np.float32).reshape(-1, 3)
        if near_robot is None:
            self.reset()
            return visible, 0
        palm_pos = np.asarray(palm, dtype=np.float64)[:3, 3]
        keep = np.zeros(len(self.points), dtype=bool)
        if len(self.points):
            seen = look(self.points, depth_mm, cam, T_base_cam, self.p.margin_m)
            if not self.moved(seen.state, palm_pos):
                idx = np.flatnonzero(seen.state == IN_FRONT)
                keep[idx] = np.asarray(near_robot(seen.front_points), dtype=bool)  # the robot is in front
                keep &= (stamp_ns - self.seen_ns) <= self.p.max_age_s * 1e9
                if keep.any():
                    # the robot where a point was: the gripper has arrived there
                    k = np.flatnonzero(keep)
                    keep[k] = ~np.asarray(near_robot(self.points[k].astype(np.float64)), dtype=bool)
        old, old_seen = self.points[keep], self.seen_ns[keep]
        if not len(old):
            # the reference for the palm gate: the palm of the frames the carried points come
            # from, not a pose that drifts along with every frame
            self.palm_then = palm_pos.copy()
        self.points = np.concatenate([visible, old])
        self.seen_ns = np.concatenate([np.full(len(visible), stamp_ns, np.int64), old_seen])
        return self.points, len(old)
