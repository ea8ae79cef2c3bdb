"""RMPflow: the attractor reaches a pose, the collision leaves keep a clearance, limits hold."""

import numpy as np
import pytest

from common.geometry import rot_axis
from common.robot.limits import PANDA
from services.control.config import RmpConfig
from services.control.rmp import PoseTarget, RmpFlow, control_spheres
from services.control.trajectory import Interpolator, check_stream

DT = 0.004


@pytest.fixture(scope="module")
def rmp():
    return RmpFlow()


def _closed_loop(rmp, target, seconds, obstacles=None, q0=None):
    """RMPflow at 250 Hz followed through ruckig, like the controller does."""
    ip = Interpolator(PANDA)
    ip.reset(PANDA.q_home if q0 is None else q0)
    rmp.acc_limit = ip.lim.a_max.copy()
    Q, DQ, DDQ, clear = [], [], [], []
    res = None
    for _ in range(int(seconds / DT)):
        res = rmp.evaluate(ip.q, ip.dq, target, obstacles)
        sp = ip.track_velocity(ip.dq + res.qdd * DT, DT, DT)
        Q.append(sp.q.copy()); DQ.append(sp.dq.copy()); DDQ.append(sp.ddq.copy())
        clear.append(res.min_clearance)
    return np.array(Q), np.array(DQ), np.array(DDQ), np.array(clear), res


def _clearance(rmp, Q, points):
    radii = rmp.spheres.radii
    worst = np.inf
    for q in Q[::5]:
        C = rmp.sphere_centres(q)
        d = np.linalg.norm(C[:, None, :] - points[None], axis=2) - radii[:, None]
        worst = min(worst, float(d.min()))
    return worst


def test_coarse_spheres_cover_the_arm():
    s = control_spheres("coarse")
    assert 15 <= len(s) <= 40
    assert set(s.frames) == {"link3", "link4", "link5", "link6", "link7", "hand", "left_finger", "right_finger"}
    assert len(control_spheres("full")) > len(s)


def test_attractor_reaches_a_target_pose(rmp):
    T0 = rmp.tcp_pose(PANDA.q_home)
    R = T0[:3, :3] @ rot_axis("z", 0.6) @ rot_axis("x", 0.3)
    target = PoseTarget(T0[:3, 3] + np.array([0.12, -0.25, -0.08]), R)
    Q, DQ, DDQ, _, res = _closed_loop(rmp, target, 3.0)
    T = rmp.tcp_pose(Q[-1])
    assert np.linalg.norm(T[:3, 3] - target.position) < 0.005
    ang = np.arccos(np.clip((np.trace(R.T @ T[:3, :3]) - 1) / 2, -1, 1))
    assert ang < 0.03
    assert np.abs(DQ[-1]).max() < 0.05  # settled
    assert check_stream(Q, DT, PANDA, DQ, DDQ).ok


def test_collision_leaf_keeps_clearance_from_points_in_the_way(rmp):
    T0 = rmp.tcp_pose(PANDA.q_home)
    goal = T0[:3, 3] + np.array([0.0, 0.35, 0.0])
    target = PoseTarget(goal, T0[:3, :3])
    # a hand-sized blob of 500 points across the straight line, halfway
    rng = np.random.default_rng(0)
    centre = T0[:3, 3] + np.array([0.0, 0.17, 0.0])
    blob = centre + rng.normal(0, 1, (500, 3)) * np.array([0.03, 0.01, 0.03])
    free, _, _, _, _ = _closed_loop(rmp, target, 1.5)
    assert _clearance(rmp, free, blob) < 0.0  # without avoidance the arm goes through it
    Q, DQ, DDQ, clear, _ = _closed_loop(rmp, target, 2.0, obstacles=blob)
    assert _clearance(rmp, Q, blob) > 0.01
    assert check_stream(Q, DT, PANDA, DQ, DDQ).ok


def test_table_keeps_the_hand_above_it(rmp):
    T0 = rmp.tcp_pose(PANDA.q_home)
    target = PoseTarget(np.array([T0[0, 3], T0[1, 3], -0.10]), T0[:3, :3])  # below the table
    Q, _, _, _, _ = _closed_loop(rmp, target, 2.0)
    lowest = min(float(np.min(rmp.sphere_centres(q)[:, 2] - rmp.spheres.radii)) for q in Q[::10])
    assert lowest > 0.0


def test_joint_limit_leaf_stops_short_of_a_limit():
    rmp = RmpFlow(RmpConfig(posture_metric=0.0))
    q0 = PANDA.q_home.copy()
    T0 = rmp.tcp_pose(q0)
    # far target that pulls joint 1 toward its upper limit
    target = PoseTarget(np.array([-0.3, 0.6, T0[2, 3]]), None)
    Q, DQ, DDQ, _, _ = _closed_loop(rmp, target, 2.0, q0=q0)
    assert np.all(Q <= PANDA.q_max) and np.all(Q >= PANDA.q_min)
    assert check_stream(Q, DT, PANDA, DQ, DDQ).ok


def test_tick_works_with_many_points(rmp):
    pts = np.random.default_rng(0).uniform(-1, 1, (20000, 3)).astype(np.float32)
    res = rmp.evaluate(PANDA.q_home, np.zeros(7), None, pts)
    assert np.all(np.isfinite(res.qdd))
