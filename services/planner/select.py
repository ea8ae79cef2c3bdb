"""Grasp selection for reactive handovers: flip, standoff, cost, then IK and collision checks.

Where it sits: every planner tick, the service hands the latest grasp set (hand-frame poses in
base, GraspNet scores, stable ids), the previous choice and the home pose to `select_grasp`; the
`Selection` it returns names the grasp the robot approaches (its standoff, its pushed-in grasp
pose, the IK solution and the checked paths). Pure: numpy and common/robot, no bus.

The paper ("Grasp Selection for Reactive Handovers"), and what this implementation chose where
the printed text cannot be taken literally:

- Every grasp is also tried turned 180 degrees about its own z (the Panda's two fingers are
  symmetric), doubling the candidates (`common.robot.gripper.flip_about_z`).
- The standoff ("approach") pose is ``standoff_m`` = 10 cm back along the grasp's z; the robot
  tracks it while following the hand. The grasp the robot finally drives to is pushed
  ``push_m`` = 5 cm forward along z ("to ensure a firm grasp").
- Cost over the standoffs, lower is better::

      C = w_s * max(s_min - s, 0) + w_prev * d(x_appr, x_prev) + w_home * d(x_appr, x_home)
      d(x1, x2) = ||p1 - p2||^2 + w_q * (1 - |<q1, q2>|)

  The paper prints ``w_s * min(s - s_min, 0)``, which is negative below s_min and so would make
  poor grasps *cheaper*; the stated intent (s_min is "the minimum acceptable grasp score") is a
  penalty growing as the score falls below s_min, which is ``-w_s * min(s - s_min, 0)`` as
  written above; scores above s_min are not told apart (as printed). The quaternion term takes
  ``|<q1, q2>|`` because q and -q are one rotation (`common.geometry.pose_distance`). With no
  previous choice the w_prev term is 0. Weights as the paper: w_s = 1, w_q = 0.1, w_home = 5,
  w_prev = 5; s_min = 0.5 is ours (the paper gives no value).
- Hysteresis (ours): the previous choice (same grasp id, same flip) is ranked as if it cost
  ``switch_margin`` (0.03) less. The refinement moves every grasp by up to 2 cm a frame, so two
  near-identical grasps trade places on the w_prev term alone; without the margin the chosen id
  changes several times a second while the hand is still. A turned object changes the cost by
  far more than the margin, so the robot still re-chooses (bench: switch_after_rotation).
  Likewise the previous choice keeps its place while it loses no more than
  ``clearance_hysteresis_m`` (5 mm) of either clearance (a new choice must keep them whole), and
  the planner smooths each grasp id's score over frames (``score_memory``; the evaluator's score
  of one grasp jumps by tenths from frame to frame), both so that noise alone does not switch.
- Score floor (ours, opt-in, off by default: measured worse end to end, the config's text):
  candidates scored under ``min_score`` are not taken. The planner sets it for the first
  ``min_score_patience_s`` (3 s) after the object is presented and lifts it after
  (`Planner._weights_now`): early on, a near-zero grasp is often the nearest feasible one while
  better ones are blocked by the hand for a moment, and such attempts failed half the time.
- Then, in cost order, the first candidate that passes every check is chosen. The checks (IK,
  clearances, joint and Cartesian paths on the Panda model) are `services.planner.checks`'s
  `RobotChecker`, behind the `FeasibilityChecker` protocol here; the list is in its docstring.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Protocol

import numpy as np

from common.geometry import pose_distance, rotation_angle


@dataclass(frozen=True)
class SelectionWeights:
    w_s: float = 1.0
    w_q: float = 0.1
    w_home: float = 5.0
    w_prev: float = 5.0
    s_min: float = 0.5
    standoff_m: float = 0.10
    push_m: float = 0.05
    flip: bool = True
    score_memory: float = 0.7
    switch_margin: float = 0.03
    min_score_share: float = 0.0
    min_score: float = 0.0
    min_score_patience_s: float = 0.0


def translate_z(T: np.ndarray, dz: float) -> np.ndarray:
    """Poses (..., 4, 4) moved dz along their own z axis."""
    out = np.array(T, dtype=np.float64, copy=True)
    out[..., :3, 3] += dz * out[..., :3, 2]
    return out


def _flip_about_z(T: np.ndarray) -> np.ndarray:
    from common.robot.gripper import flip_about_z

    return np.asarray(flip_about_z(T), dtype=np.float64)


@dataclass(frozen=True)
class Candidates:
    """Grasps after flipping: M = N (no flip) or 2N rows; row i < N is grasp i, row N + i its flip."""

    grasp: np.ndarray  # (M, 4, 4) hand pose at closing
    standoff: np.ndarray  # (M, 4, 4)
    pushed: np.ndarray  # (M, 4, 4) grasp pushed forward: where grasp_line drives to
    score: np.ndarray  # (M,)
    ids: np.ndarray  # (M,) grasp id of the source grasp
    flipped: np.ndarray  # (M,) bool

    def __len__(self) -> int:
        return len(self.score)

    def key(self, i: int) -> tuple[int, bool]:
        return int(self.ids[i]), bool(self.flipped[i])


def make_candidates(grasps: np.ndarray, scores: np.ndarray, ids: np.ndarray | None,
                    w: SelectionWeights) -> Candidates:
    grasps = np.asarray(grasps, dtype=np.float64).reshape(-1, 4, 4)
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    if len(scores) != len(grasps):
        raise ValueError(f"{len(scores)} scores for {len(grasps)} grasps")
    ids = np.arange(len(grasps), dtype=np.int64) if ids is None else np.asarray(ids, dtype=np.int64)
    flipped = np.zeros(len(grasps), dtype=bool)
    if w.flip and len(grasps):
        grasps = np.concatenate([grasps, _flip_about_z(grasps)])
        scores = np.concatenate([scores, scores])
        ids = np.concatenate([ids, ids])
        flipped = np.concatenate([flipped, ~flipped])
    return Candidates(
        grasp=grasps, standoff=translate_z(grasps, -w.standoff_m), pushed=translate_z(grasps, w.push_m),
        score=scores, ids=ids, flipped=flipped,
    )


def grasp_cost(standoffs: np.ndarray, scores: np.ndarray, prev: np.ndarray | None,
               home: np.ndarray | None, w: SelectionWeights) -> np.ndarray:
    """The paper's cost C of each standoff (M,), with the sign and |<q1,q2>| it means (module doc)."""
    standoffs = np.asarray(standoffs, dtype=np.float64).reshape(-1, 4, 4)
    cost = w.w_s * np.maximum(w.s_min - np.asarray(scores, dtype=np.float64), 0.0)
    if prev is not None:
        cost = cost + w.w_prev * pose_distance(standoffs, np.asarray(prev, dtype=np.float64), w.w_q)
    if home is not None:
        cost = cost + w.w_home * pose_distance(standoffs, np.asarray(home, dtype=np.float64), w.w_q)
    return cost


@dataclass(frozen=True)
class Feasible:
    """What the checks found for the first feasible candidate."""

    index: int
    q_standoff: np.ndarray  # (7,)
    path: np.ndarray  # (K, 7) from the current configuration to the standoff
    path_kind: Literal["straight", "via", "rrt"]
    line: np.ndarray  # (L, 7) standoff -> pushed grasp
    pushed: np.ndarray | None = None  # (4, 4) where the line ends: the push shortened if needed


@dataclass(frozen=True)
class CheckReport:
    feasible: Feasible | None
    n_ik_ok: int
    n_checked: int
    rejected: dict[str, int]


class FeasibilityChecker(Protocol):
    def check(self, cands: Candidates, order: np.ndarray,
              prev_key: tuple[int, bool] | None = None) -> CheckReport: ...


@dataclass(frozen=True)
class Selection:
    """The chosen grasp (``index`` is None when no candidate is feasible)."""

    index: int | None
    grasp_id: int | None
    flipped: bool
    score: float | None
    cost: float | None
    grasp: np.ndarray | None  # (4, 4) hand pose at closing
    standoff: np.ndarray | None  # (4, 4)
    pushed: np.ndarray | None  # (4, 4)
    q_standoff: np.ndarray | None
    path: np.ndarray | None
    path_kind: str | None
    line: np.ndarray | None
    n_candidates: int
    n_ik_ok: int
    n_checked: int
    rejected: dict[str, int] = field(default_factory=dict)

    @property
    def found(self) -> bool:
        return self.index is not None

    @property
    def key(self) -> tuple[int, bool] | None:
        return None if self.grasp_id is None else (self.grasp_id, self.flipped)


def select_grasp(grasps: np.ndarray, scores: np.ndarray, prev: np.ndarray | None,
                 home: np.ndarray | None, weights: SelectionWeights | None = None, *,
                 ids: np.ndarray | None = None, prev_key: tuple[int, bool] | None = None,
                 checker: FeasibilityChecker | None = None) -> Selection:
    """Choose the grasp to approach: flip, standoff, cost, then the checks in cost order.

    grasps (N, 4, 4) hand poses at closing in base; scores (N,); prev the previous chosen
    standoff (4, 4) or None; home the hand pose at home (4, 4) or None; prev_key the (id,
    flipped) of the previous choice, which gets the ``switch_margin`` hysteresis. Without a
    checker the cheapest candidate is returned unchecked (cost-only use, tests).
    """
    w = weights or SelectionWeights()
    cands = make_candidates(grasps, scores, ids, w)
    if not len(cands):
        return Selection(None, None, False, None, None, None, None, None, None, None, None, None, 0, 0, 0,
                         {"no_grasps": 1})
    cost = grasp_cost(cands.standoff, cands.score, prev, home, w)
    if prev_key is not None and w.switch_margin > 0:
        same = (cands.ids == prev_key[0]) & (cands.flipped == prev_key[1])
        cost = cost - w.switch_margin * same
    order = np.argsort(cost, kind="stable")
    if w.min_score_share > 0:
        # (ours, opt-in) a grasp scored far below the set's best is not taken, however near it
        # lies: the distance terms outweigh the score's (at most w_s * s_min), and such grasps
        # were the attempts that failed most; measured worse in the whole (the config's text)
        order = order[cands.score[order] >= w.min_score_share * float(cands.score.max())]
    if w.min_score > 0:
        # (ours) an absolute floor; the planner lifts it `min_score_patience_s` after the object
        # was presented (`Planner._weights_now`), so it delays a choice, never forbids one
        order = order[cands.score[order] >= w.min_score]
    if checker is None:
        i = int(order[0])
        feas, report = None, CheckReport(None, 0, 1, {})
    else:
        report = checker.check(cands, order, prev_key=prev_key)
        feas = report.feasible
        if feas is None:
            return Selection(None, None, False, None, None, None, None, None, None, None, None, None,
                             len(cands), report.n_ik_ok, report.n_checked, dict(report.rejected))
        i = feas.index
    return Selection(
        index=i, grasp_id=int(cands.ids[i]), flipped=bool(cands.flipped[i]), score=float(cands.score[i]),
        cost=float(cost[i]), grasp=cands.grasp[i], standoff=cands.standoff[i],
        pushed=cands.pushed[i] if feas is None or feas.pushed is None else feas.pushed,
        q_standoff=None if feas is None else feas.q_standoff,
        path=None if feas is None else feas.path,
        path_kind=None if feas is None else feas.path_kind,
        line=None if feas is None else feas.line,
        n_candidates=len(cands), n_ik_ok=report.n_ik_ok, n_checked=report.n_checked,
        rejected=dict(report.rejected),
    )


# --- helpers for the service -------------------------------------------------------------------


def pose_error(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """(position error m, rotation error rad) between two poses."""
    return (float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3])), float(rotation_angle(T_a[:3, :3], T_b[:3, :3])))


def clear_pose(object_points: np.ndarray, hand_points: np.ndarray, toward: np.ndarray,
               distance_m: float = 0.25, clearance_m: float = 0.10,
               object_clearance_m: float = 0.05) -> np.ndarray | None:
    """A hand pose looking at the object from ``distance_m`` on the robot's side, clear of both.

    Used when no grasp is feasible: the robot "tracks" the object, staying away from it. z points
    from the pose to the object centroid (an approach direction), y is kept horizontal; the pose
    is moved back until every hand point is ``clearance_m`` away from its origin and every
    object point ``object_clearance_m`` from the gripper's axis, origin to fingertips. A pose
    set back from the centroid alone put the open fingers into a large object's near part (seen:
    the palm rested on a 35 cm pillow's drooping corner while the robot waited, and HandoverSim's
    giver lets go on 0.1 s of such contact; the pillow, the plate and the T-shirt of one run
    fell so, before any grasp).
    """
    from common.robot.gripper import FINGER_BASE_Z, FINGER_LENGTH

    obj = np.asarray(object_points, dtype=np.float64).reshape(-1, 3)
    if not len(obj):
        return None
    c = obj.mean(axis=0)
    d = np.asarray(toward, dtype=np.float64) - c
    d[2] = 0.0  # back off horizontally, toward the robot
    if np.linalg.norm(d) < 1e-6:
        d = np.array([-1.0, 0.0, 0.0])
    d /= np.linalg.norm(d)
    z = -d
    y = np.cross(z, [0.0, 0.0, 1.0])
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    hand = np.asarray(hand_points, dtype=np.float64).reshape(-1, 3)
    reach = FINGER_BASE_Z + FINGER_LENGTH
    for extra in np.arange(0.0, 0.31, 0.05):
        p = c + (distance_m + extra) * d
        # object points' distance to the segment p -> p + reach z (the palm and the fingers)
        along = np.clip((obj - p) @ z, 0.0, reach)
        d_obj = np.linalg.norm(obj - (p + along[:, None] * z), axis=1)
        if (not len(hand) or np.min(np.linalg.norm(hand - p, axis=1)) >= clearance_m) and (
                np.min(d_obj) >= object_clearance_m):
            T = np.eye(4)
            T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, p
            return T
    return None
