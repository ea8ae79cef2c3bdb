"""handover-planner: grasps, clouds and robot state in; motion commands and task status out.

Subscribes grasping/grasps (m.GraspSet), perception/clouds (m.HandObjectClouds), robot/state
(m.RobotState) and sim/episode (m.EpisodeEvent: a "start" resets the task model). Publishes
planner/command (m.MotionCommand) every tick at ``rate_hz`` (15 Hz default; the paper ran at
about 10 Hz) with ``deadline_ns = now + 200 ms``, and planner/status (m.TaskStatus) when the
action, the chosen grasp or the attempt count changes. The work is `services/planner/planner.py`
(task model, grasp selection, IK and collision checks); this file only wires it to the bus.

Safety: clouds and grasps older than 0.3 s, robot state older than 20 ms (on the clock in use:
run with ``--sim-time`` in simulation) or anything stamped more than 5 ms in the future never
start or continue an approach; the counts are in metrics/planner (stale_*, future_*). When the
health token of perception or grasping vanishes (the process died), the last clouds or grasps
are forgotten at once instead of aging out: a killed producer stops the approach within a tick,
not a 0.3 s deadline later (counted as producer_lost_*).

    handover-planner --sim-time --set checks.ik_mode=paper --set selection.w_home=3
"""

from __future__ import annotations

import logging
import time

from common import messages as m
from common.service import Service, run_service
from services.planner.config import PlannerConfig
from services.planner.planner import Planner

log = logging.getLogger(__name__)


class PlannerService(Service):
    name = "planner"
    Config = PlannerConfig

    def setup(self) -> None:
        self.planner = Planner(self.config, metrics=self.metrics)  # type: ignore[arg-type]
        self.grasps = self.bus.subscribe("grasping/grasps", m.GraspSet, queue=1)
        self.clouds = self.bus.subscribe("perception/clouds", m.HandObjectClouds, queue=1)
        self.state = self.bus.subscribe("robot/state", m.RobotState, queue=1)
        self.episode = self.bus.subscribe("sim/episode", m.EpisodeEvent, queue=16)
        self.pub_command = self.bus.publisher("planner/command", m.MotionCommand)
        self.pub_status = self.bus.publisher("planner/status", m.TaskStatus)
        self._last_action = None
        self._inputs_of = {"perception": self.clouds, "grasping": self.grasps}
        self.bus.watch_health(self._on_health)
        log.info("planner: ik_mode=%s rate=%.1f Hz", self.config.checks.ik_mode, self.config.rate_hz)

    def _on_health(self, service: str, alive: bool) -> None:
        sub = self._inputs_of.get(service)
        if sub is not None and not alive:
            sub.forget()
            self.metrics.count(f"producer_lost_{service}")
            log.warning("%s is gone: its last %s are stale now", service, sub.suffix)

    def on_clock_reset(self) -> None:
        self.planner.reset()  # a new world: the task, the choice and the latched grasp are gone

    def step(self) -> None:
        t0 = time.perf_counter()
        out = self.planner.tick(self.clock.now_ns(), self.grasps.latest(), self.clouds.latest(),
                                self.state.latest(), self.episode.drain())
        self.pub_command.put(out.command)
        if out.status is not None:
            self.pub_status.put(out.status)
            if out.decision.action != self._last_action:
                log.info("task: %s (%s)", out.decision.action, out.status.reason)
                self._last_action = out.decision.action
        self.metrics.latency_ms((time.perf_counter() - t0) * 1e3)
        self.metrics.count(f"action_{out.decision.action}")


def main(argv: list[str] | None = None) -> int:
    return run_service(PlannerService, argv)


if __name__ == "__main__":
    raise SystemExit(main())
