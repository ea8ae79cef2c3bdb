"""One planner tick on messages: freshness, selection, commands, status, and the feasibility checks."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from common import messages as m
from common.geometry import pose_to_matrix
from common.robot.paths import interpolate
from services.planner.config import PlannerConfig
from services.planner.planner import Planner
from services.planner.checks import CheckParams, RobotChecker
from services.planner.select import make_candidates, select_grasp
from tests.planner import scene

from tests.planner.scene import MS, T0, run


def test_fresh_inputs_lead_to_an_approach_with_obstacles_and_deadline(planner):
    out, t = run(planner, 1)
    assert out.decision.action == "wait_home" and out.command.mode == "home"
    assert out.selection is not None and out.selection.found
    assert out.status is not None and out.status.state == "wait_home"
    out, t = run(planner, 12, t0=t)
    assert out.decision.action == "approach"
    cmd = out.command
    assert cmd.mode == "track_pose" and cmd.gripper == "open"
    assert cmd.deadline_ns == cmd.header.stamp_ns + 200 * MS
    assert cmd.obstacles is not None and 0 < len(cmd.obstacles) <= 500 + 200
    # on the way from home the object is an obstacle too (the standoff is far)
    obj = np.asarray(scene.clouds(t).object_points)
    d = np.linalg.norm(np.asarray(cmd.obstacles)[:, None, :] - obj[None], axis=2).min(axis=1)
    assert (d < 1e-6).sum() >= min(len(obj), 200)
    assert cmd.grasp_id in (0, 1, 2)
    sel = out.selection
    np.testing.assert_allclose(cmd.target.position, sel.standoff[:3, 3], atol=1e-9)
    # the standoff is 10 cm back along the chosen grasp's approach axis
    np.testing.assert_allclose(sel.standoff[:3, 3], sel.grasp[:3, 3] - 0.1 * sel.grasp[:3, 2], atol=1e-9)
    assert out.status is None or out.status.state == "approach"


def test_stale_and_future_inputs_never_approach(planner):
    cfg = planner.config
    kin = planner.kin
    t = T0
    for k in range(20):
        # clouds 0.4 s old: stale
        out = planner.tick(t, scene.grasp_set(t), scene.clouds(t - 400 * MS), scene.robot_state(t, planner.q_home, kin))
        assert out.command.mode != "track_pose" and out.decision.action != "approach"
        t += 66 * MS
    assert planner.metrics.counters.get("stale_clouds", 0) >= 20
    for k in range(20):
        # grasps stamped 50 ms in the future: refused, counted
        out = planner.tick(t, scene.grasp_set(t + 50 * MS), scene.clouds(t), scene.robot_state(t, planner.q_home, kin))
        assert out.decision.action != "approach"
        t += 66 * MS
    assert planner.metrics.counters.get("future_grasps", 0) >= 20
    assert planner.metrics.future_stamp_max_ms >= 49
    # robot state 30 ms old: hold
    out = planner.tick(t, scene.grasp_set(t), scene.clouds(t), scene.robot_state(t - 30 * MS, planner.q_home, kin))
    assert out.decision.action == "hold_stale" and out.command.mode == "hold"
    assert cfg.robot_deadline_s == 0.02


def test_stale_inputs_stop_a_running_approach(planner):
    out, t = run(planner, 14)
    assert out.decision.action == "approach"
    out = planner.tick(t, scene.grasp_set(t - 350 * MS), scene.clouds(t - 350 * MS),
                       scene.robot_state(t, planner.q_home, planner.kin))
    assert out.decision.action == "pause" and out.command.mode == "hold"


def test_grasp_starts_at_the_standoff_and_is_latched(planner):
    out, t = run(planner, 14)
    q_s = out.selection.q_standoff
    out, t = run(planner, 1, t0=t, q=q_s)
    assert out.decision.action == "grasp"
    cmd = out.command
    assert cmd.mode == "grasp_line" and cmd.retreat is not None
    sel_pushed = planner.latched.pushed
    np.testing.assert_allclose(cmd.target.position, sel_pushed[:3, 3], atol=1e-9)
    np.testing.assert_allclose(cmd.retreat.position, planner.latched.standoff[:3, 3], atol=1e-9)
    assert out.status.attempts == 1
    # the grasp keeps its target even when new grasps arrive
    other = scene.grasp_poses().copy()
    other[:, :3, 3] += [0.0, 0.05, 0.0]
    out = planner.tick(t, scene.grasp_set(t, poses=other), scene.clouds(t), scene.robot_state(t, q_s, planner.kin))
    assert out.command.mode == "grasp_line"
    np.testing.assert_allclose(out.command.target.position, sel_pushed[:3, 3], atol=1e-9)


def test_episode_start_resets_the_task(planner):
    out, t = run(planner, 14)
    assert out.decision.action == "approach"
    ev = m.EpisodeEvent(header=m.Header(stamp_ns=t), event="start", scenario="s", object="o")
    out, t = run(planner, 1, t0=t, episode=[ev])
    assert out.decision.action == "wait_home" and planner.prev_standoff is not None


def test_no_ik_and_blocked_paths_are_skipped(shared_checker):
    chk = shared_checker
    kin = chk.kin
    q_home = np.asarray(kin.limits.q_home, float)
    hand = scene.hand_points()
    chk.update(q_home, hand)
    good = scene.grasp_poses()
    far = good[0].copy()
    far[:3, 3] = [1.6, 0.0, 0.4]  # out of reach: no IK
    poses = np.stack([far, good[0]])
    home_hand = kin.fk(q_home, "hand")
    # make the unreachable grasp the cheapest (no home bias, previous choice there), so it is
    # checked first and must be skipped
    from services.planner.select import SelectionWeights, translate_z

    w = SelectionWeights(w_home=0.0)
    prev = translate_z(far, -w.standoff_m)
    assert select_grasp(poses, [0.9, 0.9], prev, home_hand, w, ids=np.array([7, 8])).grasp_id == 7
    sel = select_grasp(poses, [0.9, 0.9], prev, home_hand, w, ids=np.array([7, 8]), checker=chk)
    assert sel.found and sel.grasp_id == 8
    assert sel.rejected.get("no_ik", 0) >= 1
    assert sel.path_kind == "straight" and sel.line is not None
    # standoff inside the hand cloud: rejected for clearance
    blocked_hand = np.concatenate([hand, (sel.standoff[:3, 3] + np.random.default_rng(0).normal(0, 0.01, (50, 3))).astype(np.float32)])
    chk.update(q_home, blocked_hand)
    sel2 = select_grasp(good[:1], [0.9], None, home_hand, ids=np.array([8]), checker=chk)
    assert not sel2.found or sel2.flipped != sel.flipped
    assert sum(sel2.rejected.values()) >= 1


def test_blocked_straight_line_needs_rrt(shared_checker):
    chk = shared_checker
    kin = chk.kin
    q_home = np.asarray(kin.limits.q_home, float)
    good = scene.grasp_poses()[0]
    c = make_candidates(good[None], [0.9], None, PlannerConfig().weights())
    q_s, ok = chk.ik_batch(c.standoff[:1], [c.key(0)])
    assert ok[0]
    # a wall of points across the middle of the straight joint-space line
    mid = 0.5 * (q_home + q_s[0])
    Tm = kin.fk(mid, "link7")
    rng = np.random.default_rng(3)
    wall = (Tm[:3, 3] + rng.normal(0, 0.02, (200, 3))).astype(np.float32)
    chk.update(q_home, wall)
    assert chk.straight_path(q_s[0]) is None
    path = chk.rrt_path(q_s[0])
    if path is not None:  # RRT-Connect may or may not get around within its limit
        np.testing.assert_allclose(path[[0, -1]], [q_home, q_s[0]])
        dense = np.concatenate([interpolate(a, b, chk.p.path_step_rad) for a, b in zip(path[:-1], path[1:])])
        assert np.all(chk.valid(dense, chk.p.path_clearance_m))


def test_a_blocked_straight_line_gets_a_detour_through_one_waypoint(shared_checker):
    chk = shared_checker
    kin = chk.kin
    q_home = np.asarray(kin.limits.q_home, float)
    swing = np.array([0.9, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])  # of the base joint, through home
    q_start, q_goal = q_home - swing, q_home + swing
    # a small cluster of points where the middle of the swing puts the hand
    blob = (kin.fk(q_home, "hand")[:3, 3] + np.random.default_rng(3).normal(0, 0.01, (60, 3))).astype(np.float32)
    chk.update(q_start, blob)
    assert chk.valid(np.stack([q_start, q_goal]), chk.p.path_clearance_m).all()
    assert chk.straight_path(q_goal) is None
    via = chk.via_path(q_goal)
    assert via is not None and via.shape == (3, 7)
    np.testing.assert_allclose(via[[0, -1]], [q_start, q_goal])
    dense = np.concatenate([interpolate(a, b, chk.p.path_step_rad) for a, b in zip(via[:-1], via[1:])])
    assert np.all(chk.valid(dense, chk.p.path_clearance_m))
    # the same scene gets the same detour (control is not handed a new path every tick)
    np.testing.assert_allclose(chk.via_path(q_goal), via)


def test_the_closing_region_hysteresis_never_keeps_a_grasp_below_the_safety_level(shared_checker):
    """A new choice needs closing_clearance_m + clearance_hysteresis_m (1.5 cm) between the
    pads' swept volume and the hand; the grasp chosen last tick keeps its place down to
    closing_clearance_m (1 cm), never below."""
    from common.robot.gripper import closing_region

    chk = shared_checker
    p = chk.p
    box = closing_region()
    grasp = np.eye(4)
    grasp[:3, 3] = [0.5, 0.0, 0.4]

    def thumb_at(gap: float) -> np.ndarray:  # three points `gap` beside the pads' volume, along x
        local = box.center + np.array([box.half_extents[0] + gap, 0.0, 0.0])
        return (grasp[:3, 3] + local + np.array([[0, 0, 0], [0, 0.002, 0], [0, -0.002, 0]])).astype(np.float32)

    kept = p.clearance_hysteresis_m
    for gap, new_ok, kept_ok in [(0.5 * (p.closing_clearance_m + p.clearance_hysteresis_m) + 0.5 * p.closing_clearance_m, False, True),
                                 (p.closing_clearance_m + p.clearance_hysteresis_m + 0.002, True, True),
                                 (p.closing_clearance_m - 0.002, False, False)]:
        chk.update(np.asarray(chk.kin.limits.q_home, float), thumb_at(gap))
        assert chk.hand_between_fingers(grasp) is not new_ok, gap
        assert chk.hand_between_fingers(grasp, kept) is not kept_ok, gap


def test_a_failed_rrt_is_not_rerun_on_the_next_ticks(shared_checker, monkeypatch):
    chk = shared_checker
    c = make_candidates(scene.grasp_poses()[0][None], [0.9], None, PlannerConfig().weights())
    chk.update(np.asarray(chk.kin.limits.q_home, float), np.zeros((0, 3)))
    rrts = []
    monkeypatch.setattr(chk, "straight_path", lambda q_goal, slack=0.0: None)  # the line is blocked
    monkeypatch.setattr(chk, "via_path", lambda q_goal, slack=0.0: None)  # and every detour
    monkeypatch.setattr(chk, "rrt_path", lambda q_goal, slack=0.0: rrts.append(1))  # and any RRT fails
    per_tick = []
    for _ in range(chk.p.rrt_backoff_ticks + 2):
        before = len(rrts)
        rep = chk.check(c, np.array([0]))
        assert rep.feasible is None and rep.rejected.get("path_blocked") == 1, rep.rejected
        per_tick.append(len(rrts) - before)
    # one RRT, then the straight line only for rrt_backoff_ticks ticks, then an RRT again
    assert per_tick == [1] + [0] * chk.p.rrt_backoff_ticks + [1]


def test_a_straight_line_candidate_wins_over_a_cheaper_one_that_needs_an_rrt(shared_checker, monkeypatch):
    """The cheapest candidate needs an RRT: the next one, with a straight line, wins in the same
    tick, and the RRT is not run (it runs only when no candidate has a straight line)."""
    chk = shared_checker
    c = make_candidates(scene.grasp_poses()[:2], [0.9, 0.9], np.array([1, 2]), PlannerConfig().weights())
    chk.forget()
    chk.update(np.asarray(chk.kin.limits.q_home, float), np.zeros((0, 3)))
    first = c.standoff[0]
    order = np.arange(len(c))
    rrts = []
    real_straight = chk.straight_path

    def straight(q_goal, slack=0.0):  # blocked for the cheapest candidate only
        if np.allclose(chk.kin.fk(q_goal, "hand"), first, atol=2e-3):
            return None
        return real_straight(q_goal, slack)

    monkeypatch.setattr(chk, "straight_path", straight)
    monkeypatch.setattr(chk, "via_path", lambda q_goal, slack=0.0: None)
    monkeypatch.setattr(chk, "rrt_path", lambda q_goal, slack=0.0: rrts.append(q_goal) or np.stack([chk.q, q_goal]))
    rep = chk.check(c, order)
    assert rep.feasible is not None and rep.feasible.index != 0 and rep.feasible.path_kind == "straight"
    assert not rrts
    # with no straight-line candidate at all, the cheapest candidate's RRT path is the answer
    chk.forget()
    chk.update(np.asarray(chk.kin.limits.q_home, float), np.zeros((0, 3)))
    monkeypatch.setattr(chk, "straight_path", lambda q_goal, slack=0.0: None)
    rep = chk.check(c, order)
    assert rep.feasible is not None and rep.feasible.index == 0 and rep.feasible.path_kind == "rrt"
    assert len(rrts) == 1 and np.allclose(chk.kin.fk(rrts[0], "hand"), first, atol=2e-3)


def test_the_cheapest_rrt_runs_even_when_the_ticks_budget_is_spent(shared_checker, monkeypatch):
    """No candidate has a straight line and the checks used up the tick's budget: the cheapest
    deferred candidate still gets its RRT (the tick's one chance of an answer), no other does."""
    chk = shared_checker
    c = make_candidates(scene.grasp_poses()[:2], [0.9, 0.9], np.array([1, 2]), PlannerConfig().weights())
    chk.forget()
    chk.update(np.asarray(chk.kin.limits.q_home, float), np.zeros((0, 3)))
    monkeypatch.setattr(chk, "p", replace(chk.p, tick_budget_s=1e-9, max_rrt_per_tick=2))
    monkeypatch.setattr(chk, "straight_path", lambda q_goal, slack=0.0: None)
    monkeypatch.setattr(chk, "via_path", lambda q_goal, slack=0.0: None)
    rrts = []
    monkeypatch.setattr(chk, "rrt_path", lambda q_goal, slack=0.0: rrts.append(q_goal))  # every RRT fails
    rep = chk.check(c, np.arange(len(c)))
    assert rep.feasible is None and len(rrts) == 1
    assert rep.rejected.get("path_blocked") == 1 and rep.rejected.get("time_budget") == 1


def test_push_stops_short_of_a_hand_behind_the_object(shared_checker):
    chk = shared_checker
    kin = chk.kin
    q_home = np.asarray(kin.limits.q_home, float)
    w = PlannerConfig().weights()
    c = make_candidates(scene.grasp_poses()[:1], [0.9], None, w)
    q_s, ok = chk.ik_batch(c.standoff[:1], [c.key(0)])
    assert ok[0]
    # far hand: the full 5 cm push
    chk.update(q_home, scene.hand_points())
    Q, end = chk.grasp_line(c.standoff[0], c.grasp[0], c.pushed[0], q_s[0])
    np.testing.assert_allclose(end[:3, 3], c.pushed[0][:3, 3], atol=1e-9)
    # a hand 4 cm beyond the fingertips at the grasp pose: the push stops short of it
    a = c.grasp[0][:3, 2]
    tip = c.grasp[0][:3, 3] + 0.1124 * a
    rng = np.random.default_rng(1)
    near = (tip + 0.04 * a + rng.uniform(-0.01, 0.01, (100, 3))).astype(np.float32)
    chk.update(q_home, near)
    Q, end = chk.grasp_line(c.standoff[0], c.grasp[0], c.pushed[0], q_s[0])
    push = float(np.dot(end[:3, 3] - c.grasp[0][:3, 3], a))
    assert -1e-9 <= push < 0.05 - 1e-3
    assert np.all(chk.clearance(Q) >= chk.p.line_clearance_m)
    # a palm across the fingertips at the grasp pose: even the grasp is too close, no line
    g = c.grasp[0]
    uv = rng.uniform(-0.06, 0.06, (300, 2))
    plate = tip + uv[:, :1] * g[:3, 0] + uv[:, 1:] * g[:3, 1]
    chk.update(q_home, plate.astype(np.float32))
    assert chk.grasp_line(c.standoff[0], c.grasp[0], c.pushed[0], q_s[0]) is None


def test_an_empty_grasp_set_keeps_the_approach(planner):
    out, t = run(planner, 13)  # the hand still for 0.5 s: approach
    chosen = out.selection.grasp_id
    assert out.decision.action == "approach"
    empty = m.GraspSet(header=m.Header(stamp_ns=t), poses=np.zeros((0, 4, 4)), scores=np.zeros(0, np.float32),
                       ids=np.zeros(0, np.int64), widths=np.zeros(0, np.float32))
    out = planner.tick(t, empty, scene.clouds(t), scene.robot_state(t, planner.q_home, planner.kin))
    assert out.selection is not None and out.selection.grasp_id == chosen  # the missing choice, kept
    assert out.decision.action == "approach"
    # with nothing ever chosen, an empty set is no grasp
    planner.reset()
    out = planner.tick(t, empty, scene.clouds(t), scene.robot_state(t, planner.q_home, planner.kin))
    assert out.selection is not None and not out.selection.found


def test_the_chosen_grasp_survives_a_gap_in_the_grasp_set(planner):
    out, t = run(planner, 3)
    chosen = out.selection.grasp_id
    keep = [i for i in range(3) if i != chosen]
    poses = scene.grasp_poses()[keep]

    def tick_without(t):
        gs = m.GraspSet(header=m.Header(stamp_ns=t), poses=np.ascontiguousarray(poses), scores=np.full(2, 0.8, np.float32),
                        ids=np.array(keep, dtype=np.int64), widths=np.full(2, 0.05, np.float32))
        return planner.tick(t, gs, scene.clouds(t), scene.robot_state(t, planner.q_home, planner.kin))

    out = tick_without(t)
    assert out.selection.grasp_id == chosen  # kept for keep_missing_s
    out = tick_without(t + int(1.5e9))
    assert out.selection.grasp_id == chosen  # and past it: the palm has not moved
    # the palm 10 cm away from where it was when the grasp was last seen: let go (after the
    # keep_choice_s hold of the last tick that passed it)
    t2 = t + int(1.5e9) + int(planner.config.keep_choice_s * 1e9) + 66 * MS
    gs = m.GraspSet(header=m.Header(stamp_ns=t2), poses=np.ascontiguousarray(poses), scores=np.full(2, 0.8, np.float32),
                    ids=np.array(keep, dtype=np.int64), widths=np.full(2, 0.05, np.float32))
    out = planner.tick(t2, gs, scene.clouds(t2, palm=(0.69, 0.10, 0.38)),
                       scene.robot_state(t2, planner.q_home, planner.kin))
    assert out.selection.grasp_id in keep


def test_a_chosen_grasp_last_seen_holding_nothing_is_not_kept(planner):
    """The refinement keeps a grasp whose cloud no longer puts anything between the pads a few
    clouds on its smoothed score (published width 0), then drops it; kept as a missing choice
    it was executed 0.3-6 s later and failed in 12 of 15 attempts (6 drops)."""
    out, t = run(planner, 3)
    chosen = out.selection.grasp_id
    keep = [i for i in range(3) if i != chosen]
    widths = np.full(3, 0.05, np.float32)
    widths[chosen] = 0.0
    t1 = t + 66 * MS
    gs = m.GraspSet(header=m.Header(stamp_ns=t1), poses=np.ascontiguousarray(scene.grasp_poses()),
                    scores=np.full(3, 0.8, np.float32), ids=np.arange(3, dtype=np.int64), widths=widths)
    planner.tick(t1, gs, scene.clouds(t1), scene.robot_state(t1, planner.q_home, planner.kin))
    t2 = t1 + int(planner.config.keep_choice_s * 1e9) + 66 * MS
    gs = m.GraspSet(header=m.Header(stamp_ns=t2), poses=np.ascontiguousarray(scene.grasp_poses()[keep]),
                    scores=np.full(2, 0.8, np.float32), ids=np.array(keep, dtype=np.int64),
                    widths=np.full(2, 0.05, np.float32))
    out = planner.tick(t2, gs, scene.clouds(t2), scene.robot_state(t2, planner.q_home, planner.kin))
    assert out.selection.grasp_id in keep  # the palm has not moved, yet the empty grasp is gone
    assert planner.metrics.counters.get("dropped_empty_choice", 0) >= 1


@pytest.mark.parametrize("shift", [(0.0, 0.0, 0.09), "into_palm"], ids=["off_the_pads", "into_the_palm"])
def test_a_kept_choice_the_object_has_left_is_let_go(shared_checker, shift):
    """The chosen grasp left the set while the palm keypoint stayed put, but the object slid
    (or turned) away from where its pads were, or into its palm: kept, it would close on
    nothing, or its palm would meet the object first (seen on a fork and on scissors; the
    giver lets go on the palm's touch and the object falls). Opt-in (`keep_missing_min_points`)."""
    shared_checker._seeds.clear()
    planner = Planner(PlannerConfig(keep_missing_min_points=1), checker=shared_checker)
    out, t = run(planner, 3)
    chosen = out.selection.grasp_id
    keep = [i for i in range(3) if i != chosen]
    poses = scene.grasp_poses()[keep]
    t1 = t + 66 * MS
    gs = m.GraspSet(header=m.Header(stamp_ns=t1), poses=np.ascontiguousarray(poses), scores=np.full(2, 0.8, np.float32),
                    ids=np.array(keep, dtype=np.int64), widths=np.full(2, 0.05, np.float32))
    state = scene.robot_state(t1, planner.q_home, planner.kin)
    out = planner.tick(t1, gs, scene.clouds(t1), state)
    assert out.selection.grasp_id == chosen  # the object still between its pads: kept
    if shift == "into_palm":  # 4 cm toward the robot along the approach: into the palm and fingers
        moved = scene.object_points() - np.float32(0.04 * scene.APPROACH[:, 2])
    else:  # 9 cm up, the palm keypoint where it was
        moved = scene.object_points() + np.float32(shift)
    t2 = t1 + int(planner.config.keep_choice_s * 1e9) + 66 * MS
    gs = m.GraspSet(header=m.Header(stamp_ns=t2), poses=np.ascontiguousarray(poses), scores=np.full(2, 0.8, np.float32),
                    ids=np.array(keep, dtype=np.int64), widths=np.full(2, 0.05, np.float32))
    out = planner.tick(t2, gs, scene.clouds(t2, obj=moved), scene.robot_state(t2, planner.q_home, planner.kin))
    assert out.selection is None or out.selection.grasp_id != chosen
    assert planner.metrics.counters.get("dropped_off_object_choice", 0) >= 1


def test_the_prefilter_never_rejects_what_the_exact_checks_pass(shared_checker):
    """The checks that need no IK (gripper spheres at the standoff and along the grasp line,
    gripper and closing-region boxes at the grasp) only skip candidates the exact checks fail."""
    chk = shared_checker
    q_home = np.asarray(chk.kin.limits.q_home, float)
    rng = np.random.default_rng(5)
    base = scene.grasp_poses()
    poses = np.repeat(base, 12, axis=0)
    poses[:, :3, 3] += rng.normal(0.0, 0.03, (len(poses), 3))
    c = make_candidates(poses, np.full(len(poses), 0.9), None, PlannerConfig().weights())
    # a hand cloud around the grasps, so that some candidates pass and some do not
    hand = np.concatenate([scene.hand_points(), scene.object_points()[::3] + [0.0, 0.0, -0.04]])
    chk.update(q_home, hand.astype(np.float32))
    rej = {}
    kept = set(chk.prefilter(c, np.arange(len(c)), np.zeros(len(c)), lambda r, n=1: rej.update({r: rej.get(r, 0) + n})).tolist())
    Q, ok = chk.ik_batch(c.standoff, [c.key(i) for i in range(len(c))])
    n_pass = 0
    for i in range(len(c)):
        if not (ok[i] and chk.valid(Q[i][None], chk.p.standoff_clearance_m)[0] and chk.gripper_clear(c.grasp[i])
                and not chk.hand_between_fingers(c.grasp[i])):
            continue
        if chk.grasp_line(c.standoff[i], c.grasp[i], c.pushed[i], Q[i]) is None:
            continue
        n_pass += 1
        assert i in kept, i
    assert n_pass and sum(rej.values()), (n_pass, rej)  # both outcomes occur


def test_paper_mode_ik_one_at_a_time_finds_the_same_scene_feasible():
    chk = RobotChecker(CheckParams(ik_mode="paper"))
    planner = Planner(PlannerConfig(checks={"ik_mode": "paper"}), checker=chk)
    out, _ = run(planner, 1)
    assert out.selection.found and out.selection.n_ik_ok >= 1


def test_push_stops_short_of_the_object_reaching_the_palm():
    from services.planner.obstacles import limit_push

    grasp = np.eye(4)
    pushed = grasp.copy()
    pushed[2, 3] = 0.05  # the paper's 5 cm along the grasp's z
    # an object whose near end sits 2 cm beyond the fingers' base: the palm may advance 1 cm
    z = np.linspace(0.0584 + 0.02, 0.13, 30)
    obj = np.stack([np.zeros_like(z), np.zeros_like(z), z], axis=1)
    out = limit_push(grasp, pushed, obj, margin_m=0.01)
    # (the third nearest point counts: 2 of the 30 points closer than it, ~4 mm)
    np.testing.assert_allclose(out[:3, 3], [0.0, 0.0, 0.01], atol=0.004)
    # an object end beside the fingers but still in front of the palm stops the push too
    out = limit_push(grasp, pushed, obj + [0.03, 0.06, 0], margin_m=0.01)
    np.testing.assert_allclose(out[:3, 3], [0.0, 0.0, 0.01], atol=0.004)
    # object far ahead, or clear of the palm, or two stray points: the full push
    np.testing.assert_allclose(limit_push(grasp, pushed, obj + [0, 0, 0.1], 0.01), pushed)
    np.testing.assert_allclose(limit_push(grasp, pushed, obj + [0.05, 0, 0], 0.01), pushed)
    stray = np.concatenate([obj + [0, 0, 0.1], [[0, 0, 0.06], [0, 0.01, 0.061]]])
    np.testing.assert_allclose(limit_push(grasp, pushed, stray, 0.01), pushed)


def test_push_stops_short_of_the_object_in_front_of_a_fingertip():
    """A plate's face beside the rim the fingers straddle: pushed 5 cm, the fingertip presses
    it and the giver lets go with the fingers open."""
    from common.robot import gripper as gr
    from services.planner.obstacles import limit_push_at_fingers

    grasp = np.eye(4)
    pushed = grasp.copy()
    pushed[2, 3] = 0.05
    tip = gr.FINGER_BASE_Z + gr.FINGER_LENGTH
    y_left = gr.MAX_WIDTH / 2 + gr.FINGER_THICKNESS / 2  # the left finger's centre line
    # a sheet 2 cm beyond the left fingertip, under that finger only
    xs, ys = np.meshgrid(np.linspace(-0.02, 0.02, 6), np.linspace(y_left - 0.008, y_left + 0.03, 6))
    sheet = np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, tip + 0.02)], axis=1)
    out = limit_push_at_fingers(grasp, pushed, sheet, margin_m=0.005)
    np.testing.assert_allclose(out[:3, 3], [0.0, 0.0, 0.015], atol=1e-9)
    # the same points between the fingers (the object the pads close on) or far ahead: the full push
    between = sheet.copy()
    between[:, 1] -= y_left
    np.testing.assert_allclose(limit_push_at_fingers(grasp, pushed, between, 0.005), pushed)
    np.testing.assert_allclose(limit_push_at_fingers(grasp, pushed, sheet + [0, 0, 0.06], 0.005), pushed)
    # a point already inside the finger at the grasp pose: not pushed at all
    inside = np.concatenate([sheet, np.repeat([[0.0, y_left, tip - 0.01]], 3, axis=0)])
    np.testing.assert_allclose(limit_push_at_fingers(grasp, pushed, inside, 0.005), grasp)


def test_a_grasp_too_deep_for_the_palm_backs_off_while_the_pads_still_hold():
    from services.planner.obstacles import limit_push

    grasp = np.eye(4)
    pushed = grasp.copy()
    pushed[2, 3] = 0.05
    # a sheet whose seen near edge is 4 mm behind the palm's face at the grasp pose (the
    # third nearest point, 6.5 mm further on, counts)
    z = np.linspace(0.0584 - 0.004, 0.25, 60)
    obj = np.stack([np.zeros_like(z), np.zeros_like(z), z], axis=1)
    out = limit_push(grasp, pushed, obj, margin_m=0.015, max_backoff_m=0.02)
    # backed off until the palm is 15 mm short of it: 0.015 - (0.0066 - 0.004) = 12.4 mm
    np.testing.assert_allclose(out[2, 3], -(0.015 - (2 * (0.25 - 0.0544) / 59 - 0.004)), atol=1e-4)
    np.testing.assert_allclose(out[:3, :3], grasp[:3, :3])
    # no back-off allowed: the grasp pose itself, never a push
    np.testing.assert_allclose(limit_push(grasp, pushed, obj, 0.015), grasp)
    # an object whose near end lies 1 cm behind the fingertips: backing off would slip it out
    short = np.stack([np.zeros(5), np.zeros(5), np.linspace(0.1024, 0.104, 5)], axis=1)
    far_palm = np.concatenate([short, [[0.02, 0.08, 0.06]] * 3])  # and something near the palm
    out = limit_push(grasp, pushed, far_palm, margin_m=0.015, max_backoff_m=0.02)
    assert out[2, 3] == 0.0


def test_a_choice_failing_its_checks_is_held_briefly_and_never_grasped(planner, monkeypatch):
    from services.planner.select import CheckReport

    out, t = run(planner, 14)
    assert out.decision.action == "approach"
    chosen, q_s = out.selection.key, out.selection.q_standoff
    standoff = out.selection.standoff.copy()
    real_check = planner.checker.check

    def check_without_chosen(cands, order, prev_key=None):
        order = np.array([i for i in order if cands.key(int(i)) != chosen], dtype=np.int64)
        return real_check(cands, order, prev_key=prev_key)

    # another grasp passes while the chosen one fails: the switch is deferred, and although the arm
    # is at the chosen standoff no grasp starts from the unchecked (held) choice
    monkeypatch.setattr(planner.checker, "check", check_without_chosen)
    out = planner.tick(t, scene.grasp_set(t), scene.clouds(t), scene.robot_state(t, q_s, planner.kin))
    assert out.selection.key == chosen and planner.held
    assert out.decision.action == "approach" and out.command.mode == "track_pose"
    np.testing.assert_allclose(out.command.target.position, standoff[:3, 3], atol=1e-6)
    # nothing passes at all: still held within keep_choice_s ...
    monkeypatch.setattr(planner.checker, "check", lambda c, o, prev_key=None: CheckReport(None, 0, 1, {"no_ik": 1}))
    t += 200 * MS
    out = planner.tick(t, scene.grasp_set(t), scene.clouds(t), scene.robot_state(t, planner.q_home, planner.kin))
    assert out.selection.key == chosen and out.decision.action == "approach"
    # ... and dropped after it: the robot tracks the object from a clear pose
    t += int(planner.config.keep_choice_s * 1e9)
    out = planner.tick(t, scene.grasp_set(t), scene.clouds(t), scene.robot_state(t, planner.q_home, planner.kin))
    assert not out.selection.found and out.decision.action == "track_object"
    # the chosen grasp passing again is approached and grasped as before
    monkeypatch.setattr(planner.checker, "check", real_check)
    out, t = run(planner, 2, t0=t + 66 * MS, q=q_s)
    assert out.decision.action in ("approach", "grasp")


def test_a_clearly_better_grasp_ends_the_hold_at_once(shared_checker, monkeypatch):
    """With switch_score_gap on (opt-in), the hold keeps a choice that fails a tick against a
    near-equal one, not against a grasp scored that much more; off (the default), it holds."""

    def approach_then_offer_better(planner):
        """Approach on three equal grasps, then the choice fails its checks while the others
        score far higher: (the choice, held on the first such tick, the key 3 ticks later)."""
        shared_checker._seeds.clear()
        q, t, scores = planner.q_home, T0, np.full(3, 0.1, np.float32)
        for _ in range(14):
            out = planner.tick(t, scene.grasp_set(t, scores=scores), scene.clouds(t), scene.robot_state(t, q, planner.kin))
            t += 66 * MS
        assert out.decision.action == "approach"
        chosen = out.selection.key
        real_check = planner.checker.check
        monkeypatch.setattr(planner.checker, "check", lambda c, o, prev_key=None: real_check(
            c, np.array([i for i in o if c.key(int(i)) != chosen], dtype=np.int64), prev_key=prev_key))
        # the others as poor as the choice: held
        planner.tick(t, scene.grasp_set(t, scores=scores), scene.clouds(t), scene.robot_state(t, q, planner.kin))
        held_first = planner.held and planner.selection.key == chosen
        better = np.full(3, 0.95, np.float32)
        better[chosen[0]] = 0.1
        for _ in range(3):  # the smoothed score needs a few frames
            t += 66 * MS
            out = planner.tick(t, scene.grasp_set(t, scores=better), scene.clouds(t), scene.robot_state(t, q, planner.kin))
        monkeypatch.undo()
        return chosen, held_first, out.selection.key

    on = Planner(PlannerConfig(switch_score_gap=0.2), checker=shared_checker)
    chosen, held_first, key = approach_then_offer_better(on)
    assert held_first and key != chosen and not on.held
    assert on.metrics.counters.get("switch_to_better", 0) >= 1
    off = Planner(PlannerConfig(), checker=shared_checker)
    chosen, held_first, key = approach_then_offer_better(off)
    assert held_first and key == chosen and off.held


def test_a_thumb_between_the_fingers_rejects_the_grasp(shared_checker):
    chk = shared_checker
    q_home = np.asarray(chk.kin.limits.q_home, float)
    g = scene.grasp_poses()[0]
    c = make_candidates(g[None], [0.9], None, PlannerConfig().weights())
    # a few hand points (a thumb) beside the pads (1.6 cm off the grasp along x), where they close
    local = np.array([[0.016, 0.0, 0.10]]) + np.random.default_rng(0).normal(0, 0.001, (12, 3))
    thumb = local @ g[:3, :3].T + g[:3, 3]
    far = thumb + 0.3  # the same points far from the gripper: nothing in the way
    chk.update(q_home, far)
    assert chk.check(c, np.array([0])).feasible is not None
    chk.update(q_home, thumb)
    rep = chk.check(c, np.array([0]))
    assert rep.feasible is None and rep.rejected == {"hand_between_fingers": 1}, rep.rejected


def test_push_stops_short_of_the_givers_palm():
    from services.planner.obstacles import limit_push_at_palm

    grasp = np.eye(4)
    pushed = grasp.copy()
    pushed[2, 3] = 0.05
    tip_z = 0.0584 + 0.054
    # the palm 6 cm beyond the fingertips along the push: 2 cm of push keep 4 cm
    out = limit_push_at_palm(grasp, pushed, np.array([0.0, 0.0, tip_z + 0.06]), 0.04)
    assert 0.017 <= out[2, 3] <= 0.02
    # a palm off to the side, or the check off: the full push
    np.testing.assert_allclose(limit_push_at_palm(grasp, pushed, np.array([0.2, 0.0, tip_z]), 0.04), pushed)
    np.testing.assert_allclose(limit_push_at_palm(grasp, pushed, np.array([0.0, 0.0, tip_z + 0.06]), 0.0), pushed)
    # already nearer than the clearance at the grasp: no push at all
    out = limit_push_at_palm(grasp, pushed, np.array([0.0, 0.0, tip_z + 0.03]), 0.04)
    np.testing.assert_allclose(out[:3, 3], [0.0, 0.0, 0.0])


def test_the_forearm_behind_the_palm_is_an_obstacle(planner):
    """The camera's crop leaves the forearm out: the planner adds it behind the palm (along the
    palm frame's -x) to the points its checks and control's collision policy keep clear of."""
    from common.geometry import make_transform
    from services.planner.obstacles import forearm_points

    palm = make_transform(np.diag([-1.0, -1.0, 1.0]), [0.69, 0.0, 0.38])  # the giver at +x
    pts = forearm_points(palm, 0.06, 0.34, 0.04)
    axis_d = pts[:, 0] - 0.69
    assert np.all((axis_d > 0.06 - 0.041) & (axis_d < 0.34 + 0.041))  # behind the palm, away from the robot
    radial = np.linalg.norm(pts[:, 1:] - [0.0, 0.38], axis=1)
    assert np.allclose(radial, 0.04, atol=1e-5)
    out, _ = run(planner, 1)
    assert out.command.obstacles is not None
    obs = np.asarray(out.command.obstacles)
    assert (obs[:, 0] > 0.74).sum() >= len(pts)  # the forearm went to control with the hand points


def test_the_givers_palm_is_a_sphere_of_points_about_the_palm_keypoint(planner):
    """The palm holds the object from behind, mostly unseen: a sphere of points about the palm
    keypoint joins the giver's unseen parts (and so the checks and control's obstacles)."""
    from common.geometry import pose_to_matrix
    from services.planner.obstacles import giver_arm_points, palm_points

    c = scene.clouds(T0)
    centre = np.asarray(c.palm.position)
    cfg = planner.config
    r = cfg.palm_radius_m
    assert r > 0
    pts = palm_points(pose_to_matrix(c.palm), r)
    np.testing.assert_allclose(np.linalg.norm(pts - centre, axis=1), r, atol=1e-5)
    assert np.all(np.abs(pts.mean(axis=0) - centre) < 0.005)  # spread all round
    with_palm = giver_arm_points(c, cfg)
    without = giver_arm_points(c, cfg.model_copy(update={"palm_radius_m": 0.0}))
    assert len(with_palm) == len(without) + len(pts)
    near = np.linalg.norm(with_palm - centre, axis=1) < r + 0.001
    assert near.sum() >= len(pts)


def test_the_forearm_is_every_recent_frames_cylinder(planner):
    """The forearm's direction comes from two noisy keypoints: the planner keeps the cylinders of
    the last forearm_history_s that point elsewhere, and forgets older ones."""
    from common.geometry import matrix_to_pose, pose_to_matrix
    from services.planner.obstacles import giver_arm_points

    cfg = planner.config
    flat = scene.clouds(T0)
    flat_T = pose_to_matrix(flat.palm)

    def raised(deg):  # the giver's forearm turned up by deg about the palm's y
        T = flat_T.copy()
        T[:3, :3] = flat_T[:3, :3] @ Rotation.from_euler("y", deg, degrees=True).as_matrix()
        return T

    arm_only = cfg.model_copy(update={"palm_radius_m": 0.0})
    one = giver_arm_points(flat, arm_only)
    both = giver_arm_points(flat, arm_only, [raised(40), raised(3)])
    assert len(both) == 2 * len(one)  # the 3-degree one (noise) adds nothing
    assert both[:, 2].max() > one[:, 2].max() + 0.15  # the raised arm's cylinder climbs 20 cm

    def obstacles_at(t, T):
        c = scene.clouds(t).model_copy(update={"palm": matrix_to_pose(T)})
        out = planner.tick(t, scene.grasp_set(t), c, scene.robot_state(t, planner.q_home, planner.kin))
        return np.asarray(out.command.obstacles)

    def high(obs):
        return int((obs[:, 2] > one[:, 2].max() + 0.15).sum())

    assert high(obstacles_at(T0, raised(40))) > 0
    assert high(obstacles_at(T0 + 66 * MS, flat_T)) > 0  # the raised arm is still there
    late = T0 + 66 * MS + int(cfg.forearm_history_s * 1e9) + 66 * MS
    assert high(obstacles_at(late, flat_T)) == 0  # and gone after the history


def test_with_a_tracked_elbow_the_forearm_runs_from_the_elbow_to_the_palm(planner):
    """Where the clouds carry the elbow, the forearm cylinder (and the turn detector's line) run
    from it to the palm, whatever the palm frame's x says; an elbow nearer the palm than a
    forearm can be is a tracking error and leaves the palm frame's x."""
    from services.planner.obstacles import elbow_direction, forearm_frame, giver_arm_points

    arm_only = planner.config.model_copy(update={"palm_radius_m": 0.0})
    c = scene.clouds(T0)
    palm = np.asarray(c.palm.position)
    assert elbow_direction(c) is None
    np.testing.assert_allclose(forearm_frame(c), pose_to_matrix(c.palm))
    up = c.model_copy(update={"elbow": tuple(palm + [0.0, 0.0, -0.3])})  # the forearm hangs down
    np.testing.assert_allclose(elbow_direction(up), [0.0, 0.0, 1.0])
    F = forearm_frame(up)
    np.testing.assert_allclose(F[:3, 0], [0.0, 0.0, 1.0])
    np.testing.assert_allclose(F[:3, :3] @ F[:3, :3].T, np.eye(3), atol=1e-9)
    pts = giver_arm_points(up, arm_only)
    assert pts[:, 2].max() < palm[2] - 0.05 and pts[:, 2].min() < palm[2] - 0.3  # below the palm
    assert np.abs(pts[:, :2] - palm[:2]).max() < 0.041
    near = c.model_copy(update={"elbow": tuple(palm + [0.0, 0.0, -0.05])})
    assert elbow_direction(near) is None
    np.testing.assert_allclose(forearm_frame(near), pose_to_matrix(c.palm))
    # and the planner hands control that forearm
    out = planner.tick(T0, scene.grasp_set(T0), up, scene.robot_state(T0, planner.q_home, planner.kin))
    obs = np.asarray(out.command.obstacles)
    assert (obs[:, 2] < palm[2] - 0.3).sum() >= 8


def test_a_grasp_that_closed_on_nothing_is_not_tried_again_while_the_hand_stays(planner):
    near = scene.grasp_poses()[:1]
    far = near.copy()
    far[0, :3, 3] += [0.0, 0.0, 0.05]  # another grasp 5 cm up the object
    poses = np.concatenate([near, far])
    cfg = planner.config
    t = T0

    def tick(q, width=0.08, grasped=False):
        nonlocal t
        out = planner.tick(t, scene.grasp_set(t, poses=poses), scene.clouds(t),
                           scene.robot_state(t, q, planner.kin, width=width, grasped=grasped))
        t += 66 * MS
        return out

    for _ in range(14):
        out = tick(planner.q_home)
    assert out.decision.action == "approach"
    q_s = out.selection.q_standoff
    out = tick(q_s)
    assert out.decision.action == "grasp"
    first = planner.latched.grasp.copy()
    out = tick(q_s, width=0.0)  # the fingers closed on nothing
    assert out.decision.action == "recover"
    # back at the standoff, open: the next choice is not the grasp that just failed
    chosen = []
    for _ in range(10):
        out = tick(q_s)
        if out.selection is not None and out.selection.found:
            chosen.append(out.selection.grasp[:3, 3].copy())
    assert chosen, "no grasp chosen after the failure"
    for p in chosen:
        assert np.linalg.norm(p - first[:3, 3]) > cfg.failed_grasp_radius_m
    assert planner.metrics.counters.get("skipped_failed_grasp", 0) >= 1
    # once the giver's palm has moved (the object with it), the place may be tried again
    assert not planner._near_failed(t, first[None], np.array([0.69, 0.0, 0.38]) + 0.1).any()


def test_object_points_are_obstacles_on_the_way_and_not_at_the_standoff():
    from common.geometry import make_transform
    from services.planner.obstacles import with_object_obstacles

    hand = np.zeros((5, 3), np.float32)
    obj = np.random.default_rng(0).normal([0.6, 0.0, 0.4], 0.03, (900, 3)).astype(np.float32)
    standoff = make_transform(np.eye(3), [0.45, 0.0, 0.4])
    far = make_transform(np.eye(3), [0.3, 0.1, 0.5])
    near = make_transform(np.eye(3), [0.45, 0.0, 0.45])  # 5 cm off the standoff
    assert len(with_object_obstacles(hand, obj, standoff, far, 200, 0.08)) == 5 + 200
    assert len(with_object_obstacles(hand, obj, standoff, None, 200, 0.08)) == 5 + 200
    assert len(with_object_obstacles(hand, obj, standoff, near, 200, 0.08)) == 5
    assert len(with_object_obstacles(hand, obj, standoff, far, 0, 0.08)) == 5


def test_near_zero_grasps_wait_out_the_score_floors_patience_then_are_taken(shared_checker):
    shared_checker._seeds.clear()
    planner = Planner(PlannerConfig(selection={"min_score": 0.05}), checker=shared_checker)  # opt-in
    w = planner.weights
    assert w.min_score == pytest.approx(0.05) and w.min_score_patience_s == pytest.approx(3.0)
    assert PlannerConfig().weights().min_score == 0.0  # off by default
    low = np.full(len(scene.grasp_poses()), 0.02)
    t, presented_at, found_at = T0, None, None
    for _ in range(100):  # 6.6 s of ticks
        out = planner.tick(t, scene.grasp_set(t, scores=low), scene.clouds(t),
                           scene.robot_state(t, planner.q_home, planner.kin))
        if presented_at is None and planner.task.mem.presented:
            presented_at = t
        if out.selection is not None and out.selection.found and found_at is None:
            found_at = t
        t += 66 * MS
    assert presented_at is not None and found_at is not None
    # nothing over the floor: no choice until the patience ran out, then the low grasps are taken
    assert found_at - presented_at >= 3000 * MS
    assert out.decision.action == "approach"
    # a set with a grasp over the floor is chosen at once, as always
    fresh = Planner(PlannerConfig(selection={"min_score": 0.05}), checker=planner.checker)
    out, _ = run(fresh, 1)
    assert out.selection.found
