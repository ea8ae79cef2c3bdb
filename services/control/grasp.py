"""The open-loop grasp motion of `grasp_line`: a straight line to the grasp, close, retreat.

The paper approaches a standoff pose reactively, then "initiates an open-loop grasp action:
moving to the final grasp position and closing the gripper", pushing 5 cm past the predicted
grasp (the planner already moved `target` forward). Here that is:

1. joint points every `step_m` (and at most 0.05 rad of rotation) on the straight line from the
   current hand pose to the target, from common/robot/paths.py's `cartesian_line` (each point's
   IK seeded by the previous one, so the arm stays on one branch and the hand on the line);
2. the same from the target to the retreat pose (the standoff);
3. both as chained state-to-state ruckig segments (`trajectory.plan_through`): community ruckig
   has no intermediate waypoints.

The close is the controller's (`Controller._grasp_progress`), once the line has ended, as in
the paper; opt-in (`close_early_margin_m`), it starts while the arm is still on the line, timed
by the grasp's width (measured worse: services/control/config.py).

Both lines are planned before the arm moves, so an unreachable line is refused up front.
Between the IK'd points the hand leaves the line by at most a millimetre or so (the segments
interpolate in joint space over `step_m`); tests/control/test_controller.py measures it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.robot.kinematics import PandaKinematics
from common.robot.paths import cartesian_line
from services.control.config import GraspLineConfig
from services.control.trajectory import ChainedTrajectory, ScaledLimits, Setpoint, plan_through

__all__ = ["GraspPlan", "line_points", "plan_grasp_line"]

MAX_JOINT_STEP = 0.3  # rad between neighbouring points: more is a branch switch or a singularity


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


def line_points(T0: np.ndarray, T1: np.ndarray, step_m: float, step_rad: float = 0.05) -> int:
    """How many poses (ends included) put neighbours <= step_m and <= step_rad apart."""
    dist = float(np.linalg.norm(T1[:3, 3] - T0[:3, 3]))
    R = T0[:3, :3].T @ T1[:3, :3]
    ang = float(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)))
    return max(2, int(np.ceil(max(dist / step_m, ang / step_rad))) + 1)


def plan_grasp_line(kin: PandaKinematics, lim: ScaledLimits, start: Setpoint, T_grasp: np.ndarray,
                    T_retreat: np.ndarray, cfg: GraspLineConfig) -> GraspPlan:
    """Approach line from the commanded state to the grasp pose, retreat line to the standoff.

    Poses are of the `hand` frame in base (MotionCommand.target / retreat).
    """
    T_now = kin.fk(start.q, "hand")
    lines = []
    q_seed = start.q
    for name, (A, B) in (("approach", (T_now, T_grasp)), ("retreat", (T_grasp, T_retreat))):
        path = cartesian_line(kin, q_seed, A, B, n=line_points(A, B, cfg.step_m), frame="hand",
                              max_joint_step=MAX_JOINT_STEP)
        if not path.success:
            return GraspPlan(None, None, None, None, f"{name} line unreachable: {path.reason}")
        err = float(np.max(np.linalg.norm(kin.fk_batch(path.q, "hand")[:, :3, 3] - path.poses[:, :3, 3], axis=1)))
        if err > cfg.max_ik_error_m:
            return GraspPlan(None, None, None, None, f"{name} line unreachable (IK error {err * 1000:.1f} mm)")
        lines.append(path.q[1:])  # the first point is where the line starts
        q_seed = path.q[-1]
    try:
        approach = plan_through(lines[0], lim, start=start, speed_scale=cfg.speed_scale)
        end = Setpoint(lines[0][-1].copy(), np.zeros(7), np.zeros(7))
        retreat = plan_through(lines[1], lim, start=end, speed_scale=cfg.speed_scale)
    except ValueError as exc:
        return GraspPlan(None, None, None, None, f"no jerk-limited trajectory along the line: {exc}")
    return GraspPlan(approach, retreat, lines[0], lines[1])
