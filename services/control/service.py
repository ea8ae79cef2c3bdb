"""handover-control: the control daemon (DESIGN "The pipeline", realtime machine).

Subscribes planner/command (m.MotionCommand) and control/estop (m.Estop), drives the arm through
a `RobotBackend` and publishes control/status (m.ControlStatus, 10 Hz: mode, state and why it
stopped). The only file of services/control that touches the bus.

When the planner's health token vanishes (its process died) the arm brakes at once, as the
command watchdog would 200 ms later ("planner_lost"; a command from a restarted planner clears
it like any stop).

Pacing:
- with the sim (``backend = "sim"``) the loop is paced by robot/state: each new state is one
  control tick (safety checks, RMPflow when due at ``rmp.rate_hz``, one ruckig step) and one
  m.JointCommand on robot/command. No state for ``safety.state_timeout_s`` -> stale-state stop,
  braked through ruckig at the nominal rate so the stop stays smooth while the sim still listens;
  once at rest nothing more is sent and the sim's driver holds the arm (its 50 ms rule).
- with a real arm (``backend = "panda"`` or ``"fr3"``) libfranka's 1 kHz loop runs inside the
  backend and does the interpolation; this loop runs RMPflow and the safety logic at
  ``rmp.rate_hz`` and publishes the arm's state on robot/state.

Run: ``handover-control`` (sim), ``handover-control --set backend=panda --set robot_ip=172.16.0.2``.
"""

from __future__ import annotations

import logging
import threading
import time

from common import messages as m
from common.clock import Rate
from common.service import Service, run_service
from services.control.backends import RobotBackend, backend_limits, make_backend
from services.control.config import ControlConfig
from services.control.controller import Controller

log = logging.getLogger(__name__)


class ControlService(Service):
    name = "control"
    Config = ControlConfig

    def setup(self) -> None:
        cfg: ControlConfig = self.config  # type: ignore[assignment]
        self.controller = self._new_controller()
        self.cmd_sub = self.bus.subscribe("planner/command", m.MotionCommand, queue=1)
        self.estop_sub = self.bus.subscribe("control/estop", m.Estop, queue=16)
        self.status_pub = self.bus.publisher("control/status", m.ControlStatus)
        self.backend: RobotBackend = make_backend(cfg.backend, self.bus, self.clock, cfg.robot_ip,
                                                  cfg.realtime_state_hz)
        self.state_pub = None if not self.backend.realtime else self.bus.publisher("robot/state", m.RobotState)
        self._next_status_ns = 0
        self._last_reject_log = 0.0
        self._prev_stamp: int | None = None
        self._last_src: int | None = None
        self._last_step_ns: int | None = None  # clock time of the last step sent
        self._fresh = True
        self._epoch = self.clock.epoch
        self._planner_lost = threading.Event()  # set on a zenoh thread, handled by the loop
        self.bus.watch_health(self._on_health)
        self.backend.start(self.controller)

    def _new_controller(self) -> Controller:
        cfg: ControlConfig = self.config  # type: ignore[assignment]
        return Controller(cfg, backend_limits(cfg.backend), allow_resync=cfg.backend == "sim")

    def _follow_clock_reset(self) -> None:
        """A sim clock that went back is a new world: start a fresh controller.

        The old one's safety monitor keeps the newest command and state stamps it saw, which lie
        in the old timeline's future, so its command watchdog would never fire again, and its
        commanded state belongs to the old world's arm (seen: an eval episode in which control
        reported "moving" while it held the new world's arm at home for 30 s). The sim backend
        keeps no reference to the controller; real arms run on the wall clock, which never goes
        back.
        """
        if self.clock.epoch == self._epoch:
            return
        self._epoch = self.clock.epoch
        self._restart("clock_resets", "the clock went back (a new sim world): controller restarted")

    def _state_went_back(self, st: m.RobotState) -> bool:
        """A robot state stamped before the last one is a new sim world, seen before the clock.

        The sim publishes the new world's first state before its first clock message, so the old
        controller used to take that state (the arm at home) and step its old trajectory from the
        previous world's pose: one setpoint 1.6 rad from the arm, refused by the driver as a jump
        (rejected_jump in metrics/sim, in most evaluation episodes), which libfranka would abort
        on. Now the controller restarts and the tick sends nothing; the clock reset that follows
        restarts it once more, on the new timeline, from the next state.
        """
        if self._prev_stamp is None or st.header.stamp_ns >= self._prev_stamp:
            return False
        self._restart("state_resets", "the robot state went back in time (a new sim world): controller restarted")
        return True

    def _restart(self, counter: str, message: str) -> None:
        old = self.controller
        self.controller = self._new_controller()
        if old.safety.estop_engaged:
            # an engaged e-stop outlives the world: only a release on control/estop ends it
            self.controller.on_estop(m.Estop(header=m.Header(stamp_ns=0), engage=True,
                                             reason="engaged before a new sim world"), 0)
        self._prev_stamp = None
        self._last_src = None
        self._last_step_ns = None
        self._next_status_ns = 0
        self.metrics.count(counter)
        log.info(message)

    def _on_health(self, service: str, alive: bool) -> None:
        if service == "planner" and not alive:
            self._planner_lost.set()

    # ------------------------------------------------------------------ per tick
    def _inputs(self, now_ns: int) -> None:
        c = self.controller
        if self._planner_lost.is_set():
            self._planner_lost.clear()
            c.safety.trigger("planner_lost", "the planner's process is gone", now_ns)
            self.metrics.count("planner_lost")
            log.warning("the planner is gone: braking")
        for e in self.estop_sub.drain():
            log.warning("estop %s: %s", "engaged" if e.engage else "released", e.reason)
            c.on_estop(e, now_ns)
            self.metrics.count("estop" if e.engage else "estop_release")
        cmd = self.cmd_sub.take()
        if cmd is not None:
            rej = c.on_command(cmd, now_ns)
            if rej is not None:
                self.metrics.count(f"rejected_{rej.code}")
                if time.monotonic() - self._last_reject_log > 1.0:
                    self._last_reject_log = time.monotonic()
                    log.warning("refused a %s command: %s", cmd.mode, rej.detail)

    def _outputs(self, now_ns: int) -> None:
        for req in self.controller.take_gripper_requests():
            self.backend.gripper(req)
        if now_ns >= self._next_status_ns:
            self._next_status_ns = now_ns + int(1e9 / self.config.status_hz)
            c = self.controller
            for k, v in list(c.counters.items()) + [("rejected_total", c.rejected), ("limit_hits", c.limit_hits),
                                                    ("safety_stops", c.safety.stops),
                                                    ("ruckig_failures", c.interp.failures)]:
                self.metrics.counters[k] = int(v)
            self.status_pub.put(m.ControlStatus(header=self.header("status"), **self.controller.status_fields()))

    def _sim_tick(self, timeout: float) -> bool:
        """One tick on the next robot state (or on a timeout); True when a state came."""
        cfg: ControlConfig = self.config  # type: ignore[assignment]
        st = self.backend.wait_state(timeout)
        if st is not None and self._state_went_back(st):
            return True
        self._follow_clock_reset()
        c = self.controller
        t0 = time.perf_counter()
        now = self.clock.now_ns()
        nominal = 1.0 / cfg.rate_hz
        if st is not None:
            c.on_state(st.q, st.dq, st.header.stamp_ns, st.gripper_width, st.grasped)
            if self._prev_stamp is None:
                dt = nominal
            else:
                # the state period in the robot's own clock; bounded so a gap cannot make one step huge
                dt = min(max((st.header.stamp_ns - self._prev_stamp) * 1e-9, 1e-4), 3 * nominal)
            self._prev_stamp = st.header.stamp_ns
            self._last_src = st.header.stamp_ns
        else:
            # No state: step by the time that passed on the clock in use, not by the nominal
            # period. With --sim-time a sim running slower than real time (or stalled) would
            # otherwise see the trajectory run ahead of its arm: seen, 7 wall-clock ticks while
            # the sim advanced 8 ms, then a 1.9 rad/s jump of the arm catching up.
            dt = 0.0 if self._last_step_ns is None else min(max((now - self._last_step_ns) * 1e-9, 0.0), 3 * nominal)
        self._inputs(now)
        if not c.interp.initialised:
            self._outputs(now)
            return st is not None
        c.update(now)
        if st is not None or (not c.interp.at_rest() and dt >= 0.5 * nominal):
            sp = c.step(dt)
            self.backend.send(sp, self._last_src)
            self._last_step_ns = now
        self._outputs(now)
        self.metrics.latency_ms((time.perf_counter() - t0) * 1e3)
        return st is not None

    def _realtime_tick(self) -> None:
        st = self.backend.wait_state(0.0)
        if st is not None and self.state_pub is not None:
            self.state_pub.put(st)
        now = self.clock.now_ns()
        self._inputs(now)
        t0 = time.perf_counter()
        self.controller.update(now)
        self.metrics.latency_ms((time.perf_counter() - t0) * 1e3)
        self._outputs(now)

    # ------------------------------------------------------------------ loop
    def run(self) -> None:
        """Like Service.run, but paced by robot/state (sim) or by RMPflow's rate (real arms)."""
        self.setup()
        self.bus.declare_health(self.name)
        metrics_pub = self.bus.publisher(f"metrics/{self.name}", m.ServiceMetrics)
        threading.Thread(target=self._metrics_loop, args=(metrics_pub,), daemon=True, name="metrics").start()
        cfg: ControlConfig = self.config  # type: ignore[assignment]
        try:
            if self.backend.realtime:
                rate = Rate(self.clock, cfg.rmp.rate_hz)
                while not self.stop_event.is_set():
                    self._realtime_tick()
                    self._steps += 1
                    if not rate.sleep(self.stop_event):
                        break
            else:
                nominal = 1.0 / cfg.rate_hz
                while not self.stop_event.is_set():
                    # After a missed state, tick at the nominal rate so a stale-state brake is
                    # sent at the pace its setpoints were computed for.
                    got = self._sim_tick(cfg.safety.state_timeout_s if self._fresh else nominal)
                    self._fresh = got
                    self._steps += 1
        finally:
            self.teardown()

    def teardown(self) -> None:
        backend = getattr(self, "backend", None)
        if backend is not None:
            backend.close()


def main(argv: list[str] | None = None) -> int:
    return run_service(ControlService, argv)


if __name__ == "__main__":
    raise SystemExit(main())
