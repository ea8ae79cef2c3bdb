"""A stalled approach: RMPflow settled short of the standoff, the planner hands control the
checked joint path (`services/planner/progress.py`, `Planner._watch_progress`) and keeps it while
what is left of it stays clear of the hand."""

from __future__ import annotations

import numpy as np

from tests.planner import scene
from tests.planner.scene import MS, run


def test_the_stall_detector_fires_only_when_the_error_stops_falling():
    from services.planner.progress import ApproachProgress

    det = ApproachProgress(window_s=1.0, min_progress_m=0.01)
    # falling 5 cm/s: never stalled
    assert not any(det.update(0.05 * k, "a", 0.5 - 0.0025 * k) for k in range(60))
    # flat at 30 cm (a few mm of noise): stalled once the flat stretch spans the window
    rng = np.random.default_rng(0)
    flags = [det.update(3.0 + 0.05 * k, "a", 0.3 + rng.normal(0, 0.002)) for k in range(40)]
    first = flags.index(True)
    assert 19 <= first <= 22 and all(flags[first:])
    # another grasp starts a new window
    assert not det.update(5.1, "b", 0.3)
    assert not ApproachProgress(0.0, 0.01).update(9.0, "a", 0.3)  # 0 = off


def test_a_stalled_approach_follows_the_checked_joint_path_to_its_end(planner):
    out, t = run(planner, 14)
    assert out.decision.action == "approach" and out.command.mode == "track_pose"
    # the arm does not move: RMPflow has settled short of the standoff
    modes = []
    for _ in range(24):
        out, t = run(planner, 1, t0=t)
        modes.append(out.command.mode)
    assert out.decision.action == "approach"
    assert modes[0] == "track_pose" and modes[-1] == "follow_path"
    assert planner.metrics.counters.get("approach_stalled", 0) == 1
    path = np.asarray(out.command.path)
    np.testing.assert_allclose(path[0], planner.q_home, atol=1e-6)
    q_s = out.selection.q_standoff
    np.testing.assert_allclose(path[-1], q_s, atol=1e-6)
    # dense enough for control's safety layer (no joint jumps over 0.5 rad), on the checked line
    assert np.abs(np.diff(path, axis=0)).max() <= 0.25 + 1e-9
    u = (path - path[0]) @ (q_s - path[0]) / np.dot(q_s - path[0], q_s - path[0])
    np.testing.assert_allclose(path, path[0] + u[:, None] * (q_s - path[0]), atol=1e-9)
    # the same path every tick while it lasts
    out2, t = run(planner, 1, t0=t)
    np.testing.assert_array_equal(np.asarray(out2.command.path), path)
    # at the end of the path the arm is at the standoff: the grasp starts
    out3, _ = run(planner, 1, t0=t, q=q_s)
    assert out3.decision.action == "grasp" and out3.command.mode == "grasp_line"


def test_a_stalled_approach_keeps_its_path_through_a_tick_whose_checks_fail(planner, monkeypatch):
    out, t = run(planner, 14 + 24)
    assert out.command.mode == "follow_path" and planner._stalled is not None
    path = np.asarray(out.command.path)
    # this tick's checks find no straight line from here (an IK solution elsewhere, a tick's
    # hand noise): the choice is held, and what is left of the path is still clear of the hand
    monkeypatch.setattr(planner.checker, "straight_path", lambda q_goal, slack=0.0: None)
    monkeypatch.setattr(planner.checker, "rrt_path", lambda q_goal, slack=0.0: None)
    out, t = run(planner, 1, t0=t)
    assert out.selection.path_kind == "held"
    assert out.command.mode == "follow_path" and planner._stalled is not None
    np.testing.assert_array_equal(np.asarray(out.command.path), path)
    assert planner.metrics.counters.get("follow_path_kept", 0) == 1


def test_a_stalled_approach_takes_its_path_up_again_after_a_pause(planner):
    out, t = run(planner, 14 + 24)
    assert out.command.mode == "follow_path"
    path = np.asarray(out.command.path)
    # body tracking lost the hand for a moment: vision goes stale, the arm holds
    old = t - 500 * MS
    out = planner.tick(t, scene.grasp_set(old), scene.clouds(old), scene.robot_state(t, planner.q_home, planner.kin))
    assert out.decision.action == "pause" and out.command.mode == "hold"
    out, t = run(planner, 1, t0=t + 66 * MS)
    assert out.decision.action == "approach" and out.command.mode == "follow_path"
    np.testing.assert_array_equal(np.asarray(out.command.path), path)
    assert planner.metrics.counters.get("approach_stalled", 0) == 1


def test_a_stalled_approach_whose_path_is_blocked_goes_back_to_rmpflow(planner, monkeypatch):
    out, t = run(planner, 14 + 24)
    assert out.command.mode == "follow_path" and planner._stalled is not None
    # the hand moved into the rest of the path: no straight line from here, and the path is not
    # clear either
    monkeypatch.setattr(planner.checker, "straight_path", lambda q_goal, slack=0.0: None)
    monkeypatch.setattr(planner.checker, "rrt_path", lambda q_goal, slack=0.0: None)
    monkeypatch.setattr(planner.checker, "rest_of_path_free", lambda path, slack=0.0: False)
    out, t = run(planner, 1, t0=t)
    assert out.command.mode != "follow_path" and planner._stalled is None


def test_the_rest_of_a_path_is_checked_from_where_the_arm_is(shared_checker):
    chk = shared_checker
    q_a = np.asarray(chk.kin.limits.q_home, dtype=np.float64)
    q_b = q_a + np.array([0.6, 0.3, 0.0, 0.3, 0.0, 0.0, 0.0])
    path = np.stack([q_a + (q_b - q_a) * u for u in np.linspace(0.0, 1.0, 9)])
    far = np.array([[2.0, 2.0, 2.0]])
    chk.update(q_a, far)
    assert chk.rest_of_path_free(path)
    # a hand point on the tcp where the path passes three quarters of the way
    on_path = chk.kin.fk(path[6], "tcp")[:3, 3][None]
    chk.update(q_a, on_path)
    assert not chk.rest_of_path_free(path)
    # the arm past that point: only what is left counts
    chk.update(path[7], on_path)
    assert chk.rest_of_path_free(path)


def test_at_the_standoff_on_a_branch_the_line_cannot_be_walked_from_it_follows_the_path_first(planner, monkeypatch):
    out, t = run(planner, 14)
    assert out.decision.action == "approach"
    q_s = out.selection.q_standoff
    q_other = q_s + np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.004])  # at the standoff, "another branch"
    walk = planner.checker.grasp_line

    def only_from_the_checked_solution(standoff, grasp, pushed, q, slack=0.0):
        if np.abs(np.asarray(q) - q_s).max() > 1e-6 and np.abs(np.asarray(q) - q_other).max() < 1e-6:
            return None  # control would refuse the line from here
        return walk(standoff, grasp, pushed, q, slack)

    monkeypatch.setattr(planner.checker, "grasp_line", only_from_the_checked_solution)
    out, t = run(planner, 1, t0=t, q=q_other)
    assert out.decision.action == "approach" and out.command.mode == "follow_path"
    assert planner.metrics.counters.get("line_unreachable_here", 0) >= 1
    np.testing.assert_allclose(np.asarray(out.command.path)[-1], q_s, atol=1e-9)
    out, t = run(planner, 1, t0=t, q=q_s)
    assert out.decision.action == "grasp" and out.command.mode == "grasp_line"
