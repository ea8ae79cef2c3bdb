"""The grasp checks on the Panda model: IK, clearances from the hand, joint and Cartesian paths.

Where it sits: `services.planner.select.select_grasp` walks the candidates in cost order and asks
a `FeasibilityChecker` about each; `RobotChecker` is that checker on common/robot's kinematics,
sphere model, IK and paths (the planner builds one per process and calls `update` every tick).
Pure: numpy and common/robot, no bus.

In cost order, the first candidate that passes every check is chosen:
  1. IK of the standoff (hand frame). ``ik_mode="batched"``: vectorised `solve_ik` calls over
     the candidates in cost order, the cheapest ``ik_chunk`` (16) first and then batches 4x as
     big only while none has passed (``ik_chunk=0``: all candidates in one call); never one by
     one (the paper named IK, done grasp by grasp with Trac-IK, its bottleneck). Seeds: a grasp
     id seen before starts from its last result, converged or not (anytime IK: ``ik_iters`` per
     tick; after ``ik_fail_reseed`` failed ticks it restarts from a perturbed seed); a new one
     from the nearest pose of a `SeedBank` of well-conditioned configurations (built by FK at
     start-up, fed with solutions). ``ik_mode="paper"``: one `solve_ik_one` per candidate in
     cost order with a per-call time limit, as Trac-IK was used: the paper-profile baseline.
     Batched IK runs in two rounds: ``ik_first_iters`` (8) for every target of a batch, the rest
     of ``ik_iters`` for the unconverged only once the checks reach one of them.
     Before any IK (`RobotChecker.prefilter`, on blocks of candidates in cost order, 32 then 4x
     bigger): the checks that need only the poses, each a necessary condition of an exact check
     below, so IK and line walks go only to candidates that can pass: open-gripper sample points
     and the sphere model's gripper spheres at the standoff (clearance 2), the gripper and the
     closing region at the grasp pose (checks 2 and 5, exact), and the gripper spheres at the
     grasp line's samples up to the grasp (check 4). The sphere tests reject only what misses
     its clearance by more than ``precheck_margin_m`` (3 mm, the IK and line-walk tolerances).
  2. The standoff configuration keeps ``standoff_clearance_m`` (5 cm) from every hand point
     (the arm and hand spheres of `common.robot.collision.SphereModel`), ``table_clearance_m``
     from the table and is free of self-collision; the open gripper at the grasp pose does not
     touch the hand points (`gripper_collision`).
  3. A collision-free joint path from the current configuration to the standoff, with
     ``path_clearance_m`` (3 cm) along it (or, when the arm is already nearer the hand than
     that, never nearer than it is): the straight line first; when it is blocked, optionally a
     detour through one waypoint (`via_path`: all waypoints checked in one batch, a few ms; for
     at most ``max_via_per_tick`` candidates a tick, 0 by default, see its config entry);
     RRT-Connect (`common.robot.paths`) only when both are blocked. The RRT waits for the end
     of the tick: the checks go on down the cost order for a candidate with a straight line,
     which wins if there is one (see `finish`); only in a tick with none does the RRT run,
     for the cheapest candidates whose line was blocked (at most ``max_rrt_per_tick``, each
     within ``rrt_time_s``; the first even when the tick's budget is spent, its one chance of
     an answer), and the first that gets a path wins. A candidate whose RRT failed gets only
     the straight line for ``rrt_backoff_ticks`` ticks.
  4. A collision-free Cartesian line from the standoff to the grasp, walked at ``line_step_m``
     spacing, keeping the smaller ``line_clearance_m`` (1.5 cm) from the hand; then the push
     beyond the grasp, as far as ``push_m`` while it keeps that clearance (ours: a full 5 cm
     push drives the open fingertips into the fingers of a hand holding the object from
     behind, which HandoverSim's judge fails as hand contact). Checks 3 and 4 run line first,
     the cheaper one.
  5. (ours) No hand point lies where the pads close, at the grasp pose or at the end of the
     push (the closing region grown by ``closing_clearance_m``, 1 cm, and 5 mm more for a
     grasp that was not the choice last tick): the fingers would pinch the giver's thumb
     beside the object.
- A candidate failing a check is skipped and counted in ``Selection.rejected`` by reason.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Literal

import numpy as np

from services.planner.select import Candidates, CheckReport, Feasible

IKMode = Literal["batched", "paper"]


@dataclass(frozen=True)
class CheckParams:
    standoff_clearance_m: float = 0.05
    line_clearance_m: float = 0.015
    closing_clearance_m: float = 0.01
    line_step_m: float = 0.015
    ik_mode: IKMode = "batched"
    paper_ik_time_s: float = 0.005
    path_clearance_m: float = 0.03
    path_step_rad: float = 0.04
    rrt_time_s: float = 0.1
    max_rrt_per_tick: int = 1
    via_waypoints: int = 64
    max_via_per_tick: int = 0
    rrt_backoff_ticks: int = 5
    max_checked: int = 64
    ik_pos_tol_m: float = 1e-3
    ik_rot_tol_rad: float = 1e-2
    ik_iters: int = 20
    ik_restarts: int = 0
    ik_fail_reseed: int = 3
    ik_chunk: int = 16
    clearance_hysteresis_m: float = 0.005
    use_table: bool = True
    table: tuple[float, float, float, float, float] = (-0.30, 1.00, -0.70, 0.70, 0.0)
    table_clearance_m: float = 0.02
    tick_budget_s: float = 0.04
    precheck_margin_m: float = 0.003
    ik_first_iters: int = 8


class SeedBank:
    """Solved (pose, configuration) pairs: a new IK target starts from the nearest pose's solution.

    Damped least squares from the current configuration often stalls on a standoff turned far
    from the present hand orientation (home looks down, handover standoffs look forward); the
    grasp set is clustered, so the solution of a nearby pose is a seed a few iterations away.
    """

    def __init__(self, size: int = 2048, w_rot: float = 0.5):
        self.size, self.w_rot = size, w_rot
        self.p = np.zeros((0, 3))
        self.quat = np.zeros((0, 4))
        self.Q = np.zeros((0, 7))

    def __len__(self) -> int:
        return len(self.Q)

    def add(self, T: np.ndarray, Q: np.ndarray) -> None:
        from common.geometry import matrix_to_quat

        T = np.asarray(T, dtype=np.float64).reshape(-1, 4, 4)
        self.p = np.concatenate([self.p, T[:, :3, 3]])[-self.size:]
        self.quat = np.concatenate([self.quat, matrix_to_quat(T[:, :3, :3])])[-self.size:]
        self.Q = np.concatenate([self.Q, np.asarray(Q, dtype=np.float64).reshape(-1, 7)])[-self.size:]

    def nearest(self, T: np.ndarray) -> np.ndarray:
        """Seeds (M, 7) for targets (M, 4, 4); rows of NaN where the bank is empty."""
        from common.geometry import matrix_to_quat

        T = np.asarray(T, dtype=np.float64).reshape(-1, 4, 4)
        if not len(self):
            return np.full((len(T), 7), np.nan)
        dp = ((T[:, None, :3, 3] - self.p[None]) ** 2).sum(-1)
        dq = 1.0 - np.abs(matrix_to_quat(T[:, :3, :3]) @ self.quat.T)
        return self.Q[np.argmin(dp + self.w_rot * dq, axis=1)]


def _gripper_samples() -> np.ndarray:
    """Corners and centres of the open gripper's palm and finger boxes, in the hand frame."""
    from common.robot.gripper import gripper_boxes

    out = []
    for box in gripper_boxes():
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
        out.append(box.center + corners * box.half_extents)
        out.append(box.center[None])
    return np.concatenate(out)


_GRIPPER_SAMPLES = _gripper_samples()


class _Validity:
    """A state checker for common.robot.paths: one q -> bool, and ``batch`` for a segment.

    ``deadline`` (time.perf_counter() seconds) bounds the one-state calls: past it every state
    reads as blocked. It was there for OMPL's RRT-Connect (used until 21 Dec), which checked
    states one at a time and looked at its clock only between iterations, so a 50 ms limit
    overran to 0.5-1.5 s on real scenes and stalled the planner loop past control's 200 ms
    command watchdog. `paths.rrt_connect` checks batches and watches its own clock between
    motions; its one-state calls are the start and goal tests. Refusing states can only make the
    planner fail (no path), never accept a colliding one; ``batch`` stays exact.
    """

    def __init__(self, checker: RobotChecker, clearance: float, deadline: float | None = None):
        self.checker, self.clearance, self.deadline = checker, clearance, deadline

    def batch(self, Q: np.ndarray) -> np.ndarray:
        return self.checker.valid(Q, self.clearance)

    def __call__(self, q: np.ndarray) -> bool:
        if self.deadline is not None and time.perf_counter() > self.deadline:
            return False
        return bool(self.checker.valid(np.asarray(q, dtype=np.float64)[None], self.clearance)[0])


class RobotChecker:
    """IK, clearance and path checks of candidates on the Panda model, against one hand cloud.

    Build one per process (it holds the kinematics, the sphere model and warm IK seeds); call
    `update(q_current, hand_points)` every tick before `select_grasp(..., checker=self)`.
    """

    def __init__(self, params: CheckParams | None = None, kin=None, spheres=None):
        from common.robot.collision import SphereModel
        from common.robot.kinematics import PandaKinematics

        self.p = params or CheckParams()
        self.kin = kin or PandaKinematics()
        self.spheres = spheres or SphereModel(self.kin)
        self.q = np.array(self.kin.limits.q_home, dtype=np.float64)
        self.hand = np.zeros((0, 3))
        self._tree = None
        self.index = None
        self.table = None
        if self.p.use_table:
            from common.robot.collision import Box

            x0, x1, y0, y1, top = self.p.table
            self.table = Box(np.array([(x0 + x1) / 2, (y0 + y1) / 2, top - 0.02]),
                             np.array([(x1 - x0) / 2, (y1 - y0) / 2, 0.02]))
        self._seeds: dict[tuple[int, bool], np.ndarray] = {}
        self._fails: dict[tuple[int, bool], int] = {}
        self._rrt_backoff: dict[tuple[int, bool], int] = {}  # key -> ticks left without RRT
        self.last_ik_s = 0.0
        self._rng = np.random.default_rng(0)
        # the detour waypoints' offsets from the blocked line's midpoint: drawn once, so the same
        # scene gets the same detour every tick (a new random one each tick would hand control a
        # new path each time) and the benchmarks repeat
        k = self.p.via_waypoints
        self._via_offsets = (np.array([0.25, 0.5, 0.8])[np.arange(k) % 3][:, None]
                             * np.random.default_rng(7).normal(size=(k, 7)))
        self._q_clearance: float | None = None  # clearance of the current configuration, per update
        self._grip_c, self._grip_r = self._gripper_spheres()
        self.bank = SeedBank()
        self._prime_bank()

    def _gripper_spheres(self) -> tuple[np.ndarray, np.ndarray]:
        """The sphere model's spheres of the hand and both (locked-open) fingers, centres (G, 3)
        in the hand frame and radii (G,): rigid with the hand frame whatever q is, so the
        gripper's part of a clearance test needs a hand pose, not a configuration."""
        sm = self.spheres
        frames = self.kin.fk_all(np.asarray(self.kin.limits.q_home, dtype=np.float64))
        T_hand = frames["hand"]
        idx = [s for s, link in enumerate(sm.sphere_links) if link in ("hand", "left_finger", "right_finger")]
        centres = []
        for s in idx:
            T = frames[sm.sphere_links[s]]
            c = T[:3, :3] @ sm.local_centers[s] + T[:3, 3]
            centres.append(T_hand[:3, :3].T @ (c - T_hand[:3, 3]))
        return np.array(centres).reshape(-1, 3), np.asarray(sm.radii[idx], dtype=np.float64)

    def _prime_bank(self, n: int = 40000) -> None:
        """Seed the bank with well-conditioned configurations whose hand is in the handover zone.

        Built by forward kinematics, not IK: random configurations in the "natural" region of the
        arm (shoulder and elbow up, base, upper-arm and forearm rotations moderate, as at home;
        the wrist and flange free; a quarter anywhere), kept where the hand lies in front of the robot at handover
        height pointing away from the base, away from singularities (manipulability), and not in
        self collision. Seeds there give solutions that look like home, not the wrapped-around
        ones a uniform seed finds (which swing through the table on the way); and a
        damped-least-squares step from a near-singular seed can throw the arm far off.
        """
        rng = np.random.default_rng(1)
        lo = np.array([-1.2, -0.6, -0.8, -2.9, -1.0, 0.3, -2.8])
        hi = np.array([1.2, 1.3, 0.8, -0.7, 1.0, 3.6, 2.8])
        lim = self.kin.limits
        # a quarter anywhere in the limits: where only a wrapped solution exists, IK can still
        # find it (the path check then decides whether the arm can get there)
        n_any = n // 4
        Q = np.concatenate([rng.uniform(lo, hi, (n - n_any, 7)),
                            rng.uniform(lim.q_min + 0.1, lim.q_max - 0.1, (n_any, 7))])
        T, J = self.kin.fk_jacobian_batch(Q, "hand")
        p = T[:, :3, 3]
        zone = (p[:, 0] > 0.2) & (p[:, 0] < 0.8) & (np.abs(p[:, 1]) < 0.45) & (p[:, 2] > 0.15) & (p[:, 2] < 0.8)
        manip = np.sqrt(np.clip(np.linalg.det(J @ np.swapaxes(J, 1, 2)), 0.0, None))
        # handover standoffs approach from the robot's side: the hand's z points away from the base
        radial = p[:, :2] / np.maximum(np.linalg.norm(p[:, :2], axis=1, keepdims=True), 1e-9)
        outward = np.einsum("ni,ni->n", T[:, :2, 2], radial) > 0.0
        ok = zone & outward & (manip > 0.05)
        ok[ok] &= ~self.spheres.self_collision_batch(Q[ok])
        idx = np.flatnonzero(ok)
        idx = rng.choice(idx, size=min(self.bank.size, len(idx)), replace=False)
        self.bank.add(T[idx], Q[idx])

    def forget(self) -> None:
        """Drop what is remembered per grasp id (IK seeds, failure counts, RRT back-off): a new
        episode's grasp ids start again from 0 and name other grasps. The seed bank stays."""
        self._seeds.clear()
        self._fails.clear()
        self._rrt_backoff.clear()

    def update(self, q_current: np.ndarray, hand_points: np.ndarray) -> None:
        from common.robot.collision import PointIndex

        self.q = np.asarray(q_current, dtype=np.float64).reshape(7)
        self.hand = np.asarray(hand_points, dtype=np.float64).reshape(-1, 3)
        self.index = PointIndex(self.hand)
        self._tree = self.index.tree
        self._q_clearance = None

    # -- pieces, each usable alone (tests, bench) --

    def gripper_clearance(self, T: np.ndarray, upto: float = np.inf) -> np.ndarray:
        """Smallest signed distance (m) of the gripper's spheres (palm and open fingers, as in the
        sphere model) to the hand points, for hand poses T (N, 4, 4). Clearances beyond ``upto``
        come back as inf (the k-d tree stops looking there)."""
        T = np.asarray(T, dtype=np.float64).reshape(-1, 4, 4)
        if self._tree is None or not len(T):
            return np.full(len(T), np.inf)
        pts = (np.matmul(T[:, :3, :3], self._grip_c.T) + T[:, :3, 3:]).transpose(0, 2, 1)  # (N, G, 3)
        d, _ = self._tree.query(pts.reshape(-1, 3), k=1, distance_upper_bound=upto + float(self._grip_r.max()))
        return (d.reshape(len(T), -1) - self._grip_r).min(axis=1)

    def current_clearance(self) -> float:
        """clearance() of the current configuration, computed once per update()."""
        if self._q_clearance is None:
            self._q_clearance = float(self.clearance(self.q[None])[0])
        return self._q_clearance

    def clearance(self, Q: np.ndarray) -> np.ndarray:
        """Smallest signed distance (m) of the arm spheres to the hand points, per row of Q (K, 7)."""
        Q = np.asarray(Q, dtype=np.float64).reshape(-1, 7)
        if not len(self.hand):
            return np.full(len(Q), np.inf)
        return np.asarray(self.spheres.signed_distance_batch(Q, self.index), dtype=np.float64).reshape(len(Q))

    def valid(self, Q: np.ndarray, clearance: float) -> np.ndarray:
        """(K,) within the joint limits, ``clearance`` from the hand, off the table, no self-collision.

        One forward kinematics pass serves the three sphere tests (RRT-Connect calls this one
        configuration at a time, where the FK is most of the cost).
        """
        Q = np.asarray(Q, dtype=np.float64).reshape(-1, 7)
        ok = self.kin.limits.within(Q)
        if not ok.any():
            return ok
        pts = self.spheres.points_batch(Q)
        if len(self.hand):
            ok &= self.spheres.clear_batch(Q, self.index, clearance, pts=pts)
        if self.table is not None and ok.any():
            ok &= self.spheres.table_distance_batch(Q, self.table, pts=pts) >= self.p.table_clearance_m
        if ok.any():
            ok &= ~self.spheres.self_collision_batch(Q, pts=pts)
        return ok

    def ik_batch(self, targets: np.ndarray, keys: list[tuple[int, bool]], max_iters: int | None = None,
                 final: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Batched IK of standoffs (M, 4, 4) for candidate keys: (Q (M, 7), converged (M,)).

        ``max_iters`` defaults to ``ik_iters``. ``final=False`` is a first round: what did not
        converge keeps its progress as its seed without counting as a failed tick, and a call
        with ``final=True`` on those keys goes on from there (the rest of the iterations)."""
        from common.robot.ik import solve_ik

        seeds = np.empty((len(targets), 7))
        cold = []
        for r, k in enumerate(keys):
            s = self._seeds.get(k)
            if s is not None:
                seeds[r] = s
            else:
                cold.append(r)
        if cold:
            near = self.bank.nearest(targets[cold])
            near[np.isnan(near[:, 0])] = self.q
            for r, s in zip(cold, near):
                if self._fails.get(keys[r], 0) >= self.p.ik_fail_reseed:
                    # stuck from its usual seed for a few ticks: shake it out of the local minimum
                    s = self.kin.limits.clip(s + self._rng.normal(0.0, 0.4, 7))
                seeds[r] = s
        t0 = time.perf_counter()
        res = solve_ik(self.kin, targets, seeds, frame="hand", pos_tol=self.p.ik_pos_tol_m,
                       rot_tol=self.p.ik_rot_tol_rad, max_iters=self.p.ik_iters if max_iters is None else max_iters,
                       restarts=self.p.ik_restarts if final else 0, rng=self._rng)
        self.last_ik_s = time.perf_counter() - t0
        ok = np.asarray(res.success, dtype=bool)
        # anytime IK: a target that did not converge keeps its progress as next tick's seed (the
        # same grasp id comes back, moved by millimetres), until it failed ik_fail_reseed ticks
        for r, k in enumerate(keys):
            if ok[r]:
                self._seeds[k] = res.q[r]
                self._fails.pop(k, None)
            elif not final:
                self._seeds[k] = res.q[r]
            else:
                n_fail = self._fails.get(k, 0) + 1
                self._fails[k] = n_fail
                if n_fail < self.p.ik_fail_reseed:
                    self._seeds[k] = res.q[r]
                else:
                    self._seeds.pop(k, None)
                    if n_fail > 2 * self.p.ik_fail_reseed:
                        self._fails[k] = 0
        if ok.any():
            idx = np.flatnonzero(ok)[:: max(1, int(ok.sum()) // 16)]  # a few per tick keep it fresh
            self.bank.add(targets[idx], res.q[idx])
        return np.asarray(res.q, dtype=np.float64), ok

    def ik_one(self, target: np.ndarray, key: tuple[int, bool]) -> np.ndarray | None:
        from common.robot.ik import solve_ik_one

        seed = self._seeds.get(key)
        if seed is None:
            seed = self.bank.nearest(target[None])[0]
            if np.isnan(seed[0]):
                seed = self.q
        res = solve_ik_one(self.kin, target, seed, frame="hand", pos_tol=self.p.ik_pos_tol_m,
                           rot_tol=self.p.ik_rot_tol_rad, time_limit=self.p.paper_ik_time_s, rng=self._rng)
        if not bool(np.asarray(res.success).reshape(-1)[0]):
            return None
        return np.asarray(res.q, dtype=np.float64).reshape(7)

    def _path_validity(self, slack: float) -> "_Validity":
        need = self.p.path_clearance_m - slack
        if len(self.hand):
            need = max(0.0, min(need, self.current_clearance() - 0.005))
        return _Validity(self, need)

    def straight_path(self, q_goal: np.ndarray, slack: float = 0.0) -> np.ndarray | None:
        """[q, q_goal] when the straight joint-space line keeps the path clearance, else None.

        Every joint path (straight, detour, RRT) keeps ``path_clearance_m`` from the hand, or,
        when the arm is already closer than that (tracking a hand that came nearer), never gets
        closer than it is now (`_path_validity`)."""
        from common.robot import paths

        if paths.straight_line_free(self.q, q_goal, self._path_validity(slack), step=self.p.path_step_rad):
            return np.stack([self.q, q_goal])
        return None

    def rest_of_path_free(self, path: np.ndarray, slack: float = 0.0) -> bool:
        """True when what is left of ``path`` (K, 7), from the current configuration on, keeps
        the path clearance (`_path_validity`) from this update's hand points: the straight line
        from here to the waypoint after the nearest one, then the path's own segments.

        The arm following a checked path lies on it, so this is that path's check redone against
        the hand as it is now (a new joint path from here, as `straight_path` checks, may end at
        another IK solution and fail where this one is still clear)."""
        from common.robot import paths

        path = np.asarray(path, dtype=np.float64).reshape(-1, 7)
        if not len(path):
            return False
        k = int(np.argmin(np.max(np.abs(path - self.q), axis=1)))
        rest = np.concatenate([self.q[None], path[min(k + 1, len(path) - 1):]])
        return paths.path_free(rest, self._path_validity(slack), step=self.p.path_step_rad)

    def via_path(self, q_goal: np.ndarray, slack: float = 0.0) -> np.ndarray | None:
        """A detour of two straight segments through one waypoint (`paths.via_point_path`), or None.

        Waypoints: home, and ``via_waypoints`` random configurations about the midpoint of the
        blocked line (spreads of 0.25, 0.5 and 0.8 rad): where the arm is near the hand, the way
        round it is usually a bend of the elbow or shoulder out of the hand's side.
        """
        from common.robot import paths

        if not len(self._via_offsets):
            return None
        mid = 0.5 * (self.q + np.asarray(q_goal, dtype=np.float64))
        W = np.concatenate([np.asarray(self.kin.limits.q_home, dtype=np.float64)[None],
                            self.kin.limits.clip(mid + self._via_offsets)])
        return paths.via_point_path(self.q, q_goal, W, self._path_validity(slack), step=self.p.path_step_rad)

    def rrt_path(self, q_goal: np.ndarray, slack: float = 0.0) -> np.ndarray | None:
        """An RRT-Connect path within ``rrt_time_s`` keeping the path clearance, else None."""
        from common.robot import paths

        checker = self._path_validity(slack)
        checker.deadline = time.perf_counter() + self.p.rrt_time_s
        res = paths.rrt_connect(self.q, q_goal, checker, time_limit=self.p.rrt_time_s,
                                step=self.p.path_step_rad)
        return np.asarray(res.path, dtype=np.float64) if res.success else None

    def grasp_line(self, standoff: np.ndarray, grasp: np.ndarray, pushed: np.ndarray,
                   q_standoff: np.ndarray, slack: float = 0.0) -> tuple[np.ndarray, np.ndarray] | None:
        """The straight Cartesian line standoff -> grasp -> pushed grasp, as far as it is clear.

        Returns (joint samples (L, 7), the pose the line ends at), or None. The part up to the
        grasp pose must be reachable and keep ``line_clearance_m`` from the hand; the push beyond
        it goes as far as ``push_m`` while it stays so (the paper pushes 5 cm "assuming that the
        human will adapt"; a push that would put the fingertips into the hand stops short).

        Walked by resolved rate from the standoff solution (damped pseudo-inverse steps of
        ``line_step_m``, up to three corrections each, on single-configuration pinocchio
        Jacobians): the line is short and starts solved, so this is far cheaper than a batched IK
        of each sample, and continuous by construction (no IK branch switch half way).
        """
        kin, p = self.kin, self.p
        a = standoff[:3, 3]
        d_grasp = float(np.linalg.norm(grasp[:3, 3] - a))
        d_end = float(np.linalg.norm(pushed[:3, 3] - a))
        direction = (pushed[:3, 3] - a) / max(d_end, 1e-9)
        dists = np.unique(np.concatenate([np.arange(p.line_step_m, d_end, p.line_step_m), [d_grasp, d_end]]))
        k_grasp = int(np.searchsorted(dists, d_grasp - 1e-9))
        R_goal = standoff[:3, :3]
        q = np.array(q_standoff, dtype=np.float64)
        out = [q.copy()]
        for k, dist in enumerate(dists):
            target = a + dist * direction
            for _ in range(3):
                T = kin.fk(q, "hand")
                e = np.empty(6)
                e[:3] = target - T[:3, 3]
                Rerr = R_goal @ T[:3, :3].T
                e[3:] = 0.5 * np.array([Rerr[2, 1] - Rerr[1, 2], Rerr[0, 2] - Rerr[2, 0], Rerr[1, 0] - Rerr[0, 1]])
                if np.linalg.norm(e[:3]) < p.ik_pos_tol_m and np.linalg.norm(e[3:]) < p.ik_rot_tol_rad:
                    break
                J = kin.jacobian(q, "hand")
                q = q + J.T @ np.linalg.solve(J @ J.T + 1e-4 * np.eye(6), e)
            reached = np.linalg.norm(kin.fk(q, "hand")[:3, 3] - target) <= 2 * p.ik_pos_tol_m
            if not (reached and bool(kin.limits.within(q))):
                if k <= k_grasp:
                    return None
                break
            out.append(q.copy())
        Q = np.stack(out)
        ok = self.valid(Q, p.line_clearance_m - slack)
        # out[0] is the standoff and out[j + 1] is at dists[j]
        if not bool(np.all(ok[:k_grasp + 2])):
            return None
        last = k_grasp + 1
        while last + 1 < len(Q) and ok[last + 1]:
            last += 1
        end = standoff.copy()
        end[:3, 3] = a + (dists[last - 1] if last >= 1 else 0.0) * direction
        return Q[:last + 1], end

    def hand_between_fingers(self, grasp: np.ndarray, slack: float = 0.0) -> bool:
        """Hand points in the volume the pads sweep when they close at this pose (grown by
        ``closing_clearance_m``): closing there would pinch the giver's thumb or fingers beside the
        object, which the open-gripper and line checks cannot see (seen: five of fifteen eval
        episodes ended in hand contact as the pads closed on a thumb). Two stray depth points
        are tolerated (`gripper.pinches`, the count grasping's hand filter uses too).

        The hysteresis runs the other way from the clearances': a new choice must keep
        ``closing_clearance_m + clearance_hysteresis_m`` (1.5 cm), the grasp chosen last tick
        (``slack`` = the hysteresis) keeps its place down to ``closing_clearance_m`` (1 cm), so
        it is never kept below the safety level. A thumb beside the object, a few depth points
        moving in and out of the margin frame by frame, otherwise picks a grasp on the one frame
        it passes and drops it on the next (bench: switches while still 0.29 -> 0.17/s)."""
        from common.robot.gripper import pinches

        if not len(self.hand):
            return False
        return bool(pinches(grasp, self.hand, margin=self._closing_margin(slack)))

    def _closing_margin(self, slack: float = 0.0) -> float:
        """The closing region's margin for a new choice (``slack`` 0) or the kept one."""
        return max(0.0, self.p.closing_clearance_m + self.p.clearance_hysteresis_m - slack)

    def gripper_clear(self, grasp: np.ndarray) -> bool:
        from common.robot.gripper import gripper_collision

        if not len(self.hand):
            return True
        return not bool(np.any(gripper_collision(grasp, self.hand)))

    # -- the checker --

    def prefilter(self, cands: Candidates, order: np.ndarray, slack: np.ndarray,
                  reject) -> np.ndarray:
        """The candidates of ``order`` (cost order kept) that pass the checks needing no IK, all
        candidates at once; the others are counted in ``reject`` by reason.

        Each is a necessary condition of a later exact check, on poses the exact checks reach
        within IK tolerance, so skipping a candidate here never passes one the exact checks would
        fail, and what it rejects would fail them (within ``precheck_margin_m``, 3 mm, which
        covers the IK and line-walk tolerances; a candidate closer than the clearance by less
        than that is left to the exact check):
        - sample points of the open gripper (box corners and centres) at the standoff keep the
          standoff clearance from the hand (a sample too close proves the gripper is);
        - the sphere model's gripper spheres at the standoff keep it, less the margin;
        - the open gripper at the grasp pose touches no hand point (`gripper_collision`, exact);
        - no hand point where the pads close at the grasp pose (`hand_between_fingers`, exact);
        - the gripper spheres at every sample of the grasp line from the standoff to the grasp
          (the poses the line walk IKs) keep the line clearance, less the margin: the gripper
          is what meets the hand on the line (seen: ~90% of line failures on the sim scenes),
          and walking a line costs ~4 ms where this costs ~0.02 ms a candidate.
        """
        p = self.p
        if self._tree is None or not len(order):
            return order
        sl = slack[order]
        pts = np.einsum("mij,kj->mki", cands.standoff[order, :3, :3], _GRIPPER_SAMPLES) + cands.standoff[order, None, :3, 3]
        d, _ = self._tree.query(pts.reshape(-1, 3), k=1, distance_upper_bound=p.standoff_clearance_m)
        far = (d.reshape(len(order), -1) >= (p.standoff_clearance_m - sl)[:, None]).all(axis=1)
        far &= self.gripper_clearance(cands.standoff[order], upto=p.standoff_clearance_m) >= (
            p.standoff_clearance_m - sl - p.precheck_margin_m)
        reject("standoff_clearance", int((~far).sum()))
        order, sl = order[far], sl[far]
        if not len(order):
            return order
        from common.robot.gripper import gripper_collision, pinches

        hit = np.asarray(gripper_collision(cands.grasp[order], self.hand), dtype=bool).reshape(-1)
        reject("gripper_collision", int(hit.sum()))
        order, sl = order[~hit], sl[~hit]
        if not len(order):
            return order
        pinch = np.asarray(pinches(cands.grasp[order], self.hand, margin=self._closing_margin())).reshape(-1)
        for r in np.flatnonzero(pinch & (sl > 0)):  # the previous choice: its hysteresis
            pinch[r] = self.hand_between_fingers(cands.grasp[order[r]], sl[r])
        reject("hand_between_fingers", int(pinch.sum()))
        order, sl = order[~pinch], sl[~pinch]
        if not len(order):
            return order
        # the grasp line's samples up to the grasp pose, as `grasp_line` walks them
        a = cands.standoff[order, :3, 3]
        to_grasp = cands.grasp[order, :3, 3] - a
        d_grasp = np.linalg.norm(to_grasp, axis=1)
        steps = np.arange(0.0, float(d_grasp.max()) + p.line_step_m, p.line_step_m)
        dist = np.minimum(steps[None, :], d_grasp[:, None])  # (K, L): past the grasp = the grasp
        unit = to_grasp / np.maximum(d_grasp, 1e-9)[:, None]
        poses = np.repeat(cands.standoff[order][:, None], len(steps), axis=1)  # (K, L, 4, 4)
        poses[..., :3, 3] = a[:, None] + dist[..., None] * unit[:, None]
        clr = self.gripper_clearance(poses.reshape(-1, 4, 4), upto=p.line_clearance_m).reshape(len(order), -1)
        clear = clr.min(axis=1) >= p.line_clearance_m - sl - p.precheck_margin_m
        reject("line_blocked", int((~clear).sum()))
        return order[clear]

    def check(self, cands: Candidates, order: np.ndarray,
              prev_key: tuple[int, bool] | None = None) -> CheckReport:
        rejected: dict[str, int] = {}

        def reject(reason: str, n: int = 1) -> None:
            if n:
                rejected[reason] = rejected.get(reason, 0) + n

        p = self.p
        keys = [cands.key(i) for i in range(len(cands))]
        order = np.asarray(order, dtype=np.int64)
        # the grasp chosen last tick keeps its place unless it loses more than the hysteresis off
        # each clearance: hand-point noise alone must not flip it
        slack = np.zeros(len(cands))
        if prev_key is not None:
            slack[(cands.ids == prev_key[0]) & (cands.flipped == prev_key[1])] = p.clearance_hysteresis_m
        # the cheap tests first (`prefilter`), on blocks of candidates in cost order (32, then 4x
        # bigger), so IK and the line walks are spent only where they can matter and a scene whose
        # cheapest candidates pass does not pay for testing all of them
        def blocks():
            pos, size = 0, max(32, 2 * p.ik_chunk)
            while pos < len(order):
                yield self.prefilter(cands, order[pos:pos + size], slack, reject)
                pos, size = pos + size, size * 4

        survivors = blocks()
        pending, exhausted = np.zeros(0, dtype=np.int64), False

        n_ik_ok, checked, vias_left = 0, 0, p.max_via_per_tick
        # the cheapest candidates (up to max_rrt_per_tick) that passed every check but the
        # straight joint path, waiting for their RRT: (index, q_standoff, line, pushed)
        deferred: list[tuple[int, np.ndarray, np.ndarray, np.ndarray]] = []

        def finish(fallback: Feasible | None) -> CheckReport:
            """The tick's answer: the fallback (the first candidate in cost order with a straight
            joint path), else the first deferred candidate whose RRT succeeds, else None.

            A straight-line candidate wins over a cheaper one that needs an RRT: an RRT path is a
            random detour, shortcut but often 2-3 rad round the hand, ending in a configuration
            the straight line could not reach (seen: joint 7 at its limit), and the grasp line
            and RMPflow go on from there. While the RRT was OMPL's, it seldom succeeded in its
            50 ms, so "the cheaper candidate first" rarely fired; with batched checks it
            succeeds on most calls, and a systematic run (seed 0, 21 Dec) with that rule had 5
            successes in its first 13 episodes, four drops and a hand contact among the rest
            (the code before it, the same evening: 11 of 15). The RRT stays for ticks with no
            straight-line candidate at all (bench/planner.py's feasible_found: 0.97 -> 1.0)."""
            self._trim_seeds()
            if fallback is not None:
                return CheckReport(fallback, n_ik_ok, checked, rejected)
            for k, (i, q_s, line, pushed) in enumerate(deferred):
                # past the tick's budget only the cheapest deferred candidate gets its RRT: with
                # no straight-line candidate it is the tick's one chance of an answer (seen: the
                # bench scene whose only feasible grasp, the 84th in cost order, needs an RRT and
                # was reached after the budget), and one RRT more is rrt_time_s at most
                if k and time.perf_counter() > t_end:
                    reject("time_budget")
                    break
                path = self.rrt_path(q_s, slack[i])
                if path is not None:
                    return CheckReport(Feasible(i, q_s, path, "rrt", line, pushed), n_ik_ok, checked, rejected)
                reject("path_blocked")
                self._rrt_backoff[keys[i]] = p.rrt_backoff_ticks + 1  # counted down from the next tick
            return CheckReport(fallback, n_ik_ok, checked, rejected)

        # a candidate whose RRT just failed gets only the straight line for a few ticks: the
        # cheapest candidate is checked first every tick, and re-running its failing RRT would
        # spend every tick's budget on it (seen: 13 s of tracking, one RRT failure a tick)
        self._rrt_backoff = {k: n - 1 for k, n in self._rrt_backoff.items() if n > 1}
        # the tick's time budget: past it, no RRT is started and no further candidate is checked
        # (the loop must publish at 15 Hz; the next tick goes on from the cheapest candidates)
        t_end = time.perf_counter() + p.tick_budget_s
        # IK in batches in cost order, growing 4x each time: the cheapest candidates usually pass,
        # so the first small batch is often all a tick needs; the failures get bigger batches
        size = p.ik_chunk if p.ik_chunk > 0 else max(1, len(order))
        while True:
            while len(pending) < size and not exhausted:
                more = next(survivors, None)
                exhausted = more is None
                if more is not None:
                    pending = np.concatenate([pending, more])
            if not len(pending):
                break
            part, pending, size = pending[:size], pending[size:], size * 4
            if p.ik_mode == "batched":
                # IK in two rounds: every target of the batch gets ik_first_iters (converging
                # targets need fewer), and the unconverged get the rest of ik_iters only when the
                # checks below reach one of them, so one unreachable standoff among the cheapest
                # does not hold the whole batch for all its iterations
                first = min(p.ik_first_iters, p.ik_iters)
                Q, ok = self.ik_batch(cands.standoff[part], [keys[i] for i in part], max_iters=first,
                                      final=first >= p.ik_iters)
                resumed = first >= p.ik_iters
                n_ik_ok += int(ok.sum())
                # the standoff configurations of the batch in one validity test
                clear = np.zeros(len(part), dtype=bool)
                if ok.any():
                    clear[ok] = self.valid(Q[ok], p.standoff_clearance_m - slack[part[ok]])
            for r, i in enumerate(part):
                i = int(i)
                if checked >= p.max_checked:
                    reject("check_budget")
                    return finish(None)
                if checked and time.perf_counter() > t_end:
                    reject("time_budget")
                    return finish(None)
                if p.ik_mode == "batched":
                    if not ok[r] and not resumed:
                        rows = np.flatnonzero(~ok)
                        Q2, ok2 = self.ik_batch(cands.standoff[part[rows]], [keys[i] for i in part[rows]],
                                                max_iters=p.ik_iters - first)
                        Q[rows], ok[rows], resumed = Q2, ok2, True
                        n_ik_ok += int(ok2.sum())
                        if ok2.any():
                            clear[rows[ok2]] = self.valid(Q2[ok2], p.standoff_clearance_m - slack[part[rows[ok2]]])
                    if not ok[r]:
                        reject("no_ik")
                        continue
                    q_s, clear_i = Q[r], bool(clear[r])
                else:
                    q_s = self.ik_one(cands.standoff[i], keys[i])
                    if q_s is None:
                        reject("no_ik")
                        continue
                    n_ik_ok += 1
                    self._seeds[keys[i]] = q_s
                    clear_i = bool(self.valid(q_s[None], p.standoff_clearance_m - slack[i])[0])
                checked += 1
                if not clear_i:
                    reject("standoff_clearance")
                    continue
                walked = self.grasp_line(cands.standoff[i], cands.grasp[i], cands.pushed[i], q_s, slack[i])
                if walked is None:
                    reject("line_blocked")
                    continue
                line, pushed = walked
                # (at the grasp pose this passed the prefilter; the push may end elsewhere)
                if self.hand_between_fingers(pushed, slack[i]):
                    reject("hand_between_fingers")
                    continue
                # the joint path: the straight line now; a candidate that needs an RRT waits for
                # the end of the tick (`finish`), which runs it only if no costlier candidate has
                # a straight line, so an RRT neither replaces a straight path nor, failing or
                # overrunning, leaves the tick empty
                path, kind = self.straight_path(q_s, slack[i]), "straight"
                if path is None and vias_left > 0 and time.perf_counter() <= t_end:
                    vias_left -= 1
                    path, kind = self.via_path(q_s, slack[i]), "via"
                if path is None:
                    # past the budget only a first one (`finish` runs its RRT regardless)
                    if (len(deferred) < p.max_rrt_per_tick and keys[i] not in self._rrt_backoff
                            and (not deferred or time.perf_counter() <= t_end)):
                        deferred.append((i, q_s, line, pushed))
                    else:
                        reject("path_blocked")
                    continue
                return finish(Feasible(i, q_s, path, kind, line, pushed))
        return finish(None)

    def _trim_seeds(self) -> None:
        if len(self._seeds) > 4096:  # grasp ids keep coming: forget the oldest
            self._seeds = dict(list(self._seeds.items())[-2048:])
        if len(self._fails) > 4096:
            self._fails = dict(list(self._fails.items())[-2048:])


