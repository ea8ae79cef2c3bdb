"""One frame of perception: RGBD + matched body keypoints (+ robot state) -> hand and object clouds.

This is the paper's segmentation stage end to end, still free of the bus: `service.py` feeds it
decoded messages, the bench and the tools call it directly. Steps, each in `cloud.py` or
`segment.py`:

1. check the frame (sizes, intrinsics) -> ``bad_frame`` reasons;
2. the palm keypoint (camera frame) -> ``no_palm`` when untracked or unsure;
3. crop the depth within r of the palm, on the ROI the crop sphere projects to, filling the
   holes of sparsely seen (dark) surfaces and dropping flying pixels -> ``no_depth`` when too
   few points remain (dark or shiny surfaces: the paper's first failure case);
4. segment the hand in the ROI and label each cropped point hand or object;
5. move the points to base, drop the robot's own points (the gripper enters the crop during the
   approach and must never be taken for the object), give the object-labelled points of small
   pieces apart from the object to the hand (`small_fragments`: what the segmenter misses of the
   hand comes in islands), voxel-downsample, and, when the config asks (off by default), add
   the points of earlier frames that the arm now hides (`memory.py`);
6. ``no_object_points`` when too few object points remain.

A frame that fails any step yields a `CloudResult` with ``reason`` set and no clouds to publish.
"""

from __future__ import annotations

import bisect
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Callable

import cv2
import numpy as np

from common import messages as m
from common.geometry import matrix_to_pose, pose_to_matrix
from services.perception.cloud import (
    CameraModel,
    HoleFill,
    Roi,
    crop_sphere,
    filled_labels,
    label_points,
    palm_frame,
    small_fragments,
    transform_points,
    voxel_downsample,
)
from services.perception.config import CropConfig, SelfFilterConfig
from services.perception.memory import MemoryParams, NearRobot, OcclusionMemory
from services.perception.segment import SegInput, Segmenter

REASONS = ("bad_frame", "no_body", "no_palm", "no_depth", "no_object_points")

# (q (7,), points (N, 3) base) -> signed distance of each point to the robot's collision model
RobotDistance = Callable[[np.ndarray, np.ndarray], np.ndarray]


def sphere_robot_distance(spheres) -> RobotDistance:
    """Per-point signed distance to the robot, from a sphere model ``spheres(q) -> (centres, radii)``
    (common/robot/collision.py `SphereModel.spheres`, fingers fully open: the conservative side).

    Only the spheres near the cloud's bounding box are tested: in the palm crop that is the
    gripper and the last links, so the cost stays a few hundred points x ~15 spheres.
    """

    def distance(q: np.ndarray, pts: np.ndarray) -> np.ndarray:
        centers, radii = spheres(q)
        slack = radii[:, None] + 0.15
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        near = np.all((centers >= lo - slack) & (centers <= hi + slack), axis=1)
        if not near.any():
            return np.full(len(pts), np.inf, dtype=np.float32)
        c = centers[near].astype(np.float32)
        d = np.sqrt(((pts[:, None, :] - c[None]) ** 2).sum(-1)) - radii[near].astype(np.float32)
        return d.min(axis=1)

    return distance


@dataclass(frozen=True)
class CloudResult:
    """What one frame gave. ``reason`` None means publish; otherwise it names why not."""

    reason: str | None
    hand_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))
    object_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))
    palm_base: np.ndarray | None = None  # (4, 4) palm pose in base
    roi: Roi | None = None
    mask: np.ndarray | None = None  # (h, w) bool hand mask of the ROI
    n_cropped: int = 0
    n_flying: int = 0
    n_robot: int = 0
    detail: str = ""
    timings_ms: dict[str, float] = field(default_factory=dict)
    # per cropped point, before voxels (for evaluation): ROI cell, hand label, survived self-filter
    pixels: np.ndarray | None = None
    is_hand: np.ndarray | None = None
    kept: np.ndarray | None = None
    n_hidden: int = 0  # points of earlier frames added because the robot hides them now (memory.py)
    elbow_base: np.ndarray | None = None  # (3,) the tracked elbow in base, when confident
    n_fragment: int = 0  # object-labelled points of small pieces moved to the hand (cloud.small_fragments)

    def message(self, header: m.Header, crop_radius_m: float | None) -> m.HandObjectClouds:
        """The perception/clouds message of a published result (the service's, and the benches')."""
        return m.HandObjectClouds(
            header=header, hand_points=self.hand_points, object_points=self.object_points,
            palm=matrix_to_pose(self.palm_base), crop_radius_m=crop_radius_m,
            elbow=None if self.elbow_base is None else tuple(float(v) for v in self.elbow_base))


def decode_color(img: m.Image) -> np.ndarray | None:
    """The frame's colour as (H, W, 3) RGB uint8, or None when the JPEG does not decode to its size."""
    if img.encoding == "rgb8":
        return img.data
    bgr = cv2.imdecode(np.asarray(img.data), cv2.IMREAD_COLOR)
    if bgr is None or bgr.shape[:2] != (img.height, img.width):
        return None
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def check_frame(frame: m.RgbdFrame) -> str | None:
    """Why a decoded frame cannot be used, or None. (NaN, zero focal lengths and wrong dtypes
    never get this far: the codec rejects them as decode errors.)"""
    intr = frame.intrinsics
    if frame.depth.shape != (intr.height, intr.width):
        return f"depth {frame.depth.shape} does not match intrinsics {intr.width}x{intr.height}"
    if (frame.color.height, frame.color.width) != (intr.height, intr.width):
        return f"color {frame.color.width}x{frame.color.height} does not match intrinsics {intr.width}x{intr.height}"
    if not (0 <= intr.cx <= intr.width and 0 <= intr.cy <= intr.height):
        return f"principal point ({intr.cx}, {intr.cy}) lies outside the {intr.width}x{intr.height} image"
    return None


def sphere_points(centres: np.ndarray, radius: float, n: int = 24) -> np.ndarray:
    """(len(centres) * (n + 1), 3) points: each centre and n points spread on its sphere."""
    k = np.arange(n) + 0.5
    phi = np.arccos(1.0 - 2.0 * k / n)
    theta = np.pi * (1.0 + 5.0 ** 0.5) * k
    shell = radius * np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], axis=1)
    ball = np.concatenate([np.zeros((1, 3)), shell])
    return (np.asarray(centres, float)[:, None, :] + ball[None]).reshape(-1, 3)


def body_keypoints(body: m.BodyFrame, min_conf: float) -> dict[str, np.ndarray] | None:
    """Keypoints (camera frame) confident enough to use; None when the palm is not among them."""
    if not body.tracked:
        return None
    kp = {k: np.asarray(v.position, dtype=np.float64) for k, v in body.keypoints.items() if v.confidence >= min_conf}
    if "palm" not in kp or kp["palm"][2] <= 0.0:
        return None
    return kp


TIPS = ("thumb", "hand_tip")


class TipFilter:
    """Running average of the tracked fingertips (thumb, hand tip) over frames.

    The tips are the tracker's noisiest keypoints (the sim's: 15 mm per axis, about 26 mm in
    all), and one frame's tip can put the fingertip sphere beside the real thumb (seen: a pad
    closed on a thumb 13 mm beside its edge, hidden from the camera behind the object). While
    the giver holds the grip, a tip stays where it is relative to the palm: the palm's position
    and each tip's offset from it are averaged (exponentially, weight ``alpha`` for the new
    frame). The frame's shared error (all keypoints shifted together) cancels in the offset. A
    palm or offset farther than ``reset_m`` from its average is left out of it; ``reset_frames``
    such frames in a row (the hand or the grip moved), a tip appearing or vanishing, or a gap
    over ``max_gap_ns`` starts the average over from the current frame."""

    def __init__(self, alpha: float, reset_m: float = 0.06, reset_frames: int = 3,
                 max_gap_ns: int = 300_000_000) -> None:
        self.alpha = float(alpha)
        self.reset_m = float(reset_m)
        self.reset_frames = int(reset_frames)
        self.max_gap_ns = int(max_gap_ns)
        self.reset()

    def reset(self) -> None:
        self.palm: np.ndarray | None = None
        self.offsets: dict[str, np.ndarray] = {}
        self.stamp_ns: int | None = None
        self.outliers = 0

    def update(self, kp: dict[str, np.ndarray], stamp_ns: int) -> dict[str, np.ndarray]:
        """The smoothed tips (camera frame) of this frame's keypoints."""
        palm = np.asarray(kp["palm"], float)
        tips = {k: np.asarray(kp[k], float) - palm for k in TIPS if k in kp}
        a = self.alpha
        fresh = (self.palm is None or self.stamp_ns is None or not 0 <= stamp_ns - self.stamp_ns <= self.max_gap_ns
                 or set(tips) != set(self.offsets) or not 0.0 < a < 1.0)
        self.stamp_ns = stamp_ns
        if not fresh:
            outlier = (np.linalg.norm(palm - self.palm) > self.reset_m
                       or any(np.linalg.norm(v - self.offsets[k]) > self.reset_m for k, v in tips.items()))
            self.outliers = self.outliers + 1 if outlier else 0
            fresh = self.outliers >= self.reset_frames
            if outlier and not fresh:
                return {k: self.palm + v for k, v in self.offsets.items()}
        if fresh:
            self.palm, self.offsets, self.outliers = palm, tips, 0
        else:
            self.palm = a * palm + (1.0 - a) * self.palm
            self.offsets = {k: a * v + (1.0 - a) * self.offsets[k] for k, v in tips.items()}
        return {k: self.palm + v for k, v in self.offsets.items()}


class Extractor:
    """Per-frame hand/object cloud extraction with a chosen segmenter and optional self-filter.

    ``tip_filter``: smooths the fingertips over frames (state across frames: one Extractor per
    camera stream)."""

    def __init__(
        self,
        segmenter: Segmenter,
        crop: CropConfig | None = None,
        self_filter: SelfFilterConfig | None = None,
        robot_distance: RobotDistance | None = None,
        tip_filter: TipFilter | None = None,
    ) -> None:
        self.segmenter = segmenter
        self.crop = crop or CropConfig()
        self.self_filter = self_filter or SelfFilterConfig()
        self.robot_distance = robot_distance
        self.tip_filter = tip_filter
        sf = self.self_filter
        params = MemoryParams(sf.hidden_max_age_s, sf.hidden_palm_still_m, sf.hidden_margin_m, sf.hidden_moved_share)
        self.hand_memory = OcclusionMemory(params)
        self.object_memory = OcclusionMemory(params)

    def process(self, frame: m.RgbdFrame, body: m.BodyFrame | None, robot_q: np.ndarray | None = None) -> CloudResult:
        t0 = time.perf_counter()
        timings: dict[str, float] = {}
        bad = check_frame(frame)
        if bad is not None:
            return CloudResult("bad_frame", detail=bad)
        if body is None:
            return CloudResult("no_body")
        c = self.crop
        kp = body_keypoints(body, c.palm_min_confidence)
        if kp is None:
            return CloudResult("no_palm", detail="hand not tracked or palm unsure")
        cam = CameraModel.from_msg(frame.intrinsics)
        crop = crop_sphere(
            frame.depth, cam, kp["palm"], c.radius_m, min_depth_m=c.min_depth_m, max_depth_m=c.max_depth_m,
            flying_jump_m=c.flying_jump_m if c.flying_filter else None, flying_rel=c.flying_rel, max_side=c.max_roi_side,
            hole_fill=HoleFill(c.hole_fill_window, c.hole_fill_min_valid, c.hole_fill_max_std_m) if c.hole_fill else None,
        )
        if crop is None:
            return CloudResult("no_palm", detail="palm crop sphere is off the image")
        t1 = time.perf_counter()
        timings["crop"] = (t1 - t0) * 1e3
        if len(crop.points) < c.min_depth_points:
            return CloudResult("no_depth", roi=crop.roi, n_cropped=len(crop.points), n_flying=crop.flying,
                               detail=f"{len(crop.points)} depth points within {c.radius_m} m of the palm")
        color = decode_color(frame.color)
        if color is None:
            return CloudResult("bad_frame", detail="jpeg color does not decode to the frame's size")
        inp = SegInput(color=color[crop.roi.slices], depth_m=crop.depth_m, roi=crop.roi, cam=cam, keypoints=kp)
        mask = self.segmenter.mask(inp)
        is_hand = label_points(mask, crop.pixels)
        if crop.filled_mask is not None:  # a filled reading belongs to the surface it was filled from
            is_hand = filled_labels(crop.pixels, is_hand, crop.filled_mask, c.hole_fill_window)
        t2 = time.perf_counter()
        timings["segment"] = (t2 - t1) * 1e3

        T_base_cam = pose_to_matrix(frame.camera_pose)
        pts = transform_points(T_base_cam, crop.points)
        n_robot = 0
        sf = self.self_filter
        keep = np.ones(len(pts), dtype=bool)
        if c.min_z_base_m is not None:
            keep &= pts[:, 2] >= c.min_z_base_m
        near_robot: NearRobot | None = None
        if sf.enabled and robot_q is not None and self.robot_distance is not None and len(pts):
            q_robot, dist = np.asarray(robot_q, dtype=np.float64), self.robot_distance

            def within_margin(p: np.ndarray) -> np.ndarray:
                return dist(q_robot, p) <= sf.margin_m if len(p) else np.zeros(0, dtype=bool)

            near_robot = within_margin
            robot = near_robot(pts)
            n_robot = int((robot & keep).sum())
            keep &= ~robot
        n_fragments = 0
        if c.fragment_min_voxels > 0:
            obj_idx = np.flatnonzero(~is_hand & keep)
            frag = small_fragments(pts[obj_idx], c.fragment_voxel_m, c.fragment_min_voxels, c.fragment_max_share,
                                   c.fragment_min_largest)
            n_fragments = int(frag.sum())
            if n_fragments:
                is_hand = is_hand.copy()
                is_hand[obj_idx[frag]] = True
        palm_base = T_base_cam @ palm_frame(kp, kp["palm"])
        hand = voxel_downsample(pts[is_hand & keep], c.voxel_m)
        hand, n_hidden_hand = self.hand_memory.update(hand, frame.header.stamp_ns, palm_base, frame.depth, cam,
                                                      T_base_cam, near_robot if sf.remember_hidden_hand else None)
        smoothed = self.tip_filter.update(kp, frame.header.stamp_ns) if self.tip_filter is not None else kp
        tips = [smoothed[k] for k in TIPS if k in smoothed]
        if c.fingertip_radius_m > 0 and tips:
            # a fingertip wrapped round the far side of the object is hidden from the camera
            # (seen: the pads closing on the giver's thumb); the tracker still sees it
            tip_pts = transform_points(T_base_cam, sphere_points(np.asarray(tips), c.fingertip_radius_m))
            if c.min_z_base_m is not None:
                tip_pts = tip_pts[tip_pts[:, 2] >= c.min_z_base_m]
            hand = np.concatenate([hand, tip_pts.astype(hand.dtype, copy=False)])
        obj = voxel_downsample(pts[~is_hand & keep], c.voxel_m)
        obj, n_hidden_obj = self.object_memory.update(obj, frame.header.stamp_ns, palm_base, frame.depth, cam,
                                                      T_base_cam, near_robot if sf.remember_hidden_object else None)
        timings["clouds"] = (time.perf_counter() - t2) * 1e3
        reason = None
        detail = ""
        if len(obj) < c.min_object_points:
            reason = "no_object_points"
            detail = f"{len(obj)} object points after labelling and self-filtering"
        elbow = transform_points(T_base_cam, kp["elbow"][None])[0] if "elbow" in kp else None
        return CloudResult(
            reason, hand, obj, palm_base, crop.roi, mask, len(crop.points), crop.flying, n_robot, detail, timings,
            crop.pixels, is_hand, keep, n_hidden_hand + n_hidden_obj, elbow, n_fragments,
        )


class BodyMatcher:
    """Matches RGBD frames to body frames by stamp: body tracking runs late (about 0.2 s on the
    Kinect), so it keeps a short history and lets a frame wait for its body frame.

    ``match`` answers ("matched", body), ("wait", None) while a later body frame may still
    arrive, or ("no_body", None).
    """

    def __init__(self, max_dt_ns: int, wait_ns: int, history: int = 32) -> None:
        self.max_dt_ns = int(max_dt_ns)
        self.wait_ns = int(wait_ns)
        self._bodies: deque[m.BodyFrame] = deque(maxlen=history)
        self._stamps: deque[int] = deque(maxlen=history)

    # a body frame this much older than the newest one starts a new timeline (a new sim world,
    # a replay looping): late body frames are a few hundred milliseconds late, never seconds
    RESTART_NS = 2_000_000_000

    def reset(self) -> None:
        self._bodies.clear()
        self._stamps.clear()

    def add(self, body: m.BodyFrame) -> None:
        s = body.header.stamp_ns
        if self._stamps and s < self._stamps[-1] - self.RESTART_NS:
            # Without this the sorted history would keep the old timeline's later stamps and
            # drop every new frame (seen: 97% of frames without a body after a few episodes).
            self.reset()
        if self._stamps and s <= self._stamps[-1]:
            if s == self._stamps[-1]:
                self._bodies[-1] = body
                return
            # out-of-order arrival: rebuild sorted (rare; history is short)
            items = sorted(list(zip(self._stamps, self._bodies)) + [(s, body)], key=lambda x: x[0])
            items = items[-self._bodies.maxlen:]  # type: ignore[operator]
            self._stamps = deque([i[0] for i in items], maxlen=self._stamps.maxlen)
            self._bodies = deque([i[1] for i in items], maxlen=self._bodies.maxlen)
            return
        self._stamps.append(s)
        self._bodies.append(body)

    def match(self, stamp_ns: int, now_ns: int) -> tuple[str, m.BodyFrame | None]:
        stamps = list(self._stamps)
        i = bisect.bisect_left(stamps, stamp_ns)
        best, best_dt = None, None
        for j in (i - 1, i):
            if 0 <= j < len(stamps):
                dt = abs(stamps[j] - stamp_ns)
                if best_dt is None or dt < best_dt:
                    best, best_dt = j, dt
        if best is not None and best_dt <= self.max_dt_ns:
            # A nearer body frame may still be on its way while the newest one is older than us.
            if stamps[-1] >= stamp_ns or now_ns - stamp_ns >= self.wait_ns or best_dt == 0:
                return "matched", self._bodies[best]
            return "wait", None
        if (not stamps or stamps[-1] < stamp_ns + self.max_dt_ns) and now_ns - stamp_ns < self.wait_ns:
            return "wait", None
        return "no_body", None
