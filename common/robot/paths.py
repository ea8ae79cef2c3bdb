"""Joint-space paths for the Panda: straight-line checks, RRT-Connect, Cartesian lines.

The planner uses these to move between home, standoff poses and the grasp approach (DESIGN.md:
MotionCommand modes follow_path and grasp_line): `plan_joint_path` tries the straight line first
and only plans when it is blocked; `cartesian_line` turns the final straight approach of a grasp
into joint waypoints and refuses if the IK branch jumps on the way. Control time-parameterises
the waypoints (ruckig); nothing here knows about velocities.

A state checker is any callable q (7,) -> bool ("is this configuration free?"); one that also has
a `batch(Q (N, 7)) -> (N,) bool` method is called once per segment instead of once per state.
`StateChecker` builds one from the sphere model (clouds, table, self-collision).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from common.robot.collision import Box, PointIndex, SphereModel
from common.robot.ik import solve_ik
from common.robot.kinematics import PandaKinematics
from common.robot.limits import PANDA, JointLimits

__all__ = ["PathResult", "CartesianPath", "StateChecker", "interpolate", "straight_line_free",
           "via_point_path", "shortcut", "rrt_connect", "plan_joint_path", "cartesian_line"]

IsFree = Callable[[np.ndarray], bool]
DEFAULT_STEP = 0.02  # rad: largest joint change between two checked states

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


def _batch_check(is_free: IsFree) -> Callable[[np.ndarray], np.ndarray]:
    """States (N, 7) -> (N,) free: through the checker's `batch` when it has one, else one by one."""
    batch = getattr(is_free, "batch", None)
    if batch is not None:
        return lambda Q: np.asarray(batch(Q), dtype=bool)
    return lambda Q: np.array([bool(is_free(q)) for q in Q], dtype=bool)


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
    check = _batch_check(is_free)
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


def _free_prefix(states: np.ndarray, check: Callable[[np.ndarray], np.ndarray], chunk: int = 32) -> int:
    """How many of ``states`` (in order) are free before the first blocked one; checked in
    chunks, so a segment blocked near its start costs one small batch."""
    n = 0
    while n < len(states):
        ok = check(states[n:n + chunk])
        if not ok.all():
            return n + int(np.argmin(ok))
        n += len(ok)
    return n


class _Tree:
    """An RRT's nodes (joint configurations) and each one's parent index (-1 at the root)."""

    def __init__(self, root: np.ndarray, capacity: int = 1024):
        self.q = np.empty((capacity, 7))
        self.parent = np.empty(capacity, dtype=np.int64)
        self.q[0], self.parent[0], self.n = root, -1, 1

    def nearest(self, q: np.ndarray) -> int:
        return int(np.argmin(((self.q[:self.n] - q) ** 2).sum(axis=1)))

    def add(self, q: np.ndarray, parent: int) -> int:
        if self.n == len(self.q):
            self.q = np.concatenate([self.q, np.empty_like(self.q)])
            self.parent = np.concatenate([self.parent, np.empty_like(self.parent)])
        self.q[self.n], self.parent[self.n] = q, parent
        self.n += 1
        return self.n - 1

    def branch(self, i: int) -> np.ndarray:
        """Configurations from node i back to the root."""
        out = []
        while i >= 0:
            out.append(self.q[i])
            i = int(self.parent[i])
        return np.array(out)


def rrt_connect(q0: np.ndarray, q1: np.ndarray, is_free: IsFree, time_limit: float = 0.1,
                limits: JointLimits = PANDA, step: float = DEFAULT_STEP, simplify: bool = True,
                max_extend: float = 1.0, rng: np.random.Generator | None = None) -> PathResult:
    """Plan q0 -> q1 with RRT-Connect (Kuffner and LaValle, 2000) within `time_limit` seconds,
    shortcutting included.

    Two trees, one from each end, take turns: one extends toward a uniform sample of the joint
    box by at most `max_extend` (L2, rad), keeping the free part of that motion, and the other
    then tries to reach the new node in a straight line, keeping the free part as its own new
    node (RRT-Connect's greedy CONNECT, in one step); when it gets there the two branches are the
    path. Every motion is checked at `step` resolution, its states in batches through the
    checker's `batch` when it has one: a sphere-model state costs ~0.5 ms alone and ~0.03 ms in
    a batch of 200, which is why this replaced OMPL's RRT-Connect, whose callback takes one state
    at a time (on a recorded scene needing a path round the hand, OMPL found none in the
    planner's 50 ms, this one does in about 60% of tries; bench/README.md). The returned path is
    re-checked at `step` before it is reported as a success; that check comes on top of the
    time limit.
    """
    start_time = time.perf_counter()
    deadline = start_time + time_limit
    q0, q1 = np.asarray(q0, dtype=np.float64), np.asarray(q1, dtype=np.float64)
    rng = rng if rng is not None else np.random.default_rng()
    check = _batch_check(is_free)

    def result(success: bool, path: np.ndarray, status: str) -> PathResult:
        return PathResult(success, path, time.perf_counter() - start_time, status)

    empty = np.zeros((0, 7))
    if not (limits.within(q0) and is_free(q0)):
        return result(False, empty, "invalid start")
    if not (limits.within(q1) and is_free(q1)):
        return result(False, empty, "invalid goal")
    lo, hi = np.asarray(limits.q_min, dtype=np.float64), np.asarray(limits.q_max, dtype=np.float64)

    def reach(tree: _Tree, target: np.ndarray, limit: float | None) -> tuple[int, bool]:
        """Move from the tree's nearest node toward target (at most `limit` rad; None: all the
        way); add the last free state as a node. (node index or -1, reached target)."""
        i = tree.nearest(target)
        q = tree.q[i]
        d = target - q
        dist = float(np.linalg.norm(d))
        goal = target if limit is None or dist <= limit else q + d * (limit / dist)
        states = interpolate(q, goal, step)[1:]
        free = _free_prefix(states, check)
        if free == 0:
            return -1, False
        return tree.add(states[free - 1], i), free == len(states) and goal is target

    a, b = _Tree(q0), _Tree(q1)
    a_is_start = True
    path = None
    while time.perf_counter() < deadline:
        new, _ = reach(a, lo + rng.random(7) * (hi - lo), max_extend)
        if new >= 0:
            met, reached = reach(b, a.q[new], None)
            if reached:
                half_a, half_b = a.branch(new)[::-1], b.branch(met)[1:]  # a's root .. new, then b back to its root
                path = np.concatenate([half_a, half_b])
                if not a_is_start:
                    path = path[::-1]
                break
        a, b, a_is_start = b, a, not a_is_start
    if path is None:
        return result(False, empty, "timeout")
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
