"""handover-grasping: object/hand clouds in, a temporally consistent, hand-free grasp set out.

Subscribes perception/clouds (m.HandObjectClouds), publishes grasping/grasps (m.GraspSet: the best
`publish_best` grasps of the refined set, hand-frame poses in base, stable ids, header.source_stamp_ns
copied from the clouds). Order: by score smoothed over frames, except that the previous frame's
best stays first while it is within keep_best_margin of the top (hysteresis against flicker). The work is `services/grasping/pipeline.py`
(refinement of paper eq. 1 over the analytic or GraspNet sampler/evaluator); this file only
wires it to the bus.

Bad clouds (too few object points, NaN/inf, wider than max_extent_m, farther than max_range_m)
are dropped and counted in metrics/grasping (counters rejected and rejected_<reason>); clouds
that fail to decode at all are counted as decode errors by the bus. An empty object cloud also
clears the kept set (the object is gone). Clouds older than deadline_s are skipped (stale_clouds).

    handover-grasping --set evaluator=graspnet --set device=cpu
"""

from __future__ import annotations

import logging
import time

import numpy as np

from common import messages as m
from common.geometry import pose_to_matrix
from common.service import Service, run_service
from services.grasping.config import GraspingConfig
from services.grasping.pipeline import GraspPipeline, check_cloud, pipeline_from_config

log = logging.getLogger(__name__)


class GraspingService(Service):
    name = "grasping"
    Config = GraspingConfig

    def setup(self) -> None:
        cfg: GraspingConfig = self.config  # type: ignore[assignment]
        self.pipeline: GraspPipeline = pipeline_from_config(cfg)
        self.params = self.pipeline.params
        self.clouds = self.bus.subscribe("perception/clouds", m.HandObjectClouds, queue=1)
        self.pub = self.bus.publisher("grasping/grasps", m.GraspSet)
        self._last_warn = 0.0
        log.info("grasping: sampler=%s evaluator=%s", self.pipeline.sampler.name, self.pipeline.evaluator.name)

    def _reject(self, reason: str) -> None:
        self.metrics.count("rejected")
        self.metrics.count(reason)
        now = time.monotonic()
        if now - self._last_warn > 1.0:
            self._last_warn = now
            log.warning("cloud rejected: %s", reason)

    def on_clock_reset(self) -> None:
        self.pipeline.reset()  # a new world: the refined grasps belong to another object

    def step(self) -> None:
        msg = self.clouds.take()
        if msg is None:
            return
        cfg: GraspingConfig = self.config  # type: ignore[assignment]
        if not self.is_fresh(msg, cfg.deadline_s, "clouds"):
            return
        t0 = time.perf_counter()
        reason = check_cloud(msg.object_points, msg.hand_points, self.params)
        if reason is not None:
            if reason == "rejected_empty":
                self.pipeline.reset()
            self._reject(reason)
            return
        palm = pose_to_matrix(msg.palm)
        res = self.pipeline.process(msg.object_points, msg.hand_points, palm, msg.crop_radius_m)
        best = res.state.take(np.arange(min(cfg.publish_best, len(res.state))))
        source = msg.header.source_stamp_ns if msg.header.source_stamp_ns is not None else msg.header.stamp_ns
        out = m.GraspSet(
            header=self.header("grasps", frame_id=msg.header.frame_id, source_stamp_ns=source),
            poses=np.ascontiguousarray(best.poses, np.float64),
            scores=best.scores.astype(np.float32),
            ids=best.ids.astype(np.int64),
            widths=best.widths.astype(np.float32),
            method=f"{self.pipeline.sampler.name}+{self.pipeline.evaluator.name}",
        )
        self.pub.put(out)
        self.metrics.latency_ms((time.perf_counter() - t0) * 1e3)
        self.metrics.count("published")
        if res.refine is not None and res.refine.resampled:
            self.metrics.count("resampled_frames")
        if not len(best):
            self.metrics.count("no_grasps")


def main(argv: list[str] | None = None) -> int:
    return run_service(GraspingService, argv)


if __name__ == "__main__":
    raise SystemExit(main())
