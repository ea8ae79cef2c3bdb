"""Grasp selection: the cost on hand-built cases, flipping, and the order of the feasibility checks."""

from __future__ import annotations

import numpy as np
import pytest

from common.geometry import make_transform, rot_axis
from services.planner.select import (
    CheckReport, Feasible, SelectionWeights, clear_pose, grasp_cost, make_candidates, select_grasp,
    translate_z,
)

W = SelectionWeights()


def pose(p, R=None) -> np.ndarray:
    return make_transform(np.eye(3) if R is None else R, np.asarray(p, dtype=float))


# Grasps approaching along +x (from the robot toward the person), fingers along y.
APPROACH_X = rot_axis("y", np.pi / 2)


def grasp_at(p) -> np.ndarray:
    return pose(p, APPROACH_X)


HOME = pose([0.3, 0.0, 0.5], APPROACH_X)


def test_cost_by_hand():
    s = np.array([0.2, 0.5, 0.9])
    standoffs = np.stack([pose([0.3, 0.0, 0.5], APPROACH_X)] * 3)
    # at home: only the score term; below s_min it costs w_s (s_min - s), above nothing
    np.testing.assert_allclose(grasp_cost(standoffs, s, None, HOME, W), [0.3, 0.0, 0.0], atol=1e-12)
    # 10 cm from home: w_home * 0.01
    away = np.stack([pose([0.4, 0.0, 0.5], APPROACH_X)])
    np.testing.assert_allclose(grasp_cost(away, [0.9], None, HOME, W), [0.05], atol=1e-12)
    # turned 180 degrees about z: <q1, q2> = cos(90 deg) = 0, so the w_q term is whole
    flipped = np.stack([HOME @ pose([0, 0, 0], rot_axis("z", np.pi))])
    np.testing.assert_allclose(grasp_cost(flipped, [0.9], None, HOME, W), [W.w_home * W.w_q], atol=1e-9)
    # the previous choice adds its own term
    np.testing.assert_allclose(grasp_cost(away, [0.9], away[0], HOME, W), [0.05], atol=1e-12)
    np.testing.assert_allclose(grasp_cost(standoffs[:1], [0.9], away[0], HOME, W), [0.05], atol=1e-12)


def test_q_and_minus_q_are_the_same_orientation():
    # a rotation by 2*pi - eps equals one by -eps: the cost must not see a difference
    a = np.stack([pose([0.3, 0.0, 0.5], rot_axis("z", 0.01) @ APPROACH_X)])
    b = np.stack([pose([0.3, 0.0, 0.5], rot_axis("z", -0.01 + 2 * np.pi) @ APPROACH_X)])
    np.testing.assert_allclose(grasp_cost(a, [0.9], None, HOME, W), grasp_cost(b, [0.9], None, HOME, W))
    assert grasp_cost(a, [0.9], None, HOME, W)[0] < 1e-4


def test_low_scores_cost_more():
    g = np.stack([grasp_at([0.6, 0.05, 0.4]), grasp_at([0.6, -0.05, 0.4])])
    sel = select_grasp(g, [0.1, 0.9], None, HOME, W)
    assert sel.grasp_id == 1
    sel = select_grasp(g, [0.9, 0.1], None, HOME, W)
    assert sel.grasp_id == 0
    costs = grasp_cost(translate_z(g, -0.1)[:1].repeat(5, 0), np.linspace(0, 1, 5), None, HOME, W)
    assert np.all(np.diff(costs) <= 0)  # never cheaper for a lower score


def test_home_bias():
    near = grasp_at([0.55, 0.0, 0.45])
    far = grasp_at([0.7, 0.2, 0.3])
    sel = select_grasp(np.stack([far, near]), [0.9, 0.9], None, HOME, W)
    assert sel.grasp_id == 1 and not sel.flipped


def test_previous_grasp_bias():
    a = grasp_at([0.6, 0.08, 0.4])
    b = grasp_at([0.6, -0.08, 0.4])  # a and b are equally far from home
    grasps = np.stack([a, b])
    prev_b = translate_z(b, -W.standoff_m)
    prev_a = translate_z(a, -W.standoff_m)
    assert select_grasp(grasps, [0.9, 0.9], prev_b, HOME, W).grasp_id == 1
    assert select_grasp(grasps, [0.9, 0.9], prev_a, HOME, W).grasp_id == 0
    # a much better placed grasp still wins over a previous one far from home when w_prev is small
    near = grasp_at([0.5, 0.0, 0.5])
    low_prev = SelectionWeights(w_prev=0.1)
    assert select_grasp(np.stack([a, near]), [0.9, 0.9], prev_a, HOME, low_prev).grasp_id == 1


def test_a_grasp_far_below_the_best_is_not_taken_with_min_score_share():
    near = grasp_at([0.55, 0.0, 0.45])  # near home, scored low
    far = grasp_at([0.75, 0.25, 0.25])  # far from home, scored high
    g, s = np.stack([near, far]), [0.05, 0.4]
    assert select_grasp(g, s, None, HOME, W).grasp_id == 0  # the distance terms win by default
    share = SelectionWeights(min_score_share=0.25)
    assert select_grasp(g, s, None, HOME, share).grasp_id == 1
    chk = SkipChecker([])
    select_grasp(g, s, None, HOME, share, checker=chk)
    assert all(k[0] == 1 for k in chk.seen)  # the low one is never even checked
    # within the share both stay candidates, and the cost decides as before
    assert select_grasp(g, [0.3, 0.4], None, HOME, share).grasp_id == 0


def test_flipping_doubles_the_candidates():
    g = np.stack([grasp_at([0.6, 0.0, 0.4 + 0.01 * i]) for i in range(7)])
    c = make_candidates(g, np.full(7, 0.8), np.arange(10, 17), W)
    assert len(c) == 14
    np.testing.assert_array_equal(c.ids, np.r_[np.arange(10, 17), np.arange(10, 17)])
    np.testing.assert_array_equal(c.flipped, np.r_[np.zeros(7, bool), np.ones(7, bool)])
    # the flip keeps position and approach axis, swaps the fingers
    np.testing.assert_allclose(c.grasp[7:, :3, 3], g[:, :3, 3])
    np.testing.assert_allclose(c.grasp[7:, :3, 2], g[:, :3, 2])
    np.testing.assert_allclose(c.grasp[7:, :3, 1], -g[:, :3, 1])
    # standoff 10 cm back along z, pushed 5 cm forward
    np.testing.assert_allclose(c.standoff[:, :3, 3], c.grasp[:, :3, 3] - 0.1 * c.grasp[:, :3, 2])
    np.testing.assert_allclose(c.pushed[:, :3, 3], c.grasp[:, :3, 3] + 0.05 * c.grasp[:, :3, 2])
    assert len(make_candidates(g, np.full(7, 0.8), None, SelectionWeights(flip=False))) == 7
    assert select_grasp(g, np.full(7, 0.8), None, HOME, W).n_candidates == 14


class SkipChecker:
    """Feasible except for the candidates (id, flipped) it is told to refuse; records the order."""

    def __init__(self, refuse):
        self.refuse = set(refuse)
        self.seen = []

    def check(self, cands, order, prev_key=None):
        for i in order:
            k = cands.key(int(i))
            self.seen.append(k)
            if k not in self.refuse:
                return CheckReport(Feasible(int(i), np.zeros(7), np.zeros((2, 7)), "straight", np.zeros((2, 7))),
                                   len(cands), len(self.seen), {})
        return CheckReport(None, len(cands), len(self.seen), {"no_ik": len(self.seen)})


def test_checks_run_in_cost_order_and_skip_infeasible():
    g = np.stack([grasp_at([0.55, 0.0, 0.45]), grasp_at([0.7, 0.2, 0.3])])
    free = select_grasp(g, [0.9, 0.9], None, HOME, W, checker=SkipChecker([]))
    assert free.key == (0, False)
    chk = SkipChecker([(0, False)])
    sel = select_grasp(g, [0.9, 0.9], None, HOME, W, checker=chk)
    costs = grasp_cost(translate_z(make_candidates(g, [0.9, 0.9], None, W).grasp, -0.1), [0.9] * 4, None, HOME, W)
    assert sel.key == chk.seen[1] and sel.key != (0, False)
    assert sel.cost == pytest.approx(np.sort(costs)[1])
    none = select_grasp(g, [0.9, 0.9], None, HOME, W, checker=SkipChecker([(0, False), (0, True), (1, False), (1, True)]))
    assert not none.found and none.rejected == {"no_ik": 4}
    assert not select_grasp(np.zeros((0, 4, 4)), [], None, HOME, W).found


def test_clear_pose_keeps_away_from_the_hand():
    rng = np.random.default_rng(0)
    obj = rng.normal([0.6, 0.0, 0.4], 0.02, size=(200, 3))
    hand = rng.normal([0.65, 0.0, 0.35], 0.03, size=(300, 3))
    T = clear_pose(obj, hand, toward=np.zeros(3), distance_m=0.25, clearance_m=0.1)
    assert T is not None
    assert np.min(np.linalg.norm(hand - T[:3, 3], axis=1)) >= 0.1
    to_obj = obj.mean(0) - T[:3, 3]
    assert np.dot(T[:3, 2], to_obj / np.linalg.norm(to_obj)) > 0.99  # looks at the object
    assert abs(T[2, 1]) < 1e-9  # fingers horizontal
    np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-9)


def test_clear_pose_keeps_the_open_gripper_out_of_a_large_object():
    # a 36 cm cushion held flat: its near edge is 18 cm from its centroid, so a pose 25 cm from
    # the centroid would put the fingertips (11 cm along z) 4 cm into it
    rng = np.random.default_rng(1)
    obj = np.column_stack([rng.uniform(0.42, 0.78, 800), rng.uniform(-0.15, 0.15, 800),
                           rng.uniform(0.38, 0.42, 800)])
    T = clear_pose(obj, np.zeros((0, 3)), toward=np.zeros(3), distance_m=0.25, clearance_m=0.1,
                   object_clearance_m=0.05)
    assert T is not None
    tips = T[:3, 3] + np.linspace(0.0, 0.1124, 12)[:, None] * T[:3, 2]
    gaps = np.linalg.norm(obj[None] - tips[:, None], axis=2)
    assert gaps.min() >= 0.05
    assert np.linalg.norm(T[:3, 3] - obj.mean(0)) <= 0.25 + 0.15  # not backed off further than needed
    # with no object clearance asked, the old pose is kept: 25 cm from the centroid
    T0 = clear_pose(obj, np.zeros((0, 3)), toward=np.zeros(3), distance_m=0.25, clearance_m=0.1,
                    object_clearance_m=0.0)
    assert abs(np.linalg.norm(T0[:3, 3] - obj.mean(0)) - 0.25) < 1e-6


def test_rrt_validity_refuses_states_past_its_deadline():
    import time

    from services.planner.checks import CheckParams, RobotChecker, _Validity

    chk = RobotChecker(CheckParams())
    q = np.asarray(chk.kin.limits.q_home, dtype=np.float64)
    v = _Validity(chk, 0.05)
    assert v(q) and bool(v.batch(q[None])[0])
    v.deadline = time.perf_counter() - 1.0
    # the one-state calls fail past the deadline; the exact batch check does not change
    assert not v(q) and bool(v.batch(q[None])[0])


def test_a_grasp_under_the_score_floor_is_not_taken_and_the_next_one_is():
    near = grasp_at([0.55, 0.0, 0.45])  # near home, scored near zero
    far = grasp_at([0.75, 0.25, 0.25])
    g = np.stack([near, far])
    floor = SelectionWeights(min_score=0.05)
    assert select_grasp(g, [0.01, 0.2], None, HOME, W).grasp_id == 0
    assert select_grasp(g, [0.01, 0.2], None, HOME, floor).grasp_id == 1
    # a set with nothing over the floor has no choice (the planner lifts the floor after a while)
    assert not select_grasp(g, [0.01, 0.02], None, HOME, floor, checker=SkipChecker([])).found
