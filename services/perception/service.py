"""handover-perception: RGBD + body tracking in, hand and object point clouds out.

Subscribes camera/rgbd, camera/body and robot/state (for removing the robot's own points);
publishes perception/clouds (`HandObjectClouds`, base frame) once per camera frame that gives
clouds. Both stamps of the output header are the RGBD frame's capture stamp (``stamp_ns`` and
``source_stamp_ns``), so downstream deadlines count from the moment the camera saw the scene.

Body frames arrive later than the image they were computed from (the Kinect tracker: ~0.2 s);
`BodyMatcher` keeps a short history and pairs each RGBD frame with the body frame nearest in
stamp, letting a frame wait for it up to ``match.wait_ms``. A frame that gives no clouds is
counted in metrics/perception under its reason: bad_frame, no_body, no_palm, no_depth,
no_object_points; undecodable frames (NaN, zero intrinsics, wrong dtypes) appear as decode errors.

    python -m services.perception.service --set segmenter=depth
    handover-perception --config perception.toml --sim-time
"""

from __future__ import annotations

import logging
from collections import deque

import numpy as np

from common import messages as m
from common.service import Service, run_service
from services.perception import drivers
from services.perception.config import PerceptionConfig
from services.perception.pipeline import BodyMatcher, Extractor, TipFilter, sphere_robot_distance
from services.perception.segment import make_segmenter

log = logging.getLogger(__name__)


def robot_distance_model():
    """common/robot's sphere model as (q, points) -> signed distances, or None if unavailable."""
    try:
        from common.robot.collision import SphereModel
    except ImportError as exc:
        log.warning("robot self-filter off: common.robot.collision is not importable (%s)", exc)
        return None
    return sphere_robot_distance(SphereModel().spheres)


class PerceptionService(Service):
    name = "perception"
    Config = PerceptionConfig

    def setup(self) -> None:
        cfg: PerceptionConfig = self.config  # type: ignore[assignment]
        self.segmenter = make_segmenter(cfg)
        log.info("segmenter: %s", self.segmenter.name)
        dist = robot_distance_model() if cfg.self_filter.enabled else None
        tips = TipFilter(cfg.crop.fingertip_smoothing, cfg.crop.fingertip_reset_m)
        self.extractor = Extractor(self.segmenter, cfg.crop, cfg.self_filter, dist, tips)
        ms = 1_000_000
        self.matcher = BodyMatcher(int(cfg.match.max_dt_ms * ms), int(cfg.match.wait_ms * ms), cfg.match.history)
        self.pending: deque[m.RgbdFrame] = deque(maxlen=16)
        self.robot_sub = self.bus.subscribe("robot/state", m.RobotState, queue=1)
        self.pub = self.bus.publisher("perception/clouds", m.HandObjectClouds)
        self.camera, self.body = self._sources(cfg)
        self.rgbd_pub = self.body_pub = None
        if cfg.source.camera != "bus" and cfg.source.publish_camera:
            self.rgbd_pub = self.bus.publisher("camera/rgbd", m.RgbdFrame)
        if cfg.source.body not in ("bus", "none") and cfg.source.publish_camera:
            self.body_pub = self.bus.publisher("camera/body", m.BodyFrame)
        self.seq = 0

    def _sources(self, cfg: PerceptionConfig) -> tuple[drivers.Camera, drivers.BodyTracker]:
        src = cfg.source
        replay = None
        if "replay" in (src.camera, src.body):
            if src.replay_path is None:
                raise drivers.DriverError("source 'replay' needs source.replay_path = 'RECORDING.mcap'")
            replay = drivers.ReplaySource(src.replay_path, self.clock.now_ns, loop=src.replay_loop)
        if src.camera == "bus":
            camera: drivers.Camera = drivers.BusCamera(self.bus.subscribe("camera/rgbd", m.RgbdFrame, queue=4))
        elif src.camera == "replay":
            camera = drivers.ReplayCamera(replay)
        elif src.camera == "realsense":
            camera = drivers.RealSenseCamera(src.width, src.height, src.fps, drivers.load_camera_pose(src.camera_pose_file))
        else:
            camera = drivers.K4aCamera(src.fps, drivers.load_camera_pose(src.camera_pose_file))
        if src.body == "bus":
            body: drivers.BodyTracker = drivers.BusBodyTracker(self.bus.subscribe("camera/body", m.BodyFrame, queue=64))
        elif src.body == "replay":
            body = drivers.ReplayBodyTracker(replay)
        else:
            body = drivers.NoBodyTracker()
        return camera, body

    def on_clock_reset(self) -> None:
        self.matcher.reset()  # the body frames of the old timeline can match nothing new

    def step(self) -> None:
        for b in self.body.poll():
            self.matcher.add(b)
            if self.body_pub is not None:
                self.body_pub.put(b)
        for f in self.camera.poll():
            self.pending.append(f)
            if self.rgbd_pub is not None:
                self.rgbd_pub.put(f)
        if not self.pending:
            return
        now = self.clock.now_ns()
        ready = None
        for i, f in enumerate(self.pending):
            status, body = self.matcher.match(f.header.stamp_ns, now)
            if status != "wait":
                ready = (i, body)
        if ready is None:
            return
        i, body = ready
        for _ in range(i):  # older frames than the newest ready one: we are behind, skip them
            self.pending.popleft()
            self.metrics.count("skipped_frames")
        frame = self.pending.popleft()
        self._process(frame, body)

    def _robot_q(self) -> np.ndarray | None:
        sf = self.config.self_filter
        if not sf.enabled:
            return None
        state = self.robot_sub.latest()
        if state is None or not self.is_fresh(state, sf.state_max_age_ms * 1e-3, "robot_state"):
            self.metrics.count("no_robot_state")
            return None
        return state.q

    def _process(self, frame: m.RgbdFrame, body: m.BodyFrame | None) -> None:
        q = self._robot_q()
        if q is None and self.config.self_filter.enabled and self.config.self_filter.require_state:
            self.metrics.count("no_robot_state_skipped")
            return
        res = self.extractor.process(frame, body, q)
        if res.reason is not None:
            self.metrics.count(res.reason)
            if res.reason == "bad_frame":
                log.warning("bad frame: %s", res.detail)
            return
        stamp = frame.header.stamp_ns
        self.seq += 1
        self.pub.put(res.message(m.Header(stamp_ns=stamp, seq=self.seq, frame_id="base", source_stamp_ns=stamp),
                                 self.config.crop.radius_m))
        self.metrics.count("published")
        if res.n_robot:
            self.metrics.count("robot_points_removed", res.n_robot)
        if res.n_hidden:
            self.metrics.count("hidden_points_kept", res.n_hidden)
        if res.n_fragment:
            self.metrics.count("fragment_points_to_hand", res.n_fragment)
        self.metrics.latency_ms((self.clock.now_ns() - stamp) * 1e-6)


def main(argv: list[str] | None = None) -> int:
    return run_service(PerceptionService, argv)


if __name__ == "__main__":
    raise SystemExit(main())
