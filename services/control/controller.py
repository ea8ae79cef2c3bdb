"""The control core: MotionCommands and robot states in, jerk-limited joint setpoints out.

It sits between the bus (service.py) or a real arm's 1 kHz loop (backends.py) and the pure
pieces: `safety` (accept/refuse, when to stop), `rmp` (track_pose and home), `grasp` (the
open-loop grasp line) and `trajectory` (ruckig, the last stage). No zenoh, no threads of its own.

It runs at two rates, split so a real arm's callback does only interpolation:
- `update(now_ns)` (RMPflow rate or state rate): safety checks, mode logic, one RMPflow tick when
  due; it leaves a *reference* for the fast loop: a target state to track, a planned trajectory
  to follow, or a brake;
- `step(dt)` (1 kHz on a real arm, once per robot state with the sim): one ruckig step toward
  that reference; returns the `Setpoint` to send. If the reference is older than
  `REFERENCE_TIMEOUT_S` (the update side died) it brakes on its own.

The reference is swapped as one object, so `step` running on libfranka's thread while `update`
runs on the service thread never sees half of one.

Mode semantics (common/messages.py, MotionCommand): home (RMPflow to the home configuration),
track_pose (RMPflow to `target`), follow_path (the K x 7 path as chained ruckig segments),
grasp_line (line to `target`, close, line to `retreat`; opt-in, `GraspLineConfig.close_early_margin_m`:
the close starts on the line's last stretch, timed by the command's `grasp_width`), hold (brake
and stay). The status reason
reads "<mode>:<phase>", e.g. "grasp_line:closing", "grasp_line:done", "track_pose:reached", or
the stop reason when stopped.
"""

from __future__ import annotations

import hashlib
import logging
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from common import messages as m
from common.geometry import pose_to_matrix
from common.robot.kinematics import PandaKinematics
from common.robot.limits import PANDA, JointLimits
from services.control.config import ControlConfig
from services.control.grasp import GraspPlan, plan_grasp_line
from services.control.rmp import PoseTarget, RmpFlow
from services.control.safety import Rejection, SafetyMonitor, validate_command
from services.control.trajectory import ChainedTrajectory, Interpolator, Setpoint, plan_through

log = logging.getLogger(__name__)

__all__ = ["GripperRequest", "Controller", "REFERENCE_TIMEOUT_S"]

REFERENCE_TIMEOUT_S = 0.05  # a track reference older than this (update side stalled) -> brake
_GRIPPER_OPEN = 0.08


@dataclass(frozen=True)
class GripperRequest:
    action: str  # "move" | "grasp"
    width: float
    speed: float
    force: float = 40.0


@dataclass(frozen=True)
class _Track:
    dq: np.ndarray  # target joint velocity
    t: float  # control time it was computed at
    period: float  # RMP period it is meant to be reached over


@dataclass(frozen=True)
class _Follow:
    chain: ChainedTrajectory
    t0: float


@dataclass(frozen=True)
class _Brake:
    why: str = ""


@dataclass
class _Measured:
    q: np.ndarray = field(default_factory=lambda: np.zeros(7))
    dq: np.ndarray = field(default_factory=lambda: np.zeros(7))
    gripper_width: float = 0.0
    grasped: bool = False
    stamp_ns: int = 0
    valid: bool = False


class Controller:
    """One arm's control core. Not thread-safe beyond the update/step split described above."""

    def __init__(self, cfg: ControlConfig | None = None, limits: JointLimits = PANDA,
                 kin: PandaKinematics | None = None, allow_resync: bool = True):
        self.cfg = cfg or ControlConfig()
        self.limits = limits
        self.kin = kin or PandaKinematics(limits=limits)
        self.rmp = RmpFlow(self.cfg.rmp, limits, PandaKinematics(limits=limits))
        self.interp = Interpolator(limits, self.cfg.interp)
        self.rmp.acc_limit = self.interp.lim.a_max.copy()
        self.safety = SafetyMonitor(self.cfg.safety)
        self.allow_resync = allow_resync
        self.t = 0.0  # control time (s), advanced by step()
        self.mode = "idle"
        self.phase = "waiting"
        self.rejected = 0
        self.rejections: Counter[str] = Counter()
        self.last_rejection: Rejection | None = None
        self.limit_hits = 0
        self.counters: Counter[str] = Counter()  # for the service's metrics
        self.measured = _Measured()
        self._ref: _Track | _Follow | _Brake = _Brake("start")
        self._cmd: m.MotionCommand | None = None
        self._pending: m.MotionCommand | None = None
        self._target: PoseTarget | None = None
        self._obstacles: np.ndarray | None = None
        self._path_key: bytes | None = None
        self._grasp_key: object = None
        self._grasp: GraspPlan | None = None
        self._close_started_t = 0.0
        self._close_lead_s: float | None = None  # close this long before the grasp line ends
        self._close_sent = False
        self._retreat_from_here = False
        self._width_hist: list[tuple[float, float]] = []
        self._last_rmp_t = -np.inf
        self._gripper_out: list[GripperRequest] = []
        self._gripper_action = "keep"
        self._home_tcp = PoseTarget.from_hand_pose(self.kin.fk(limits.q_home, "hand"), self.rmp.hand_to_tcp)
        self.last_rmp = None
        self._snapshot: tuple[float, Setpoint] = (0.0, self.interp.setpoint)

    # ================================================================ inputs

    def on_command(self, cmd: m.MotionCommand, now_ns: int) -> Rejection | None:
        """Accept or refuse a MotionCommand; an accepted one also feeds the watchdog."""
        rej = validate_command(cmd, self.limits, self.cfg.safety, now_ns)
        if rej is not None:
            self.rejected += 1
            self.rejections[rej.code] += 1
            self.last_rejection = rej
            return rej
        was_stopped = self.safety.stop is not None
        self.safety.command(cmd.header.stamp_ns)
        resumed = was_stopped and self.safety.stop is None
        self._cmd = cmd
        self._obstacles = None if cmd.obstacles is None else np.asarray(cmd.obstacles, dtype=np.float64)
        if self.interp.initialised:
            self._enter(cmd, resumed)
        else:
            self._pending = cmd  # nothing to plan from before the first robot state
        if cmd.gripper != "keep" and cmd.gripper != self._gripper_action and cmd.mode != "grasp_line":
            self._gripper_action = cmd.gripper
            if cmd.gripper == "open":
                self._gripper_out.append(GripperRequest("move", _GRIPPER_OPEN, self.cfg.grasp.close_speed))
            else:
                g = self.cfg.grasp
                self._gripper_out.append(GripperRequest("grasp", g.close_width, g.close_speed, g.close_force))
        return None

    def on_estop(self, msg: m.Estop, now_ns: int) -> None:
        self.safety.estop(msg.engage, now_ns, msg.reason)

    def on_state(self, q: np.ndarray, dq: np.ndarray, stamp_ns: int, gripper_width: float = 0.0,
                 grasped: bool = False) -> None:
        """A measured robot state. The first one anchors the commanded state."""
        ms = self.measured
        ms.q = np.asarray(q, dtype=np.float64).copy()
        ms.dq = np.asarray(dq, dtype=np.float64).copy()
        ms.gripper_width = float(gripper_width)
        ms.grasped = bool(grasped)
        ms.stamp_ns = int(stamp_ns)
        ms.valid = True
        self.safety.state(stamp_ns)
        if not self.interp.initialised:
            self.interp.reset(ms.q)
            self._snapshot = (self.t, self.interp.setpoint)

    def anchor(self, q: np.ndarray) -> None:
        """Restart the commanded state at rest at q (a real arm's q_d when its loop starts)."""
        self.interp.reset(np.asarray(q, dtype=np.float64))
        self._snapshot = (self.t, self.interp.setpoint)
        if not isinstance(self._ref, _Brake):
            self._ref = _Brake("anchored")

    def take_gripper_requests(self) -> list[GripperRequest]:
        out, self._gripper_out = self._gripper_out, []
        return out

    # ================================================================ mode entry

    def _enter(self, cmd: m.MotionCommand, resumed: bool) -> None:
        mode = cmd.mode
        changed = mode != self.mode or resumed
        if mode == "track_pose":
            self._target = PoseTarget.from_hand_pose(pose_to_matrix(cmd.target), self.rmp.hand_to_tcp)
            if changed:
                self._set_mode("track_pose", "tracking")
        elif mode == "home":
            if changed:
                self._set_mode("home", "moving")
        elif mode == "hold":
            if changed:
                self._set_mode("hold", "holding")
                self._ref = _Brake("hold")
        elif mode == "follow_path":
            path = np.ascontiguousarray(cmd.path, dtype=np.float64)
            key = hashlib.sha1(path.tobytes()).digest()
            if changed or key != self._path_key:
                self._path_key = key
                # Continue from the path point nearest the commanded state: a path resumed after a
                # stop must not run back to its first point.
                t0, sp = self._snapshot
                k = int(np.argmin(np.max(np.abs(path - sp.q), axis=1)))
                try:
                    chain = plan_through(path[k:], self.interp.lim, start=sp,
                                         speed_scale=self.cfg.interp.path_speed_scale)
                except ValueError as exc:
                    self._set_mode("follow_path", "failed")
                    self._ref = _Brake(str(exc))
                    return
                self._set_mode("follow_path", "moving")
                self._ref = _Follow(chain, t0)
        elif mode == "grasp_line":
            key = cmd.grasp_id if cmd.grasp_id is not None else (cmd.target.position, cmd.target.quaternion)
            same = key == self._grasp_key and self.mode == "grasp_line"
            finished = same and self.phase in ("done", "failed")
            if same and resumed and (self.phase in ("closing", "retreating") or self._close_sent):
                # Resumed after a stop with the fingers closing or closed: never approach (and
                # push into the hand) again; finish closing, or retreat from where the arm is.
                if self.phase == "retreating":
                    self._resume_retreat(cmd)
                elif self.phase == "moving":  # stopped after the early close began, short of the end
                    self._set_mode("grasp_line", "closing")
                    self._width_hist = []
                    self._ref = _Brake("closing")
                    self._retreat_from_here = True  # the planned retreat starts at the line's end
                return
            if (changed or key != self._grasp_key) and not finished:
                self._grasp_key = key
                t0, sp = self._snapshot
                plan = plan_grasp_line(self.kin, self.interp.lim, sp,
                                       pose_to_matrix(cmd.target), pose_to_matrix(cmd.retreat), self.cfg.grasp)
                self._grasp = plan
                if not plan.ok:
                    self._set_mode("grasp_line", "failed")
                    self._ref = _Brake(plan.error)
                    log.warning("grasp_line refused: %s", plan.error)
                    return
                if self._gripper_action != "open" and self.measured.gripper_width < _GRIPPER_OPEN - 0.005:
                    self._gripper_out.append(GripperRequest("move", _GRIPPER_OPEN, self.cfg.grasp.close_speed))
                self._gripper_action = "open"
                self._close_sent = self._retreat_from_here = False
                self._close_lead_s = self._early_close_lead(cmd.grasp_width)
                self._set_mode("grasp_line", "moving")
                self._ref = _Follow(plan.approach, t0)

    def _early_close_lead(self, grasp_width: float | None) -> float | None:
        """How long before the approach line ends the fingers start closing: the time they take
        from open to the grasp's width plus `close_early_margin_m` (None, the default: close
        after the line). HandoverSim's giver lets go 0.1 s after the object first touches the
        pads or the palm, and closing from open takes up to 0.4 s; but a finger that touches
        before the arm stops pushes the object off the pads, and grasping's width (the seen
        extent) is too short to time it by: off by default (the config's description)."""
        g = self.cfg.grasp
        if g.close_early_margin_m is None or grasp_width is None:
            return None
        travel = _GRIPPER_OPEN - (grasp_width + g.close_early_margin_m)
        return float(np.clip(travel / g.close_speed, 0.0, g.close_early_max_s))

    def _send_close(self) -> None:
        g = self.cfg.grasp
        self._close_sent = True
        self._close_started_t = self.t
        self._gripper_action = "close"
        self._gripper_out.append(GripperRequest("grasp", g.close_width, g.close_speed, g.close_force))

    def _resume_retreat(self, cmd: m.MotionCommand) -> None:
        t0, sp = self._snapshot
        here = self.kin.fk(sp.q, "hand")
        plan = plan_grasp_line(self.kin, self.interp.lim, sp, here, pose_to_matrix(cmd.retreat), self.cfg.grasp)
        if not plan.ok:
            self._grasp = plan
            self._set_mode("grasp_line", "failed")
            self._ref = _Brake(plan.error)
            return
        self._grasp = GraspPlan(self._grasp.approach if self._grasp else None, plan.retreat,
                                self._grasp.approach_q if self._grasp else None, plan.retreat_q)
        self._ref = _Follow(plan.retreat, t0)

    def _set_mode(self, mode: str, phase: str) -> None:
        if (mode, phase) != (self.mode, self.phase):
            log.info("mode %s:%s", mode, phase)
        self.mode = mode
        self.phase = phase

    # ================================================================ slow side

    def update(self, now_ns: int) -> None:
        """Safety checks, mode progress and (when due) one RMPflow tick; sets the reference."""
        ms = self.measured
        if not self.interp.initialised:
            return
        if self._pending is not None:
            cmd, self._pending = self._pending, None
            self._enter(cmd, True)
        tcp = self.kin.fk(ms.q, "tcp")[:3, 3] if ms.valid else None
        track_err = float(np.max(np.abs(ms.q - self.interp.q))) if ms.valid else 0.0
        stop = self.safety.check(now_ns, tcp, track_err)
        if stop is not None:
            if not isinstance(self._ref, _Brake) or self._ref.why != stop.code:
                log.warning("stopping: %s", stop.detail)
            self._ref = _Brake(stop.code)
            self._maybe_resync(now_ns)
            return
        mode = self.mode
        if mode in ("track_pose", "home"):
            self._rmp_tick()
        elif mode == "hold":
            self._ref = _Brake("hold")
            self._maybe_resync(now_ns)
        elif mode == "follow_path":
            if isinstance(self._ref, _Follow) and self.t - self._ref.t0 >= self._ref.chain.duration:
                self.phase = "done"
        elif mode == "grasp_line":
            self._grasp_progress()
        else:
            self._ref = _Brake("idle")

    def _maybe_resync(self, now_ns: int) -> None:
        # At standstill, follow the measured arm (a sim reset, someone moved it): commanding a
        # remembered position far from the real one would yank it there on the next motion.
        # Only on a fresh state: a stale one is exactly where the arm no longer is.
        ms = self.measured
        fresh = ms.valid and now_ns - ms.stamp_ns <= self.cfg.safety.state_timeout_s * 1e9
        if (self.allow_resync and fresh and self.interp.at_rest()
                and float(np.max(np.abs(ms.q - self.interp.q))) > self.cfg.safety.resync_tolerance):
            self.interp.reset(ms.q)
            self._snapshot = (self.t, self.interp.setpoint)

    def _rmp_tick(self) -> None:
        if self.t - self._last_rmp_t < 1.0 / self.cfg.rmp.rate_hz - 1e-9 and isinstance(self._ref, _Track):
            return
        if self.mode == "home":
            target = self._home_tcp
            self.rmp.posture = np.array(self.limits.q_home)
        else:
            target = self._target
        t0, sp = self._snapshot
        q, dq = sp.q, sp.dq
        res = self.rmp.evaluate(q, dq, target, self._obstacles, home=self.mode == "home")
        self.last_rmp = res
        self.counters["rmp_ticks"] += 1
        if res.saturation > 1.0:
            self.counters["rmp_saturated"] += 1  # asked for more acceleration than the limits give
        # The velocity the RMP acceleration gives after one RMP period: ruckig follows it with
        # its own (jerk-limited) acceleration, reaching it within the period.
        # T: the RMP period actually seen (ticks land on robot states, not on an exact grid).
        T = 1.0 / self.cfg.rmp.rate_hz
        if isinstance(self._ref, _Track):
            T = min(max(t0 - self._ref.t, 0.5 * T), 4.0 * T)
        self._ref = _Track(dq + res.qdd * T, t0, T)
        self._last_rmp_t = t0
        if self.mode == "home":
            near = float(np.max(np.abs(q - self.limits.q_home))) < 0.02
            self.phase = "reached" if near else "moving"
        else:
            near = res.position_error < 0.01 and res.rotation_error < 0.05
            self.phase = "reached" if near else "tracking"

    def _grasp_progress(self) -> None:
        plan = self._grasp
        if plan is None or not plan.ok:
            self._ref = _Brake("grasp_line failed")
            return
        g = self.cfg.grasp
        ref = self._ref
        if self.phase == "moving" and isinstance(ref, _Follow):
            left = ref.chain.duration - (self.t - ref.t0)
            if not self._close_sent and self._close_lead_s is not None and left <= self._close_lead_s:
                self._send_close()  # the fingers reach the object as the line ends
                self.counters["early_close"] += 1
            if left <= 0.0:
                self.phase = "closing"
                if not self._close_sent:
                    self._send_close()
                self._width_hist = []
                self._ref = _Brake("closing")
        elif self.phase == "closing":
            self._ref = _Brake("closing")
            self._width_hist.append((self.t, self.measured.gripper_width))
            self._width_hist = [(t, w) for t, w in self._width_hist if self.t - t <= g.settle_s]
            elapsed = self.t - self._close_started_t
            widths = [w for _, w in self._width_hist]
            # Closed = the width stopped changing after it moved (or the gripper says grasped).
            # A gripper whose width is read only between blocking calls (libfranka's) looks
            # still while closing; without the "moved" part it would count as closed at once.
            moved = self.measured.grasped or self.measured.gripper_width < _GRIPPER_OPEN - 0.005
            settled = (moved and elapsed >= g.settle_s + 0.05 and len(widths) > 1
                       and max(widths) - min(widths) < 0.001)
            if settled or elapsed >= g.close_timeout_s:
                self.phase = "retreating"
                if self._retreat_from_here and self._cmd is not None and self._cmd.retreat is not None:
                    self._resume_retreat(self._cmd)
                else:
                    self._ref = _Follow(plan.retreat, self.t)
        elif self.phase == "retreating" and isinstance(ref, _Follow) and self.t - ref.t0 >= ref.chain.duration:
            self.phase = "done"
            self._ref = _Brake("done")

    # ================================================================ fast side

    def step(self, dt: float) -> Setpoint:
        """One interpolation step of dt seconds toward the current reference."""
        ref = self._ref
        ip = self.interp
        t_next = self.t + dt
        if isinstance(ref, _Track):
            if t_next - ref.t > REFERENCE_TIMEOUT_S:
                sp = ip.brake(dt)
            else:
                sp = ip.track_velocity(ref.dq, dt, ref.period)
        elif isinstance(ref, _Follow):
            sp = ip.follow(ref.chain, t_next - ref.t0)
        else:
            sp = ip.brake(dt)
        self.t = t_next
        # (time, state) as one object: the update side plans from it while this thread goes on
        self._snapshot = (t_next, Setpoint(sp.q, sp.dq, sp.ddq))
        lim = self.limits
        if (np.any(sp.q < lim.q_min) or np.any(sp.q > lim.q_max) or np.any(np.abs(sp.dq) > lim.v_max)
                or np.any(np.abs(sp.ddq) > lim.a_max)):
            # Cannot happen by construction; if it does, count it and stop rather than send it on.
            self.limit_hits += 1
            self.safety.trigger("fault", "a setpoint left the joint limits", 0)
            self._ref = _Brake("fault")
        return sp

    # ================================================================ status

    @property
    def stopped_reason(self) -> str:
        stop = self.safety.stop
        return "" if stop is None else f"{stop.code}: {stop.detail}"

    def status_fields(self) -> dict:
        """Fields of a ControlStatus (without header)."""
        stop = self.safety.stop
        at_rest = self.interp.at_rest(1e-4)
        if self.safety.estop_engaged:
            state = "estop"
        elif stop is not None:
            state = "stopped" if at_rest else "stopping"
        elif self.mode in ("idle", "hold") or (self.mode == "grasp_line" and self.phase in ("done", "failed")):
            state = "idle" if at_rest else "stopping"
        else:
            state = "moving"
        if stop is not None:
            reason = f"{self.mode}:{self.phase} stopped by {stop.code}: {stop.detail}"
        else:
            reason = f"{self.mode}:{self.phase}"
            if self.mode == "grasp_line" and self._grasp is not None and not self._grasp.ok:
                reason += f" ({self._grasp.error})"
        return dict(mode=self.mode[:32], state=state, reason=reason[:256], watchdog_ok=self.safety.watchdog_ok,
                    limit_hits=self.limit_hits, rejected=self.rejected)
