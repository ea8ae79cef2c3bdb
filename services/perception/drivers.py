"""Camera and body-tracker drivers behind two small abstract classes.

The perception service reads frames from a `Camera` and hand keypoints from a `BodyTracker`;
which ones is config (``source.camera``, ``source.body``):

- ``bus``: the sim (or a driver running in another process) publishes camera/rgbd and
  camera/body; `BusCamera` / `BusBodyTracker` wrap the service's subscriptions (this module never
  opens a zenoh session itself: service.py is the only file that touches the bus);
- ``replay``: an MCAP recording (`ReplaySource`), paced at its recorded rate and restamped to now
  so downstream deadlines hold;
- ``realsense``: an Intel RealSense through pyrealsense2 (``pip install pyrealsense2``), depth
  aligned to colour. No hand tracker that installs with its model from PyPI is wired here, so
  with a RealSense the body frames come from another process over the bus;
- ``k4a``: an Azure Kinect through pyk4a, which needs Microsoft's Azure Kinect SDK (not
  installable here). Its body tracking needs Microsoft's separate Body Tracking SDK, which has no
  PyPI bindings: run it as its own process publishing camera/body (``source.body = 'bus'``).

Hardware modules are imported only when chosen; a missing one raises `DriverError` saying what
to install. The camera pose in base comes from the file `handover calibrate` writes.
"""

from __future__ import annotations

import json
import time
from abc import ABC, abstractmethod
from pathlib import Path
from typing import Iterator

import numpy as np

from common import messages as m
from common.errors import HandoverError


class DriverError(HandoverError):
    """A camera or tracker that cannot be opened or read as configured."""


# --- camera pose file ------------------------------------------------------------------------


def save_camera_pose(path: Path, pose: m.Pose, info: dict | None = None) -> None:
    """The calibration result: the camera optical frame's pose in base, as JSON."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    data = {"frame": "camera optical frame in base", "position": list(pose.position),
            "quaternion_wxyz": list(pose.quaternion), **(info or {})}
    Path(path).write_text(json.dumps(data, indent=2) + "\n")


def load_camera_pose(path: Path | None) -> m.Pose:
    """The pose saved by `save_camera_pose`; without a file, the identity (camera = base)."""
    if path is None:
        return m.Pose(position=(0.0, 0.0, 0.0))
    p = Path(path)
    try:
        data = json.loads(p.read_text())
        return m.Pose(position=tuple(data["position"]), quaternion=tuple(data["quaternion_wxyz"]))
    except FileNotFoundError:
        raise DriverError(f"camera pose file {p} does not exist; run `handover calibrate` to make it") from None
    except (ValueError, KeyError, TypeError) as exc:
        raise DriverError(f"camera pose file {p} is not a pose written by `handover calibrate`: {exc}") from None


# --- interfaces ------------------------------------------------------------------------------


class Camera(ABC):
    """A source of registered RGBD frames."""

    @abstractmethod
    def poll(self) -> list[m.RgbdFrame]:
        """Frames that arrived since the last call, oldest first (never blocks long)."""

    def close(self) -> None:
        """Release the device."""


class BodyTracker(ABC):
    """A source of hand keypoints in the camera frame."""

    @abstractmethod
    def poll(self) -> list[m.BodyFrame]:
        """Body frames that arrived since the last call, oldest first."""

    def close(self) -> None:
        """Release the device."""


# --- bus (sim or a driver in another process) --------------------------------------------------


class BusCamera(Camera):
    """camera/rgbd from the bus: wraps a `common.bus.Subscription` created by the service."""

    def __init__(self, subscription) -> None:
        self.sub = subscription

    def poll(self) -> list[m.RgbdFrame]:
        return self.sub.drain()


class BusBodyTracker(BodyTracker):
    def __init__(self, subscription) -> None:
        self.sub = subscription

    def poll(self) -> list[m.BodyFrame]:
        return self.sub.drain()


class NoBodyTracker(BodyTracker):
    def poll(self) -> list[m.BodyFrame]:
        return []


# --- MCAP replay -------------------------------------------------------------------------------


class ReplaySource:
    """camera/rgbd and camera/body of an MCAP file, released at their recorded pace.

    Stamps are shifted so the first message is "now" (the clock in use): replayed frames then
    meet the same deadlines as live ones downstream. ``loop`` starts over at the end.
    """

    KEYS = ("camera/rgbd", "camera/body")

    def __init__(self, path: Path, now_ns, loop: bool = False, rate: float = 1.0) -> None:
        from common.recording import read_messages  # the reader of the recorder's files

        self._read = read_messages
        self.path = Path(path)
        if not self.path.is_file():
            raise DriverError(f"replay file {self.path} does not exist")
        self.now_ns = now_ns
        self.loop = loop
        self.rate = rate
        self.frames: list[m.RgbdFrame] = []
        self.bodies: list[m.BodyFrame] = []
        self.done = False
        self._start()

    def _start(self) -> None:
        self._it: Iterator = iter(self._read(self.path, keys=list(self.KEYS)))
        self._next = None
        self._t0_rec: int | None = None
        self._t0_now = self.now_ns()
        self._offset = 0

    def _restamp(self, msg: m.Message) -> m.Message:
        msg = msg.model_copy(deep=False)
        msg.header = msg.header.model_copy(update={"stamp_ns": max(0, msg.header.stamp_ns + self._offset)})
        return msg

    def pump(self) -> None:
        now = self.now_ns()
        while not self.done:
            if self._next is None:
                try:
                    self._next = next(self._it)
                except StopIteration:
                    if self.loop:
                        self._start()
                        continue
                    self.done = True
                    return
            rec = self._next
            if self._t0_rec is None:
                self._t0_rec = rec.log_time_ns
                self._offset = self._t0_now - rec.publish_time_ns
            if (rec.log_time_ns - self._t0_rec) / self.rate > now - self._t0_now:
                return
            self._next = None
            try:
                msg = rec.decode()
            except HandoverError:
                continue
            if isinstance(msg, m.RgbdFrame):
                self.frames.append(self._restamp(msg))
            elif isinstance(msg, m.BodyFrame):
                self.bodies.append(self._restamp(msg))


class ReplayCamera(Camera):
    def __init__(self, source: ReplaySource) -> None:
        self.source = source

    def poll(self) -> list[m.RgbdFrame]:
        self.source.pump()
        out, self.source.frames = self.source.frames, []
        return out


class ReplayBodyTracker(BodyTracker):
    def __init__(self, source: ReplaySource) -> None:
        self.source = source

    def poll(self) -> list[m.BodyFrame]:
        self.source.pump()
        out, self.source.bodies = self.source.bodies, []
        return out


# --- Intel RealSense -------------------------------------------------------------------------


class RealSenseCamera(Camera):
    """Colour rgb8 + depth z16 aligned to colour, from the first RealSense found."""

    def __init__(self, width: int, height: int, fps: int, camera_pose: m.Pose) -> None:
        try:
            import pyrealsense2 as rs
        except ImportError:
            raise DriverError(
                "source.camera = 'realsense' needs pyrealsense2: `pip install pyrealsense2` "
                "(or `pip install -e .[realsense]`) on the camera machine"
            ) from None
        self.rs = rs
        self.pose = camera_pose
        self.pipeline = rs.pipeline()
        cfg = rs.config()
        cfg.enable_stream(rs.stream.color, width, height, rs.format.rgb8, fps)
        cfg.enable_stream(rs.stream.depth, width, height, rs.format.z16, fps)
        try:
            profile = self.pipeline.start(cfg)
        except RuntimeError as exc:
            raise DriverError(f"cannot start the RealSense at {width}x{height}@{fps}: {exc}") from None
        # depth units are device-specific (often 1 mm, 0.1 mm on some models): convert to mm
        self.depth_to_mm = profile.get_device().first_depth_sensor().get_depth_scale() * 1000.0
        self.align = rs.align(rs.stream.color)
        vp = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
        self.intrinsics = m.Intrinsics(width=vp.width, height=vp.height, fx=vp.fx, fy=vp.fy, cx=vp.ppx, cy=vp.ppy)
        self.seq = 0

    def poll(self) -> list[m.RgbdFrame]:
        frames = self.pipeline.poll_for_frames()
        if not frames:
            return []
        frames = self.align.process(frames)
        color, depth = frames.get_color_frame(), frames.get_depth_frame()
        if not color or not depth:
            return []
        d = np.asanyarray(depth.get_data())
        if abs(self.depth_to_mm - 1.0) > 1e-6:
            d = np.clip(d.astype(np.float32) * self.depth_to_mm, 0, 65535).astype(np.uint16)
        rs = self.rs
        if frames.get_frame_timestamp_domain() == rs.timestamp_domain.global_time:
            stamp = int(frames.get_timestamp() * 1e6)  # ms on the host clock
        else:
            stamp = time.time_ns()
        c = np.ascontiguousarray(np.asanyarray(color.get_data()))
        self.seq += 1
        return [m.RgbdFrame(
            header=m.Header(stamp_ns=stamp, seq=self.seq, frame_id="camera"),
            color=m.Image(encoding="rgb8", width=c.shape[1], height=c.shape[0], data=c),
            depth=np.ascontiguousarray(d), intrinsics=self.intrinsics, camera_pose=self.pose,
        )]

    def close(self) -> None:
        self.pipeline.stop()


# --- Azure Kinect ----------------------------------------------------------------------------


class K4aCamera(Camera):
    """Azure Kinect colour (720p) with depth transformed to colour, through pyk4a."""

    def __init__(self, fps: int, camera_pose: m.Pose) -> None:
        try:
            import pyk4a
        except ImportError:
            raise DriverError(
                "source.camera = 'k4a' needs pyk4a and Microsoft's Azure Kinect SDK (libk4a): install the "
                "SDK from Microsoft, then `pip install pyk4a`; neither is part of this project's install"
            ) from None
        fps_enum = {5: pyk4a.FPS.FPS_5, 15: pyk4a.FPS.FPS_15, 30: pyk4a.FPS.FPS_30}.get(fps)
        if fps_enum is None:
            raise DriverError(f"the Azure Kinect runs at 5, 15 or 30 FPS, not {fps}")
        # WFOV unbinned (the paper's mode) allows 15 FPS at most; binned WFOV runs at 30.
        depth_mode = pyk4a.DepthMode.WFOV_UNBINNED if fps <= 15 else pyk4a.DepthMode.WFOV_2X2BINNED
        self.k4a = pyk4a.PyK4A(pyk4a.Config(color_resolution=pyk4a.ColorResolution.RES_720P, depth_mode=depth_mode,
                                            camera_fps=fps_enum, synchronized_images_only=True))
        try:
            self.k4a.start()
        except Exception as exc:  # pyk4a raises its own K4AException types
            raise DriverError(f"cannot start the Azure Kinect: {exc}") from None
        K = self.k4a.calibration.get_camera_matrix(pyk4a.CalibrationType.COLOR)
        self.K = K
        self.pose = camera_pose
        self.seq = 0

    def poll(self) -> list[m.RgbdFrame]:
        cap = self.k4a.get_capture()
        if cap.color is None or cap.transformed_depth is None:
            return []
        bgr = cap.color[..., :3]
        rgb = np.ascontiguousarray(bgr[..., ::-1])
        h, w = rgb.shape[:2]
        self.seq += 1
        intr = m.Intrinsics(width=w, height=h, fx=float(self.K[0, 0]), fy=float(self.K[1, 1]),
                            cx=float(self.K[0, 2]), cy=float(self.K[1, 2]))
        return [m.RgbdFrame(
            header=m.Header(stamp_ns=time.time_ns(), seq=self.seq, frame_id="camera"),
            color=m.Image(encoding="rgb8", width=w, height=h, data=rgb),
            depth=np.ascontiguousarray(cap.transformed_depth.astype(np.uint16)), intrinsics=intr, camera_pose=self.pose,
        )]

    def close(self) -> None:
        self.k4a.stop()
