"""The open-loop grasp motion of `grasp_line`: a straight line to the grasp, close, retreat.

The paper approaches a standoff pose reactively, then "initiates an open-loop grasp action:
moving to the final grasp position and closing the gripper", pushing 5 cm past the predicted
grasp (the planner already moved `target` forward). Here that is:

1. points every `step_m` on the straight line (position linear, orientation slerped) from the
   current hand pose to the target, IK'd one after the other (each seeded by the previous one, so
   the arm stays on one branch and the line stays straight in Cartesian space);
2. the same from the target to the retreat pose (the standoff);
3. both as chained state-to-state ruckig segments (`trajectory.plan_through`), since community
   ruckig has no intermediate waypoints.

Both lines are planned before the arm moves, so an unreachable line is refused up front. The
IK is a damped least-squares iteration on common/robot kinematics; every point is checked against
`max_ik_error_m` and the joint limits.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.geometry import matrix_to_quat, quat_to_matrix
from common.robot.kinematics import PandaKinematics
from services.control.config import GraspLineConfig
from services.control.trajectory import ChainedTrajectory, ScaledLimits, Setpoint, plan_through

__all__ = ["line_poses", "ik_along", "LineIK", "GraspPlan", "plan_grasp_line"]


def _slerp(q0: np.ndarray, q1: np.ndarray, t: np.ndarray) -> np.ndarray:
    if np.dot(q0, q1) < 0:
        q1 = -q1
    d = float(np.clip(np.dot(q0, q1), -1.0, 1.0))
    if d > 0.9995:
        out = q0[None] + t[:, None] * (q1 - q0)[None]
    else:
        th = np.arccos(d)
        out = (np.sin((1 - t) * th)[:, None] * q0 + np.sin(t * th)[:, None] * q1) / np.sin(th)
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def line_poses(T0: np.ndarray, T1: np.ndarray, step_m: float, step_rad: float = 0.05) -> np.ndarray:
    """Poses (K, 4, 4) from T0 (excluded) to T1 (included) on the straight line, <= step_m apart."""
    dist = float(np.linalg.norm(T1[:3, 3] - T0[:3, 3]))
    R = T0[:3, :3].T @ T1[:3, :3]
    ang = float(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)))
    k = max(1, int(np.ceil(max(dist / step_m, ang / step_rad))))
    t = np.arange(1, k + 1) / k
    quats = _slerp(matrix_to_quat(T0[:3, :3]), matrix_to_quat(T1[:3, :3]), t)
    out = np.tile(np.eye(4), (k, 1, 1))
    out[:, :3, :3] = quat_to_matrix(quats)
    out[:, :3, 3] = T0[:3, 3][None] + t[:, None] * (T1[:3, 3] - T0[:3, 3])[None]
    return out


@dataclass(frozen=True)
class LineIK:
    q: np.ndarray  # (K, 7)
    pos_err: np.ndarray  # (K,) m
    rot_err: np.ndarray  # (K,) rad
    ok: bool


def _pose_error(T: np.ndarray, T_goal: np.ndarray) -> np.ndarray:
    dp = T_goal[:3, 3] - T[:3, 3]
    Re = T_goal[:3, :3] @ T[:3, :3].T
    # rotation vector of Re (small angles along a dense line; the log map is exact anyway)
    ang = np.arccos(np.clip((np.trace(Re) - 1) / 2, -1.0, 1.0))
    w = np.array([Re[2, 1] - Re[1, 2], Re[0, 2] - Re[2, 0], Re[1, 0] - Re[0, 1]])
    if ang < 1e-9:
        rv = 0.5 * w
    else:
        rv = w * (ang / (2 * np.sin(ang)))
    return np.concatenate([dp, rv])


def ik_along(kin: PandaKinematics, q_seed: np.ndarray, poses: np.ndarray, frame: str = "hand",
             iters: int = 30, damping: float = 1e-3, tol: float = 1e-5) -> LineIK:
    """IK of each pose in turn, each seeded by the previous solution (damped least squares)."""
    lim = kin.limits
    q = np.array(q_seed, dtype=np.float64)
    Q = np.empty((len(poses), 7))
    pe = np.empty(len(poses))
    re = np.empty(len(poses))
    for k, T_goal in enumerate(poses):
        for _ in range(iters):
            e = _pose_error(kin.fk(q, frame), T_goal)
            if np.linalg.norm(e[:3]) < tol and np.linalg.norm(e[3:]) < 10 * tol:
                break
            J = kin.jacobian(q, frame)
            dq = J.T @ np.linalg.solve(J @ J.T + damping * np.eye(6), e)
            q = lim.clip(q + dq)
        e = _pose_error(kin.fk(q, frame), T_goal)
        Q[k] = q
        pe[k] = float(np.linalg.norm(e[:3]))
        re[k] = float(np.linalg.norm(e[3:]))
    return LineIK(Q, pe, re, True)


@dataclass(frozen=True)
class GraspPlan:
    """The two jerk-limited lines of a grasp, or why there are none."""

    approach: ChainedTrajectory | None
    retreat: ChainedTrajectory | None
    approach_q: np.ndarray | None  # (K, 7) IK'd points, for checks
    retreat_q: np.ndarray | None
    error: str = ""

    @property
    def ok(self) -> bool:
        return not self.error


def plan_grasp_line(kin: PandaKinematics, lim: ScaledLimits, start: Setpoint, T_grasp: np.ndarray,
                    T_retreat: np.ndarray, cfg: GraspLineConfig) -> GraspPlan:
    """Approach line from the commanded state to the grasp pose, retreat line to the standoff.

    Poses are of the `hand` frame in base (MotionCommand.target / retreat).
    """
    T_now = kin.fk(start.q, "hand")
    lines = []
    q_seed = start.q
    for name, (A, B) in (("approach", (T_now, T_grasp)), ("retreat", (T_grasp, T_retreat))):
        poses = line_poses(A, B, cfg.step_m)
        ik = ik_along(kin, q_seed, poses)
        worst = float(np.max(ik.pos_err))
        if worst > cfg.max_ik_error_m or float(np.max(ik.rot_err)) > 0.05:
            return GraspPlan(None, None, None, None,
                             f"{name} line unreachable (IK error {worst * 1000:.1f} mm)")
        if np.max(np.abs(np.diff(np.vstack([q_seed, ik.q]), axis=0))) > 0.3:
            return GraspPlan(None, None, None, None, f"{name} line passes a singularity or flips the arm")
        lines.append(ik.q)
        q_seed = ik.q[-1]
    try:
        approach = plan_through(lines[0], lim, start=start, speed_scale=cfg.speed_scale)
        end = Setpoint(lines[0][-1], np.zeros(7), np.zeros(7))
        retreat = plan_through(lines[1], lim, start=end, speed_scale=cfg.speed_scale)
    except ValueError as exc:
        return GraspPlan(None, None, None, None, f"no jerk-limited trajectory along the line: {exc}")
    return GraspPlan(approach, retreat, lines[0], lines[1])
