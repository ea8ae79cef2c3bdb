"""Joint-space paths for the Panda: straight-line checks, RRT-Connect (OMPL), Cartesian lines.

The planner uses these to move between home, standoff poses and the grasp approach (DESIGN.md:
MotionCommand modes follow_path and grasp_line): `plan_joint_path` tries the straight line first
and only plans when it is blocked; `cartesian_line` turns the final straight approach of a grasp
into joint waypoints and refuses if the IK branch jumps on the way. Control time-parameterises
the waypoints (ruckig); nothing here knows about velocities.

A state checker is any callable q (7,) -> bool ("is this configuration free?"); one that also has
a `batch(Q (N, 7)) -> (N,) bool` method is called once per segment instead of once per state.
`StateChecker` builds one from the sphere model (clouds, table, self-collision).

OMPL is used through its nanobind bindings (ompl >= 2.0): states come from space.allocState()
and take slice assignment, and the validity callback must return a Python bool (a numpy.bool_
makes solve() raise std::bad_cast), hence the bool(...) around every check handed to it.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from ompl import base as ob
from ompl import geometric as og
from ompl import util as ou

from common.robot.collision import Box, PointIndex, SphereModel
from common.robot.ik import solve_ik
from common.robot.kinematics import PandaKinematics
from common.robot.limits import PANDA, JointLimits

__all__ = ["PathResult", "CartesianPath", "StateChecker", "interpolate", "straight_line_free",
           "via_point_path", "shortcut", "rrt_connect", "plan_joint_path", "cartesian_line"]

IsFree = Callable[[np.ndarray], bool]
DEFAULT_STEP = 0.02  # rad: largest joint change between two checked states

ou.setLogLevel(ou.LOG_WARN)  # OMPL's Info lines on every solve would flood the service logs


@dataclass(frozen=True, eq=False)
class PathResult:
    """success; path (K, 7) waypoints from q0 to q1 (empty (0, 7) on failure); time in seconds;
    status: 'straight', 'planned', or why not ('invalid start', 'invalid goal', 'timeout', ...)."""

    success: bool
    path: np.ndarray
    time: float
    status: str


@dataclass(frozen=True, eq=False)
class CartesianPath:
    """success; q (n, 7) joint waypoints; poses (n, 4, 4) the Cartesian targets they reach;
    reason for a failure ('' on success)."""

    success: bool
    q: np.ndarray
    poses: np.ndarray
    reason: str


class StateChecker:
    """Configuration validity from the sphere model: joint limits, clearance from obstacle clouds,
    from boxes (tables) and from itself. Callable on one q, with `batch` for many."""

    def __init__(self, spheres: SphereModel, clouds: tuple[np.ndarray | PointIndex, ...] = (),
                 boxes: tuple[Box, ...] = (), clearance: float = 0.0, self_collision: bool = True,
                 limits: JointLimits = PANDA) -> None:
        self.spheres = spheres
        self.clouds = tuple(c if isinstance(c, PointIndex) else PointIndex(c) for c in clouds)
        self.boxes = tuple(boxes)
        self.clearance = float(clearance)
        self.self_collision = self_collision
        self.limits = limits

    def batch(self, Q: np.ndarray) -> np.ndarray:
        Q = np.asarray(Q, dtype=np.float64)
        ok = self.limits.within(Q)
        for cloud in self.clouds:
            ok &= self.spheres.signed_distance_batch(Q, cloud) > self.clearance
        for box in self.boxes:
            ok &= self.spheres.table_distance_batch(Q, box) > self.clearance
        if self.self_collision:
            ok &= ~self.spheres.self_collision_batch(Q)
        return ok

    def __call__(self, q: np.ndarray) -> bool:
        q = np.asarray(q, dtype=np.float64)
        if not self.limits.within(q):
            return False
        for cloud in self.clouds:
            if self.spheres.signed_distance(q, cloud) <= self.clearance:
                return False
        for box in self.boxes:
            if self.spheres.table_distance(q, box) <= self.clearance:
                return False
        return not (self.self_collision and self.spheres.self_collision(q))


def interpolate(q0: np.ndarray, q1: np.ndarray, step: float = DEFAULT_STEP) -> np.ndarray:
    """States (K, 7) from q0 to q1 inclusive, no joint changing by more than `step` between two."""
    q0, q1 = np.asarray(q0, dtype=np.float64), np.asarray(q1, dtype=np.float64)
    n = max(1, int(np.ceil(np.abs(q1 - q0).max() / step)))
    return q0 + np.linspace(0.0, 1.0, n + 1)[:, None] * (q1 - q0)


def densify(path: np.ndarray, step: float) -> np.ndarray:
    """The polyline (K, 7) with points inserted so no joint changes by more than `step` between
    two (control refuses paths with larger jumps); its own points are kept."""
    P = np.asarray(path, dtype=np.float64).reshape(-1, 7)
    if len(P) < 2:
        return P.copy()
    parts = [interpolate(a, b, step)[:-1] for a, b in zip(P[:-1], P[1:])]
    return np.concatenate(parts + [P[-1:]])


def _all_free(states: np.ndarray, is_free: IsFree) -> bool:
    batch = getattr(is_free, "batch", None)
    if batch is not None:
        return bool(np.all(batch(states)))
    return all(bool(is_free(q)) for q in states)


def straight_line_free(q0: np.ndarray, q1: np.ndarray, is_free: IsFree,
                       step: float = DEFAULT_STEP) -> bool:
    """True if every state on the joint-space segment q0 -> q1 (at `step` resolution) is free."""
    return _all_free(interpolate(q0, q1, step), is_free)


def _bisection_order(n: int) -> np.ndarray:
    """0..n in an order that halves the gaps: the middle first, then the quarters, ... (a collision
    anywhere on a segment is found after a few states, not after walking up to it)."""
    order, seen, parts = [], set(), 1
    while len(order) < n + 1:
        for k in range(parts + 1):
            i = int(round(k * n / parts))
            if i not in seen:
                seen.add(i)
                order.append(i)
        parts *= 2
    return np.asarray(order, dtype=np.int64)


def via_point_path(q0: np.ndarray, q1: np.ndarray, waypoints: np.ndarray, is_free: IsFree,
                   step: float = DEFAULT_STEP) -> np.ndarray | None:
    """The shortest path q0 -> w -> q1 of two straight segments through one of `waypoints` (K, 7)
    that is free at `step` resolution, as (3, 7); None if no waypoint gives one.

    Every waypoint is checked at once, level by level in bisection order: each round checks a
    few more states of both segments of every waypoint still alive in one batch, so the
    waypoints that collide (most) drop out after a few states. Where the straight line is
    blocked this finds a detour in milliseconds that RRT-Connect, one state at a time through
    Python, needs 100-200 ms for (the planner tries it before the RRT).
    """
    q0, q1 = np.asarray(q0, dtype=np.float64), np.asarray(q1, dtype=np.float64)
    W = np.asarray(waypoints, dtype=np.float64).reshape(-1, 7)
    if not len(W):
        return None
    batch = getattr(is_free, "batch", None)
    check = batch if batch is not None else (lambda Q: np.array([bool(is_free(q)) for q in Q]))
    length = np.linalg.norm(W - q0, axis=1) + np.linalg.norm(q1 - W, axis=1)
    W = W[np.argsort(length, kind="stable")]
    # one fraction grid for all waypoints, fine enough for the longest segment
    n = max(1, int(np.ceil(max(np.abs(W - q0).max(), np.abs(q1 - W).max()) / step)))
    ts = np.linspace(0.0, 1.0, n + 1)[_bisection_order(n)][1:]  # t = 0 is q0 (or w, below)
    alive = check(W)
    pos, size = 0, 2
    while pos < len(ts) and alive.any():
        t = ts[pos:pos + size]
        idx = np.flatnonzero(alive)
        w = W[idx][:, None, :]
        seg1 = q0 + t[None, :, None] * (w - q0)
        seg2 = w + t[None, :, None] * (q1 - w)
        ok = check(np.concatenate([seg1, seg2], axis=1).reshape(-1, 7)).reshape(len(idx), -1).all(axis=1)
        alive[idx[~ok]] = False
        pos, size = pos + size, size * 2
    if not alive.any():
        return None
    return np.stack([q0, W[int(np.flatnonzero(alive)[0])], q1])


def path_free(path: np.ndarray, is_free: IsFree, step: float = DEFAULT_STEP) -> bool:
    """True if every state on the joint-space polyline ``path`` (K, 7), each segment at ``step``
    resolution, is free."""
    return _all_free(np.concatenate([interpolate(a, b, step) for a, b in zip(path[:-1], path[1:])]),
                     is_free)


def shortcut(path: np.ndarray, is_free: IsFree, step: float = DEFAULT_STEP,
             deadline: float | None = None) -> np.ndarray:
    """Drop waypoints of a free path (K, 7) while the straight line past them stays free.

    Greedy from the start: from each kept waypoint, jump to the farthest later waypoint that is
    reachable in a straight line. Stops improving (returning what it has, still valid) at
    `deadline` (time.perf_counter() seconds). Used instead of OMPL's simplifier because that one
    only looks at the clock between whole passes, which with a slow checker overran the planning
    budget many times over.
    """
    kept = [0]
    i = 0
    last = len(path) - 1
    while i < last:
        nxt = i + 1
        for j in range(last, i + 1, -1):
            if deadline is not None and time.perf_counter() > deadline:
                break
            if straight_line_free(path[i], path[j], is_free, step):
                nxt = j
                break
        kept.append(nxt)
        i = nxt
    return path[kept]


def rrt_connect(q0: np.ndarray, q1: np.ndarray, is_free: IsFree, time_limit: float = 0.1,
                limits: JointLimits = PANDA, step: float = DEFAULT_STEP,
                simplify: bool = True) -> PathResult:
    """Plan q0 -> q1 with OMPL's RRT-Connect within `time_limit` seconds, shortcutting included.

    The returned path is re-checked at `step` before it is reported as a success; that check
    comes on top of the time limit (a few ms with the sphere model).
    """
    start_time = time.perf_counter()
    deadline = start_time + time_limit
    q0, q1 = np.asarray(q0, dtype=np.float64), np.asarray(q1, dtype=np.float64)

    def result(success: bool, path: np.ndarray, status: str) -> PathResult:
        return PathResult(success, path, time.perf_counter() - start_time, status)

    empty = np.zeros((0, 7))
    if not (limits.within(q0) and is_free(q0)):
        return result(False, empty, "invalid start")
    if not (limits.within(q1) and is_free(q1)):
        return result(False, empty, "invalid goal")
    space = ob.RealVectorStateSpace(7)
    bounds = ob.RealVectorBounds(7)
    for i in range(7):
        bounds.setLow(i, float(limits.q_min[i]))
        bounds.setHigh(i, float(limits.q_max[i]))
    space.setBounds(bounds)
    setup = og.SimpleSetup(space)
    # OMPL hands the checker a state it can index; it must get a Python bool back.
    setup.setStateValidityChecker(lambda s: bool(is_free(np.array([s[i] for i in range(7)]))))
    info = setup.getSpaceInformation()
    # Motions are checked every `step` of L2 joint distance (so no joint moves more than that).
    info.setStateValidityCheckingResolution(step / space.getMaximumExtent())
    start, goal = space.allocState(), space.allocState()
    start[0:7] = q0.tolist()
    goal[0:7] = q1.tolist()
    setup.setStartAndGoalStates(start, goal)
    setup.setPlanner(og.RRTConnect(info))
    status = setup.solve(max(deadline - time.perf_counter(), 1e-4))
    if not (bool(status) and setup.haveExactSolutionPath()):
        return result(False, empty, "timeout" if time.perf_counter() >= deadline else status.asString())
    states = setup.getSolutionPath().getStates()
    path = np.array([[s[i] for i in range(7)] for s in states])
    path[0], path[-1] = q0, q1
    if simplify:
        path = shortcut(path, is_free, step, deadline)
    if not path_free(path, is_free, step):
        return result(False, empty, "path failed re-check")
    return result(True, path, "planned")


def plan_joint_path(q0: np.ndarray, q1: np.ndarray, is_free: IsFree, time_limit: float = 0.1,
                    limits: JointLimits = PANDA, step: float = DEFAULT_STEP) -> PathResult:
    """The straight joint-space line when it is free, else RRT-Connect in what time is left."""
    start = time.perf_counter()
    q0, q1 = np.asarray(q0, dtype=np.float64), np.asarray(q1, dtype=np.float64)
    if limits.within(q0) and limits.within(q1) and straight_line_free(q0, q1, is_free, step):
        return PathResult(True, np.stack([q0, q1]), time.perf_counter() - start, "straight")
    remaining = max(time_limit - (time.perf_counter() - start), 1e-4)
    planned = rrt_connect(q0, q1, is_free, remaining, limits, step)
    return PathResult(planned.success, planned.path, time.perf_counter() - start, planned.status)


def _slerp_poses(T0: np.ndarray, T1: np.ndarray, n: int) -> np.ndarray:
    """n poses from T0 to T1: positions linear, rotations along the geodesic."""
    from scipy.spatial.transform import Rotation, Slerp

    s = np.linspace(0.0, 1.0, n)
    rotations = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([T0[:3, :3], T1[:3, :3]])))(s)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = rotations.as_matrix()
    poses[:, :3, 3] = T0[:3, 3] + s[:, None] * (T1[:3, 3] - T0[:3, 3])
    return poses


def cartesian_line(kin: PandaKinematics, q_start: np.ndarray, T_start: np.ndarray,
                   T_goal: np.ndarray, n: int = 20, frame: str = "hand",
                   max_joint_step: float = 0.15, pos_tol: float = 1e-4, rot_tol: float = 1e-3,
                   is_free: IsFree | None = None) -> CartesianPath:
    """Joint waypoints (n, 7) that move `frame` along the straight line T_start -> T_goal.

    Each waypoint is solved from the previous solution (the first from q_start), without random
    restarts, so the arm stays on one IK branch; the line fails if a waypoint has no solution,
    if any joint jumps by more than max_joint_step between neighbours (a branch switch or a
    singularity), or if `is_free` rejects a state on the way.
    """
    if n < 2:
        raise ValueError(f"a Cartesian line needs n >= 2 waypoints, got {n}")
    poses = _slerp_poses(np.asarray(T_start, dtype=np.float64), np.asarray(T_goal, dtype=np.float64), n)
    q_prev = kin.limits.clip(np.asarray(q_start, dtype=np.float64))
    qs = np.empty((n, 7))
    for k in range(n):
        sol = solve_ik(kin, poses[k][None], q_prev, frame=frame, pos_tol=pos_tol, rot_tol=rot_tol,
                       max_iters=30, restarts=0)
        if not sol.success[0]:
            return CartesianPath(False, qs[:k], poses, f"no IK solution at waypoint {k}")
        if np.abs(sol.q[0] - q_prev).max() > max_joint_step:
            return CartesianPath(False, qs[:k], poses, f"joint jump before waypoint {k}")
        qs[k] = q_prev = sol.q[0]
    if is_free is not None and not path_free(qs, is_free, DEFAULT_STEP):
        return CartesianPath(False, qs, poses, "collision on the line")
    return CartesianPath(True, qs, poses, "")
