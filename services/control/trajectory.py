"""The last stage of control: jerk-limited joint setpoints from ruckig (PyPI ``ruckig``).

Everything control sends to a robot leaves through an `Interpolator`: it keeps the *commanded*
joint state (q, dq, ddq) and moves it, one control period at a time, along a ruckig trajectory
that respects the robot's velocity, acceleration and jerk limits (common/robot/limits.py, scaled
by `InterpConfig`). Because every step starts a fresh trajectory at the last commanded state
(position, velocity *and* acceleration), the stream of setpoints is continuous in position,
velocity and acceleration and its jerk is bounded, which is what libfranka demands of a joint
position command stream.

The community ruckig plans state to state only (no intermediate waypoints: that is ruckig Pro),
so motions through several points are `ChainedTrajectory`: one state-to-state ruckig segment per
pair of consecutive points, with the intermediate velocities chosen here (`plan_through`).

Community ruckig does not enforce position limits (it ignores min/max_position), so the
`Interpolator` clips targets into the joint range and bounds the target velocity by the braking
distance left to the limit; `check_stream` is the independent check every test runs on the
samples.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from ruckig import ControlInterface, InputParameter, Result, Ruckig, Trajectory

from common.robot.limits import JointLimits
from services.control.config import InterpConfig

__all__ = [
    "Setpoint",
    "ScaledLimits",
    "Interpolator",
    "ChainedTrajectory",
    "plan_through",
    "StreamReport",
    "check_stream",
]

_OK = (Result.Working, Result.Finished)


@dataclass(frozen=True)
class Setpoint:
    """One commanded joint state (7,) each: the JointCommand of one control tick."""

    q: np.ndarray
    dq: np.ndarray
    ddq: np.ndarray


@dataclass(frozen=True, eq=False)
class ScaledLimits:
    """The limits ruckig plans with: the robot's, times the config's scales (all (7,))."""

    q_min: np.ndarray
    q_max: np.ndarray
    v_max: np.ndarray
    a_max: np.ndarray
    j_max: np.ndarray

    @classmethod
    def from_robot(cls, robot: JointLimits, cfg: InterpConfig) -> "ScaledLimits":
        return cls(
            q_min=robot.q_min + cfg.position_margin,
            q_max=robot.q_max - cfg.position_margin,
            v_max=robot.v_max * cfg.velocity_scale,
            a_max=robot.a_max * cfg.acceleration_scale,
            j_max=robot.j_max * cfg.jerk_scale,
        )


class _Planner:
    """One ruckig instance with its input, reused so a step allocates as little as possible."""

    def __init__(self, lim: ScaledLimits):
        self.otg = Ruckig(7)
        self.inp = InputParameter(7)
        self.traj = Trajectory(7)
        self.lim = lim
        self.inp.max_velocity = lim.v_max.tolist()
        self.inp.max_acceleration = lim.a_max.tolist()
        self.inp.max_jerk = lim.j_max.tolist()

    def plan(self, q, dq, ddq, q_target, dq_target, interface=ControlInterface.Position,
             min_duration: float | None = None) -> Trajectory | None:
        inp = self.inp
        inp.control_interface = interface
        inp.minimum_duration = min_duration
        inp.current_position = q.tolist()
        inp.current_velocity = dq.tolist()
        inp.current_acceleration = ddq.tolist()
        inp.target_position = q_target.tolist()
        inp.target_velocity = dq_target.tolist()
        inp.target_acceleration = [0.0] * 7
        res = self.otg.calculate(inp, self.traj)
        return self.traj if res in _OK else None


class Interpolator:
    """Commanded joint state, advanced by jerk-limited steps toward a target or to a stop.

    `track` moves toward a (position, velocity) target, `brake` to zero velocity as fast as the
    limits allow, `follow` samples a planned trajectory. Each returns the next `Setpoint`.
    """

    def __init__(self, robot: JointLimits, cfg: InterpConfig | None = None):
        self.cfg = cfg or InterpConfig()
        self.lim = ScaledLimits.from_robot(robot, self.cfg)
        self._planner = _Planner(self.lim)
        self._brake_planner = _Planner(self.lim)
        self.q = np.zeros(7)
        self.dq = np.zeros(7)
        self.ddq = np.zeros(7)
        self.initialised = False
        self.failures = 0  # ruckig calculations that did not succeed (each one turns into a brake)

    def reset(self, q: np.ndarray, dq: np.ndarray | None = None, ddq: np.ndarray | None = None) -> None:
        """Anchor the commanded state (at start-up or at standstill on the measured state)."""
        self.q = np.array(q, dtype=np.float64)
        self.dq = np.zeros(7) if dq is None else np.array(dq, dtype=np.float64)
        self.ddq = np.zeros(7) if ddq is None else np.array(ddq, dtype=np.float64)
        self.initialised = True

    @property
    def setpoint(self) -> Setpoint:
        return Setpoint(self.q.copy(), self.dq.copy(), self.ddq.copy())

    def at_rest(self, tol: float = 1e-6) -> bool:
        return bool(np.all(np.abs(self.dq) <= tol) and np.all(np.abs(self.ddq) <= 1e-3))

    def safe_target(self, q_target: np.ndarray, dq_target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Target clipped into the joint range, its velocity bounded so it can still stop there."""
        lim = self.lim
        qt = np.clip(q_target, lim.q_min, lim.q_max)
        # |v| <= sqrt(2 a d) toward the nearer limit: a state ruckig can still brake from before
        # the limit (community ruckig ignores position limits itself).
        room_up = np.maximum(lim.q_max - qt, 0.0)
        room_dn = np.maximum(qt - lim.q_min, 0.0)
        v_up = np.sqrt(2.0 * lim.a_max * room_up)
        v_dn = np.sqrt(2.0 * lim.a_max * room_dn)
        vt = np.clip(dq_target, -np.minimum(v_dn, lim.v_max), np.minimum(v_up, lim.v_max))
        return qt, vt

    def _advance(self, traj: Trajectory, t: float) -> Setpoint:
        p, v, a = traj.at_time(t)
        self.q = np.asarray(p)
        self.dq = np.asarray(v)
        self.ddq = np.asarray(a)
        return Setpoint(self.q, self.dq, self.ddq)

    def track(self, q_target: np.ndarray, dq_target: np.ndarray, dt: float) -> Setpoint:
        """One step of dt seconds toward the target state (time-optimal, jerk-limited)."""
        qt, vt = self.safe_target(np.asarray(q_target, dtype=np.float64), np.asarray(dq_target, dtype=np.float64))
        traj = self._planner.plan(self.q, self.dq, self.ddq, qt, vt)
        if traj is None:
            self.failures += 1
            return self.brake(dt)
        if traj.duration < dt:
            # Reached within the step: carry on at the target velocity for the rest of it, so the
            # position stream stays consistent with its velocity.
            self.q = qt + vt * (dt - traj.duration)
            self.dq = vt.copy()
            self.ddq = np.zeros(7)
            return Setpoint(self.q, self.dq, self.ddq)
        return self._advance(traj, dt)

    def track_velocity(self, dq_target: np.ndarray, dt: float, over: float | None = None) -> Setpoint:
        """One step of dt seconds toward a target velocity (ruckig's velocity interface).

        This is how RMPflow's accelerations are followed: the target velocity is the current one
        plus the RMP acceleration over one RMP period. A position target would make ruckig reach
        a point just ahead at a higher speed in minimum time, which it can only do by first
        backing off; a velocity target has no such detour. `over` (s) spreads the change over
        at least that long (the RMP period), so an RMP acceleration comes out as a smooth ramp,
        not as a pulse at the acceleration limit. Position limits are kept by bounding the target
        speed toward each limit by the braking distance left to it.
        """
        lim = self.lim
        room_up = np.maximum(lim.q_max - self.q, 0.0)
        room_dn = np.maximum(self.q - lim.q_min, 0.0)
        a_brake = 0.5 * lim.a_max  # jerk-limited braking needs more room than v^2 / 2a
        v_up = np.minimum(np.sqrt(2.0 * a_brake * room_up), lim.v_max)
        v_dn = np.minimum(np.sqrt(2.0 * a_brake * room_dn), lim.v_max)
        vt = np.minimum(np.maximum(np.asarray(dq_target, dtype=np.float64), -v_dn), v_up)
        traj = self._planner.plan(self.q, self.dq, self.ddq, self.q, vt, ControlInterface.Velocity, over)
        if traj is None:
            self.failures += 1
            return self.brake(dt)
        if traj.duration < dt:
            p, v, a = traj.at_time(traj.duration)
            self.q = np.asarray(p) + vt * (dt - traj.duration)
            self.dq = vt.copy()
            self.ddq = np.zeros(7)
            return Setpoint(self.q, self.dq, self.ddq)
        return self._advance(traj, dt)

    def brake(self, dt: float) -> Setpoint:
        """One step of dt seconds of the fastest jerk-limited stop (velocity and acceleration to 0)."""
        if self.at_rest():
            self.dq = np.zeros(7)
            self.ddq = np.zeros(7)
            return Setpoint(self.q, self.dq, self.ddq)
        traj = self._brake_planner.plan(self.q, self.dq, self.ddq, self.q, np.zeros(7), ControlInterface.Velocity)
        if traj is None:  # cannot happen with finite state within limits; hold the position then
            self.failures += 1
            self.dq = np.zeros(7)
            self.ddq = np.zeros(7)
            return Setpoint(self.q, self.dq, self.ddq)
        if traj.duration <= dt:
            sp = self._advance(traj, traj.duration)
            self.dq = np.zeros(7)
            self.ddq = np.zeros(7)
            return Setpoint(sp.q, self.dq, self.ddq)
        return self._advance(traj, dt)

    def braking_time(self) -> float:
        """Seconds a brake from the current commanded state takes."""
        if self.at_rest():
            return 0.0
        traj = self._brake_planner.plan(self.q, self.dq, self.ddq, self.q, np.zeros(7), ControlInterface.Velocity)
        return 0.0 if traj is None else float(traj.duration)

    def follow(self, chain: "ChainedTrajectory", t: float) -> Setpoint:
        """The setpoint of a planned trajectory at time t (clamped to its end)."""
        q, dq, ddq = chain.at_time(t)
        self.q, self.dq, self.ddq = q, dq, ddq
        return Setpoint(q, dq, ddq)


class ChainedTrajectory:
    """Consecutive state-to-state ruckig segments, sampled as one trajectory."""

    def __init__(self, segments: list[Trajectory]):
        if not segments:
            raise ValueError("a chained trajectory needs at least one segment")
        self.segments = segments
        self.starts = np.concatenate([[0.0], np.cumsum([s.duration for s in segments])])
        self.duration = float(self.starts[-1])

    def at_time(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t = min(max(t, 0.0), self.duration)
        k = int(np.searchsorted(self.starts, t, side="right") - 1)
        k = min(k, len(self.segments) - 1)
        p, v, a = self.segments[k].at_time(t - self.starts[k])
        return np.asarray(p), np.asarray(v), np.asarray(a)

    def sample(self, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(t, q, dq, ddq) every dt seconds, the end included."""
        ts = np.append(np.arange(0.0, self.duration, dt), self.duration)
        out = [self.at_time(t) for t in ts]
        return ts, np.array([o[0] for o in out]), np.array([o[1] for o in out]), np.array([o[2] for o in out])


def plan_through(
    points: np.ndarray,
    lim: ScaledLimits,
    start: Setpoint | None = None,
    speed_scale: float = 1.0,
) -> ChainedTrajectory:
    """Jerk-limited motion through joint points (K, 7), ending at rest at the last one.

    The first segment starts at `start` (the commanded state; default: at rest at points[0]).
    Intermediate velocities are the central differences of the points timed at the slowest
    joint's nominal speed (`speed_scale` of the scaled velocity limit), so a dense line of IK
    points is passed through without stopping at each one.
    """
    P = np.asarray(points, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 7 or len(P) < 1:
        raise ValueError(f"points must be (K, 7) with K >= 1, got {P.shape}")
    if start is None:
        start = Setpoint(P[0].copy(), np.zeros(7), np.zeros(7))
        P = P[1:] if len(P) > 1 else P
    # Points on top of the previous one would ask ruckig to be there again at speed: it can only
    # do that by backing off and returning, so they are dropped.
    keep = np.linalg.norm(np.diff(np.vstack([start.q, P]), axis=0), axis=1) > 1e-9
    keep[-1] = True
    P = P[keep]
    v_nom = lim.v_max * float(np.clip(speed_scale, 1e-3, 1.0))
    # time to cover each leg at the nominal speed of its slowest joint
    legs = np.diff(np.vstack([start.q, P]), axis=0)
    leg_t = np.maximum(np.max(np.abs(legs) / v_nom, axis=1), 1e-3)
    vel = np.zeros_like(P)
    for k in range(len(P) - 1):
        vel[k] = (legs[k] + legs[k + 1]) / (leg_t[k] + leg_t[k + 1])
        vel[k] = np.clip(vel[k], -v_nom, v_nom)
        vel[k][np.sign(legs[k]) * np.sign(legs[k + 1]) < 0] = 0.0  # a joint turning round stops there
    # Each passing speed must be reachable from the previous one within its leg, and the next one
    # (finally rest) reachable from it: v_k^2 <= v_prev^2 + 2 a d, per joint, both ways (half the
    # acceleration limit, leaving room for the jerk ramps). Otherwise ruckig would have to back
    # off for a run-up.
    # The whole vector is scaled (not clipped per joint) so the joints keep the ratios of the
    # path's direction and ruckig's time synchronisation does not have to slow some down.
    a = 0.5 * lim.a_max

    def _scale_into(v: np.ndarray, cap: np.ndarray) -> np.ndarray:
        with np.errstate(divide="ignore", invalid="ignore"):
            r = np.where(np.abs(v) > 1e-12, cap / np.abs(v), np.inf)
        return v * min(1.0, float(np.min(r)))

    prev = np.abs(start.dq)
    for k in range(len(P)):
        vel[k] = _scale_into(vel[k], np.sqrt(prev ** 2 + 2 * a * np.abs(legs[k])))
        prev = np.abs(vel[k])
    vel[-1] = 0.0
    for k in range(len(P) - 2, -1, -1):
        vel[k] = _scale_into(vel[k], np.sqrt(vel[k + 1] ** 2 + 2 * a * np.abs(legs[k + 1])))
    planner = _Planner(lim)
    segments: list[Trajectory] = []
    q, dq, ddq = start.q, start.dq, start.ddq
    for k in range(len(P)):
        qt = np.clip(P[k], lim.q_min, lim.q_max)
        traj = planner.plan(q, dq, ddq, qt, vel[k])
        if traj is None:
            raise ValueError(f"ruckig found no segment to point {k} of {len(P)}")
        segments.append(traj)
        planner.traj = Trajectory(7)  # keep the finished segment; plan the next into a fresh one
        q, dq, ddq = qt, vel[k], np.zeros(7)
    return ChainedTrajectory(segments)


@dataclass(frozen=True)
class StreamReport:
    """Worst ratios of a sampled command stream to the robot's limits (<= 1 is inside)."""

    position_ok: bool
    velocity_ratio: float
    acceleration_ratio: float
    jerk_ratio: float
    samples: int

    @property
    def ok(self) -> bool:
        return self.position_ok and max(self.velocity_ratio, self.acceleration_ratio, self.jerk_ratio) <= 1.0


def check_stream(q: np.ndarray, dt: float, robot: JointLimits, dq: np.ndarray | None = None,
                 ddq: np.ndarray | None = None) -> StreamReport:
    """Check a stream of commanded positions (T, 7) sent every dt against the robot's limits.

    Velocity, acceleration and jerk are the stream's backward differences (what libfranka sees of
    a position stream); reported dq/ddq, when given, are checked as well. Every sample counts.
    """
    q = np.asarray(q, dtype=np.float64)
    pos_ok = bool(np.all(q >= robot.q_min) and np.all(q <= robot.q_max))
    v = np.diff(q, axis=0) / dt
    a = np.diff(v, axis=0) / dt
    j = np.diff(a, axis=0) / dt
    ratios = []
    for arr, lim in ((v, robot.v_max), (a, robot.a_max), (j, robot.j_max)):
        ratios.append(float(np.max(np.abs(arr) / lim)) if len(arr) else 0.0)
    if dq is not None:
        ratios[0] = max(ratios[0], float(np.max(np.abs(dq) / robot.v_max)))
    if ddq is not None:
        ratios[1] = max(ratios[1], float(np.max(np.abs(ddq) / robot.a_max)))
    return StreamReport(pos_ok, ratios[0], ratios[1], ratios[2], len(q))
