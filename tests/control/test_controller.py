"""The control core end to end on a perfect-tracking arm: modes, stops, rejections, limits."""

import numpy as np
import pytest

from common import messages as m
from common.geometry import matrix_to_pose
from common.robot.limits import PANDA
from services.control.config import ControlConfig
from services.control.controller import Controller
from services.control.trajectory import check_stream
from tests.control.harness import DT, Arm, command, every, track


@pytest.fixture(scope="module")
def shared():
    # building kinematics twice (pinocchio parses the MJCF) is the slow part of a Controller
    return Controller()


def fresh() -> Controller:
    return Controller()


def _target(c, dp=(0.15, 0.25, -0.1)):
    T = c.kin.fk(PANDA.q_home, "hand")
    T[:3, 3] += np.asarray(dp)
    return T


def _stream_ok(arm: Arm):
    q, dq, ddq = arm.run.arrays()
    rep = check_stream(q, DT, PANDA, dq, ddq)
    assert rep.ok, rep
    return rep


def test_track_pose_reaches_the_target_within_limits():
    c = fresh()
    arm = Arm(c)
    T = _target(c)
    arm.run_for(3.0, every(0.1, lambda a, now: track(c, T, now)))
    hand = c.kin.fk(arm.q, "hand")
    assert np.linalg.norm(hand[:3, 3] - T[:3, 3]) < 0.005
    assert arm.run.status[-1]["reason"] == "track_pose:reached"
    assert arm.run.status[-1]["state"] == "moving"
    _stream_ok(arm)


def _speed(arm):
    return np.abs(np.array(arm.run.dq)).max(axis=1)


def test_watchdog_stops_smoothly_and_waits_for_a_fresh_command():
    c = fresh()
    arm = Arm(c)
    T = _target(c, (0.3, 0.35, -0.15))
    arm.run_for(0.6, every(0.1, lambda a, now: track(c, T, now)))  # last command at t = 0.5
    assert _speed(arm)[-1] > 0.2  # moving when the commands stop
    arm.run_for(1.5)
    st = arm.run.status[-1]
    assert st["state"] == "stopped" and "command_timeout" in st["reason"] and not st["watchdog_ok"]
    speed = _speed(arm)
    t = np.array(arm.run.t)
    still = t[np.argmax((speed < 1e-9) & (t > 0.5))]
    assert 0.7 <= still <= 0.5 + 0.2 + 0.6  # watchdog 200 ms, then a jerk-limited brake
    assert np.all(speed[t > still] < 1e-9)
    _stream_ok(arm)
    # an old command does not resume; a fresh one does
    q_hold = arm.q.copy()
    arm.run_for(0.2, lambda a, now: track(c, T, now - 10**9) if a.i % 25 == 0 else None)
    assert np.allclose(arm.q, q_hold)
    arm.run_for(0.4, every(0.1, lambda a, now: track(c, T, now)))
    assert not np.allclose(arm.q, q_hold) and arm.run.status[-1]["state"] == "moving"
    _stream_ok(arm)


def test_estop_stops_smoothly_and_release_needs_a_fresh_command():
    c = fresh()
    arm = Arm(c)
    T = _target(c, (0.3, 0.35, -0.15))
    cmd = every(0.05, lambda a, now: track(c, T, now))
    arm.run_for(0.5, cmd)
    c.on_estop(m.Estop(header=m.Header(stamp_ns=arm.now), engage=True, reason="test"), arm.now)
    arm.run_for(1.0, cmd)  # commands keep coming: the estop wins
    st = arm.run.status[-1]
    assert st["state"] == "estop" and "estop" in st["reason"]
    assert _speed(arm)[-1] == 0.0
    _stream_ok(arm)
    c.on_estop(m.Estop(header=m.Header(stamp_ns=arm.now), engage=False), arm.now)
    arm.run_for(0.004)
    assert arm.run.status[-1]["state"] == "stopped"
    arm.run_for(0.5, cmd)
    assert arm.run.status[-1]["state"] == "moving"
    _stream_ok(arm)


def test_stale_robot_state_stops():
    c = fresh()
    arm = Arm(c)
    T = _target(c, (0.3, 0.35, -0.15))
    cmd = every(0.05, lambda a, now: track(c, T, now))
    arm.run_for(0.5, cmd)
    arm.state_fresh = False  # the driver's states stop arriving
    arm.run_for(1.0, cmd)
    st = arm.run.status[-1]
    assert st["state"] == "stopped" and "state_stale" in st["reason"]
    _stream_ok(arm)


def test_bad_commands_are_rejected_counted_and_ignored():
    c = fresh()
    arm = Arm(c)
    arm.run_for(0.1, every(0.05, lambda a, now: command("hold", now)))
    bad = track(c, _target(c), arm.now).model_copy(
        update={"target": m.Pose.model_construct(position=(np.nan, 0.0, 0.3), quaternion=(1.0, 0.0, 0.0, 0.0))})
    assert c.on_command(bad, arm.now).code == "nan"
    far = _target(c, (2.0, 0.0, 0.0))
    assert c.on_command(track(c, far, arm.now), arm.now).code == "workspace"
    assert c.rejected == 2 and c.status_fields()["rejected"] == 2
    assert c.mode == "hold"


def test_follow_path_ends_on_the_last_point():
    c = fresh()
    arm = Arm(c)
    path = PANDA.q_home + np.linspace(0, 1, 12)[:, None] * np.array([0.4, 0.2, -0.3, 0.3, 0.2, -0.2, 0.4])
    arm.run_for(3.0, every(0.1, lambda a, now: command("follow_path", now, path=path)))
    assert np.allclose(arm.q, path[-1], atol=1e-5)
    assert arm.run.status[-1]["reason"] == "follow_path:done"
    _stream_ok(arm)


def test_home_returns_to_the_home_configuration():
    c = fresh()
    q0 = PANDA.q_home + np.array([0.3, 0.2, -0.2, 0.3, 0.1, -0.2, 0.3])
    arm = Arm(c, q0)
    arm.run_for(4.0, every(0.1, lambda a, now: command("home", now)))
    assert np.max(np.abs(arm.q - PANDA.q_home)) < 0.03
    _stream_ok(arm)


def test_grasp_line_moves_straight_closes_and_retreats():
    c = fresh()
    arm = Arm(c)
    T_start = c.kin.fk(PANDA.q_home, "hand")
    T_grasp = T_start.copy()
    T_grasp[:3, 3] += T_start[:3, 2] * 0.12  # 12 cm along the approach axis
    T_retreat = T_start

    def commander(a, now):
        return command("grasp_line", now, target=matrix_to_pose(T_grasp), retreat=matrix_to_pose(T_retreat),
                       grasp_id=7) if a.i % 25 == 0 else None

    phases, hand_pos, grips = [], [], []
    for _ in range(int(5.0 / DT)):
        arm.tick(commander)
        grips += c.take_gripper_requests()
        if any(g.action == "grasp" for g in grips):
            arm.width = max(0.03, arm.width - 0.1 * DT)  # fingers close onto a 3 cm object
        phases.append(c.phase)
        hand_pos.append(c.kin.fk(arm.q, "hand")[:3, 3])
    order = [p for i, p in enumerate(phases) if i == 0 or p != phases[i - 1]]
    assert order == ["moving", "closing", "retreating", "done"]
    assert arm.run.status[-1]["reason"] == "grasp_line:done"
    assert [g.action for g in grips] == ["grasp"]
    # the approach stays on the straight line
    hp = np.array(hand_pos)[np.array(phases) == "moving"]
    axis = T_start[:3, 2]
    rel = hp - T_start[:3, 3]
    off = rel - np.outer(rel @ axis, axis)
    assert np.max(np.linalg.norm(off, axis=1)) < 0.003
    assert np.linalg.norm(hand_pos[phases.index("closing")] - T_grasp[:3, 3]) < 0.003
    assert np.linalg.norm(hand_pos[-1] - T_retreat[:3, 3]) < 0.003
    _stream_ok(arm)


def _line_12cm(c: Controller, grasp_id: int, **kw):
    """A grasp line 12 cm along the hand's approach axis from home, commanded every 25 states:
    (arm, the start pose, the grasp pose, the commander, the hand's distance to the grasp)."""
    arm = Arm(c)
    T_start = c.kin.fk(PANDA.q_home, "hand")
    T_grasp = T_start.copy()
    T_grasp[:3, 3] += T_start[:3, 2] * 0.12

    def commander(a, now):
        if a.i % 25:
            return None
        return command("grasp_line", now, target=matrix_to_pose(T_grasp), retreat=matrix_to_pose(T_start),
                       grasp_id=grasp_id, **kw)

    def dist_to_grasp():
        return float(np.linalg.norm(c.kin.fk(arm.q, "hand")[:3, 3] - T_grasp[:3, 3]))

    return arm, T_start, T_grasp, commander, dist_to_grasp


def _early_closing() -> Controller:
    cfg = ControlConfig()
    cfg.grasp.close_early_margin_m = 0.01
    return Controller(cfg)


def _grasp_line_close_time(grasp_width, early: bool = True):
    """Run a 12 cm grasp line; (hand's distance to the grasp when the close was requested, the
    time from that request to the line's end, and the phases seen)."""
    c = _early_closing() if early else fresh()
    arm, _, _, commander, dist_to_grasp = _line_12cm(c, 7, grasp_width=grasp_width)
    asked = None
    phases = []
    for i in range(int(4.0 / DT)):
        arm.tick(commander)
        if any(g.action == "grasp" for g in c.take_gripper_requests()) and asked is None:
            asked = (i, dist_to_grasp())
        phases.append(c.phase)
    end = phases.index("closing")
    _stream_ok(arm)
    return asked[1], (end - asked[0]) * DT, phases


def test_grasp_line_starts_closing_early_by_the_grasp_width():
    # a 2 cm object: the fingers travel 8 - 2 - 1 (margin) = 5 cm at 0.2 m/s, 0.25 s before the end
    d_early, lead, phases = _grasp_line_close_time(0.02)
    assert lead == pytest.approx(0.25, abs=2 * DT)
    assert 0.0 < d_early < 0.06  # on the line's last stretch, not at its start
    assert phases[-1] == "done"
    # no width: the paper's order, closing once the line has ended
    d_late, lead, _ = _grasp_line_close_time(None)
    assert lead == pytest.approx(0.0, abs=2 * DT) and d_late < 0.003
    # an object filling the opening: nothing to gain, closes at the end
    _, lead, _ = _grasp_line_close_time(0.075)
    assert lead == pytest.approx(0.0, abs=2 * DT)
    # off by default
    _, lead, _ = _grasp_line_close_time(0.02, early=False)
    assert lead == pytest.approx(0.0, abs=2 * DT)


def test_grasp_line_stopped_after_the_early_close_does_not_approach_again():
    c = _early_closing()
    arm, _, _, commander, dist_to_grasp = _line_12cm(c, 4, grasp_width=0.005)

    for _ in range(int(4.0 / DT)):  # until the fingers start closing, the line not yet done
        arm.tick(commander)
        if any(g.action == "grasp" for g in c.take_gripper_requests()):
            break
    assert c.phase == "moving" and dist_to_grasp() > 0.005
    arm.run_for(1.0)  # the planner goes quiet: watchdog stop
    assert c.safety.stop is not None and c.safety.stop.code == "command_timeout"
    d_stop = dist_to_grasp()
    phases, dists = [], []
    for _ in range(int(4.0 / DT)):
        arm.tick(commander)
        phases.append(c.phase)
        dists.append(dist_to_grasp())
        if c.phase == "done":
            break
    order = [p for i, p in enumerate(phases) if i == 0 or p != phases[i - 1]]
    assert order[-3:] == ["closing", "retreating", "done"], order
    assert min(dists) >= d_stop - 1e-3  # it never went on toward the object
    _stream_ok(arm)


def test_unreachable_grasp_line_is_refused_before_moving():
    c = fresh()
    arm = Arm(c)
    T = c.kin.fk(PANDA.q_home, "hand")
    far = T.copy()
    far[:3, 3] = [0.95, 0.0, 0.3]  # inside the workspace box, out of reach
    arm.run_for(0.5, every(0.1, lambda a, now: command("grasp_line", now, target=matrix_to_pose(far),
                                                        retreat=matrix_to_pose(T), grasp_id=1)))
    assert c.phase == "failed" and "unreachable" in arm.run.status[-1]["reason"]
    assert np.allclose(arm.q, PANDA.q_home)


def test_grasp_line_resumed_during_retreat_does_not_approach_again():
    c = fresh()
    arm, T_start, _, commander, dist_to_grasp = _line_12cm(c, 3)

    for _ in range(int(6.0 / DT)):  # until halfway back
        arm.tick(commander)
        if any(g.action == "grasp" for g in c.take_gripper_requests()):
            arm.width = 0.03
        if c.phase == "retreating" and dist_to_grasp() > 0.04:
            break
    assert c.phase == "retreating"
    arm.run_for(1.0)  # the planner goes quiet: watchdog stop mid-retreat
    assert c.safety.stop is not None and c.safety.stop.code == "command_timeout"
    d_stop = dist_to_grasp()
    dists = []
    for _ in range(int(5.0 / DT)):
        arm.tick(commander)
        dists.append(dist_to_grasp())
        if c.phase == "done":
            break
    assert c.phase == "done", c.status_fields()
    assert min(dists) >= d_stop - 1e-3  # it only went on backing away
    assert np.linalg.norm(c.kin.fk(arm.q, "hand")[:3, 3] - T_start[:3, 3]) < 0.003
    _stream_ok(arm)
