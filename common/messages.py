"""The bus contract: every message that crosses Zenoh, as a pydantic v2 model.

DESIGN.md's bus table maps each key under ``handover/<cell>/`` to one of these models
(`common/keys.py` holds that map). `common/codec.py` turns a model into a msgpack map and back;
numpy arrays travel as a msgpack ext type and decode as read-only views.

Conventions that every service relies on:
- lengths in metres, angles in radians, times in integer nanoseconds on the clock in use
  (`common/clock.py`: wall clock, or the sim's clock with ``--sim-time``);
- quaternions are (w, x, y, z); a `Pose` is the pose of ``child`` in the header's ``frame_id``;
- point clouds and grasps are in the robot ``base`` frame unless the header says otherwise;
- depth is uint16 millimetres registered to the color image (0 = no depth);
- a grasp pose is the pose of the Franka ``hand`` frame at closing: approach +z, fingers along y.

Changing a message: bump its ``SCHEMA_VERSION`` when old readers would misread new bytes;
decoders refuse versions they do not know (`DecodeError`), so a mixed deployment fails loudly.
A version whose bytes the new fields' defaults fully describe (a field added with a default)
goes into ``READS_VERSIONS``, so recordings made before the change still replay.
"""

from __future__ import annotations

from typing import ClassVar, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from common.arrays import Array


class Model(BaseModel):
    """Base of every bus model: no NaN/inf floats, arrays allowed, unknown fields rejected."""

    model_config = ConfigDict(
        arbitrary_types_allowed=True, allow_inf_nan=False, extra="forbid", frozen=False
    )


class Header(Model):
    stamp_ns: int = Field(ge=0, description="capture time (sensor data) or send time, on the clock in use")
    seq: int = Field(default=0, ge=0)
    frame_id: str = Field(default="base", max_length=64)
    source_stamp_ns: int | None = Field(
        default=None, ge=0, description="capture stamp of the camera frame this was computed from"
    )


class Message(Model):
    """A top-level bus message. Subclasses set SCHEMA_VERSION; codec writes it beside the type."""

    SCHEMA_VERSION: ClassVar[int] = 1
    READS_VERSIONS: ClassVar[tuple[int, ...]] = ()  # older versions this one decodes as well
    header: Header


class Pose(Model):
    position: tuple[float, float, float]
    quaternion: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)

    @field_validator("quaternion")
    @classmethod
    def _unit(cls, q: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
        n = float(np.linalg.norm(q))
        if not 0.99 < n < 1.01:
            raise ValueError(f"quaternion norm {n:.4f} is not 1")
        return tuple(float(v) / n for v in q)  # type: ignore[return-value]


class Intrinsics(Model):
    width: int = Field(gt=0, le=8192)
    height: int = Field(gt=0, le=8192)
    fx: float = Field(gt=0)
    fy: float = Field(gt=0)
    cx: float
    cy: float


class Image(Model):
    """A color image: raw rgb8 (H, W, 3) or JPEG bytes (1-D uint8)."""

    encoding: Literal["rgb8", "jpeg"]
    width: int = Field(gt=0, le=8192)
    height: int = Field(gt=0, le=8192)
    data: Array(np.uint8, None, max_elems=8192 * 8192 * 3)

    @field_validator("data")
    @classmethod
    def _shape(cls, data: np.ndarray, info) -> np.ndarray:
        enc = info.data.get("encoding")
        if enc == "rgb8":
            want = (info.data.get("height"), info.data.get("width"), 3)
            if data.shape != want:
                raise ValueError(f"rgb8 image data shape {data.shape} does not match {want}")
        elif enc == "jpeg" and data.ndim != 1:
            raise ValueError("jpeg image data must be 1-D bytes")
        return data


# --- sim -------------------------------------------------------------------------------------


class Clock(Message):
    """handover/<cell>/clock: the sim's time (header.stamp_ns) and its achieved real-time factor."""

    rtf: float = Field(default=1.0, ge=0)
    paused: bool = False


# --- camera ----------------------------------------------------------------------------------


class RgbdFrame(Message):
    """camera/rgbd: color, depth registered to color (uint16 mm), intrinsics, camera pose in base."""

    color: Image
    depth: Array(np.uint16, (None, None), max_elems=8192 * 8192)
    intrinsics: Intrinsics
    camera_pose: Pose = Field(description="pose of the camera optical frame in base")

    @field_validator("depth")
    @classmethod
    def _depth_matches(cls, depth: np.ndarray, info) -> np.ndarray:
        color = info.data.get("color")
        if color is not None and depth.shape != (color.height, color.width):
            raise ValueError(f"depth {depth.shape} is not registered to color {(color.height, color.width)}")
        return depth


BODY_JOINTS = ("wrist", "palm", "hand_tip", "thumb", "elbow")


class Keypoint(Model):
    position: tuple[float, float, float]
    confidence: float = Field(ge=0.0, le=1.0)


class BodyFrame(Message):
    """camera/body: hand keypoints of the tracked person, in the camera frame (header.frame_id).

    The Azure Kinect body tracker's WRIST, HAND, HANDTIP, THUMB and ELBOW joints (the paper used
    the first four). ``elbow`` is optional (v2): a hand-only tracker has none; where it is there,
    the forearm's direction comes from a 26 cm baseline instead of the wrist's 8 cm to the palm.
    """

    SCHEMA_VERSION: ClassVar[int] = 2
    READS_VERSIONS: ClassVar[tuple[int, ...]] = (1,)
    tracked: bool
    keypoints: dict[Literal["wrist", "palm", "hand_tip", "thumb", "elbow"], Keypoint] = Field(default_factory=dict)


# --- perception / grasping -------------------------------------------------------------------

MAX_POINTS = 200_000


class HandObjectClouds(Message):
    """perception/clouds: hand and object points (float32, base frame) and the palm pose.

    ``crop_radius_m``: the points were cropped to this sphere about ``palm.position`` (the paper's
    20 cm), so an object point near its surface may be a cut, not the object's end (v2).
    ``elbow``: the tracked elbow (base frame) when the body tracker gave one confidently (v3);
    the forearm runs from it to the palm.
    """

    SCHEMA_VERSION: ClassVar[int] = 3
    READS_VERSIONS: ClassVar[tuple[int, ...]] = (2,)
    hand_points: Array(np.float32, (None, 3), max_elems=MAX_POINTS * 3)
    object_points: Array(np.float32, (None, 3), max_elems=MAX_POINTS * 3)
    palm: Pose
    crop_radius_m: float | None = Field(default=None, gt=0.0, le=2.0)
    elbow: tuple[float, float, float] | None = None


MAX_GRASPS = 2_000


class GraspSet(Message):
    """grasping/grasps: grasp poses of the hand frame in base, best first, with stable ids."""

    poses: Array(np.float64, (None, 4, 4), max_elems=MAX_GRASPS * 16)
    scores: Array(np.float32, (None,), max_elems=MAX_GRASPS)
    ids: Array(np.int64, (None,), max_elems=MAX_GRASPS)
    widths: Array(np.float32, (None,), max_elems=MAX_GRASPS)
    method: str = Field(default="analytic", max_length=32)

    @field_validator("ids", "scores", "widths")
    @classmethod
    def _same_length(cls, arr: np.ndarray, info) -> np.ndarray:
        poses = info.data.get("poses")
        if poses is not None and len(arr) != len(poses):
            raise ValueError(f"{info.field_name} has {len(arr)} entries for {len(poses)} poses")
        return arr


# --- planner ---------------------------------------------------------------------------------

MotionMode = Literal["home", "track_pose", "follow_path", "grasp_line", "hold"]
GripperAction = Literal["open", "close", "keep"]


class MotionCommand(Message):
    """planner/command: what control should do now. Control executes; it never plans.

    - home: go to the home configuration; hold: stop and stay;
    - track_pose: follow ``target`` (hand frame in base) reactively with RMPflow;
    - follow_path: execute ``path`` (K x 7 joint configurations, already collision-checked);
    - grasp_line: open-loop straight line from the current pose to ``target`` (the grasp pose
      pushed forward), close the gripper, then retreat to ``retreat`` (the standoff).
    ``obstacles`` are the hand points (base frame) that control's collision policy avoids.
    ``grasp_width`` (grasp_line, v2): the width the object fills between the pads, as grasping
    measured it; with control's opt-in early close it times the fingers' closing on the line.
    """

    SCHEMA_VERSION: ClassVar[int] = 2
    READS_VERSIONS: ClassVar[tuple[int, ...]] = (1,)
    mode: MotionMode
    target: Pose | None = None
    retreat: Pose | None = None
    path: Array(np.float64, (None, 7), max_elems=7 * 10_000) | None = None
    gripper: GripperAction = "keep"
    obstacles: Array(np.float32, (None, 3), max_elems=3 * 20_000) | None = None
    deadline_ns: int = Field(ge=0, description="stamp after which control treats this as stale")
    grasp_id: int | None = None
    grasp_width: float | None = Field(default=None, ge=0.0, le=0.1)


class TaskStatus(Message):
    """planner/status: the task model's state, sent on change."""

    state: str = Field(max_length=32)
    grasp_id: int | None = None
    grasp_score: float | None = None
    attempts: int = 0
    reason: str = Field(default="", max_length=256)


# --- robot / control -------------------------------------------------------------------------


class RobotState(Message):
    """robot/state: measured joint state, gripper, and the tcp pose in base."""

    q: Array(np.float64, (7,))
    dq: Array(np.float64, (7,))
    gripper_width: float = Field(ge=0.0, le=0.1)
    grasped: bool = False
    ee_pose: Pose


class JointCommand(Message):
    """robot/command (joint): position, velocity and acceleration setpoint for this control tick."""

    q: Array(np.float64, (7,))
    dq: Array(np.float64, (7,))
    ddq: Array(np.float64, (7,))


class GripperCommand(Message):
    """robot/gripper: move to ``width``, or grasp with ``force`` (N) until blocked."""

    action: Literal["move", "grasp"]
    width: float = Field(ge=0.0, le=0.08)
    speed: float = Field(default=0.1, gt=0.0, le=0.2)
    force: float = Field(default=40.0, ge=0.0, le=140.0)


class ControlStatus(Message):
    """control/status at 10 Hz: what control does and why it stopped."""

    mode: str = Field(max_length=32)
    state: Literal["idle", "moving", "stopping", "stopped", "estop"]
    reason: str = Field(default="", max_length=256)
    watchdog_ok: bool = True
    limit_hits: int = 0
    rejected: int = 0


class Estop(Message):
    """control/estop: engage=True stops the arm; False releases (motion resumes on a fresh command)."""

    engage: bool = True
    reason: str = Field(default="operator", max_length=256)


# --- sim episodes and truth ------------------------------------------------------------------

FAILURE_FLAGS = ("hand_contact", "drop", "timeout")


class EpisodeEvent(Message):
    """sim/episode: episode start and end, with HandoverSim-style outcome and failure flags."""

    event: Literal["start", "presented", "released", "end"]
    scenario: str = Field(max_length=128)
    object: str = Field(max_length=128)
    seed: int = 0
    success: bool | None = None
    flags: list[Literal["hand_contact", "drop", "timeout"]] = Field(default_factory=list)
    time_to_handover_s: float | None = None
    attempts: int = 0


class GroundTruth(Message):
    """sim/truth: segmentation (0 bg, 1 hand, 2 object, 3 robot) and poses; evaluation only."""

    LABELS: ClassVar[dict[str, int]] = {"background": 0, "hand": 1, "object": 2, "robot": 3}
    segmentation: Array(np.uint8, (None, None), max_elems=8192 * 8192) | None = None
    object_pose: Pose | None = None
    palm_pose: Pose | None = None
    camera_stamp_ns: int | None = None


# --- metrics ---------------------------------------------------------------------------------


class ServiceMetrics(Message):
    """metrics/<service> at 1 Hz: loop rate, latencies, drops, decode errors and reasons."""

    service: str = Field(max_length=64)
    loop_hz: float = 0.0
    latency_p50_ms: float | None = None
    latency_p99_ms: float | None = None
    received: dict[str, int] = Field(default_factory=dict)
    drops: dict[str, int] = Field(default_factory=dict)
    decode_errors: dict[str, int] = Field(default_factory=dict)
    stale: dict[str, int] = Field(default_factory=dict)
    counters: dict[str, int] = Field(default_factory=dict)
    future_stamp_max_ms: float = 0.0


ALL_MESSAGES: tuple[type[Message], ...] = (
    Clock, RgbdFrame, BodyFrame, HandObjectClouds, GraspSet, MotionCommand, TaskStatus,
    RobotState, JointCommand, GripperCommand, ControlStatus, Estop, EpisodeEvent, GroundTruth,
    ServiceMetrics,
)
MESSAGE_TYPES: dict[str, type[Message]] = {m.__name__: m for m in ALL_MESSAGES}
