"""paths: straight lines, RRT-Connect around obstacles and honest failure, Cartesian lines."""

from __future__ import annotations

import numpy as np
import pytest

from common.robot.collision import SphereModel
from common.robot.kinematics import PandaKinematics
from common.robot.limits import Q_HOME
from common.robot.paths import (StateChecker, cartesian_line, interpolate, plan_joint_path,
                                rrt_connect, shortcut, straight_line_free, via_point_path)


@pytest.fixture(scope="module")
def spheres() -> SphereModel:
    return SphereModel()


def _ball(center, radius=0.06, n=300, seed=0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(n, 3))
    return np.asarray(center) + radius * u / np.linalg.norm(u, axis=1, keepdims=True) * rng.random((n, 1)) ** (1 / 3)


def test_interpolate_respects_step():
    q1 = Q_HOME + np.array([0.5, -0.1, 0, 0, 0, 0, 0.05])
    states = interpolate(Q_HOME, q1, 0.02)
    assert np.all(np.abs(np.diff(states, axis=0)).max(axis=1) <= 0.02 + 1e-12)
    np.testing.assert_allclose(states[[0, -1]], [Q_HOME, q1])


def test_straight_line(spheres):
    free = StateChecker(spheres)
    q1 = Q_HOME.copy()
    q1[0] = 1.0
    assert straight_line_free(Q_HOME, q1, free)
    # Something in the hand's way halfway along the swing of joint 1.
    tcp_mid = spheres.kin.fk(Q_HOME + np.array([0.5, 0, 0, 0, 0, 0, 0]), "tcp")[:3, 3]
    blocked = StateChecker(spheres, clouds=(_ball(tcp_mid),))
    assert not straight_line_free(Q_HOME, q1, blocked)
    # Single-state callables work as well as batch ones.
    assert not straight_line_free(Q_HOME, q1, lambda q: blocked(q))
    result = plan_joint_path(Q_HOME, q1, free)
    assert result.success and result.status == "straight" and result.path.shape == (2, 7)


def test_via_point_path_detours_through_a_free_waypoint_and_refuses_when_none_is(spheres):
    q0, q1 = Q_HOME.copy(), Q_HOME.copy()
    q0[0], q1[0] = -1.0, 1.0
    tcp_mid = spheres.kin.fk(Q_HOME, "tcp")[:3, 3]
    checker = StateChecker(spheres, clouds=(_ball(tcp_mid, 0.05),), clearance=0.01)
    assert not straight_line_free(q0, q1, checker)
    over = Q_HOME.copy()
    over[3] += 0.8  # elbow folded: the hand passes nearer the base, clear of the ball
    assert checker(over)
    blocked_mid = Q_HOME.copy()  # the ball's own configuration, and one more far off
    far = Q_HOME + 2.0
    path = via_point_path(q0, q1, np.stack([blocked_mid, far, over]), checker, step=0.02)
    if path is None:  # the folded elbow is not a detour here: look for one among random waypoints
        rng = np.random.default_rng(0)
        path = via_point_path(q0, q1, Q_HOME + rng.normal(0, 0.6, (256, 7)), checker, step=0.02)
    assert path is not None and path.shape == (3, 7)
    np.testing.assert_allclose(path[[0, -1]], [q0, q1])
    dense = np.concatenate([interpolate(a, b, 0.02) for a, b in zip(path[:-1], path[1:])])
    assert np.all(checker.batch(dense))
    # only blocked waypoints give no path
    assert via_point_path(q0, q1, np.stack([blocked_mid]), checker, step=0.02) is None
    # the shortest free detour wins
    free = StateChecker(spheres)
    near, farther = Q_HOME.copy(), Q_HOME.copy()
    near[1] -= 0.2
    farther[1] -= 0.6
    path = via_point_path(q0, q1, np.stack([farther, near]), free, step=0.02)
    np.testing.assert_allclose(path[1], near)
    assert via_point_path(q0, q1, np.zeros((0, 7)), checker) is None


def test_rrt_connect_goes_around_an_obstacle(spheres):
    q0, q1 = Q_HOME.copy(), Q_HOME.copy()
    q0[0], q1[0] = -1.0, 1.0
    tcp_mid = spheres.kin.fk(Q_HOME, "tcp")[:3, 3]
    checker = StateChecker(spheres, clouds=(_ball(tcp_mid, 0.05),), clearance=0.01)
    assert checker(q0) and checker(q1) and not straight_line_free(q0, q1, checker)
    result = plan_joint_path(q0, q1, checker, time_limit=5.0)  # typically well under a second
    assert result.success and result.status == "planned", result.status
    np.testing.assert_allclose(result.path[[0, -1]], [q0, q1])
    dense = np.concatenate([interpolate(a, b) for a, b in zip(result.path[:-1], result.path[1:])])
    assert np.all(checker.batch(dense))
    assert result.time < 5.0 + 0.5  # the final re-check comes on top of the limit


def test_rrt_connect_reports_failure_within_its_time_limit():
    # Joint 1 cannot cross a forbidden band: no path exists from one side to the other.
    def wall(q: np.ndarray) -> bool:
        return not (0.4 < q[0] < 0.6)

    q0, q1 = Q_HOME.copy(), Q_HOME.copy()
    q1[0] = 1.0
    result = rrt_connect(q0, q1, wall, time_limit=0.2)
    assert not result.success and result.path.shape == (0, 7)
    assert result.time < 0.2 + 0.1
    assert rrt_connect(q0, q1, lambda q: q[0] < 0.5, time_limit=0.2).status == "invalid goal"
    assert rrt_connect(q0, q1, lambda q: q[0] > 0.5, time_limit=0.2).status == "invalid start"


def test_cartesian_line_down_to_a_grasp(spheres):
    kin: PandaKinematics = spheres.kin
    T0 = kin.fk(Q_HOME, "hand")
    T1 = T0.copy()
    T1[:3, 3] += T0[:3, 2] * 0.12  # 12 cm along the approach axis
    line = cartesian_line(kin, Q_HOME, T0, T1, n=13, is_free=StateChecker(spheres))
    assert line.success, line.reason
    assert line.q.shape == (13, 7)
    np.testing.assert_allclose(kin.fk_batch(line.q, "hand")[:, :3, 3], line.poses[:, :3, 3], atol=1e-4)
    assert np.abs(np.diff(line.q, axis=0)).max() < 0.15
    far = T0.copy()
    far[:3, 3] = [1.5, 0.0, 0.5]  # out of reach
    failed = cartesian_line(kin, Q_HOME, T0, far, n=10)
    assert not failed.success and failed.reason


def test_shortcut_drops_needless_waypoints():
    def free(q: np.ndarray) -> bool:
        return not (0.4 < q[0] < 0.6 and q[1] < 0.5)  # a block in the (q0, q1) plane

    zig = np.zeros((6, 7))
    zig[:, 0] = [0.0, 0.2, 0.3, 0.5, 0.7, 1.0]
    zig[:, 1] = [0.0, 0.3, 0.6, 0.6, 0.3, 0.0]
    short = shortcut(zig, free)
    np.testing.assert_allclose(short[[0, -1]], zig[[0, -1]])
    assert len(short) < len(zig)
    assert all(straight_line_free(a, b, free) for a, b in zip(short[:-1], short[1:]))


def test_densify_keeps_the_corners_and_bounds_every_step():
    from common.robot.paths import densify

    P = np.array([np.zeros(7), np.r_[1.0, np.zeros(6)], np.r_[1.0, -0.3, np.zeros(5)]])
    D = densify(P, 0.25)
    assert np.abs(np.diff(D, axis=0)).max() <= 0.25 + 1e-12
    for corner in P:
        assert np.min(np.abs(D - corner).max(axis=1)) < 1e-12
    assert len(D) == 4 + 2 + 1
    np.testing.assert_array_equal(densify(P[:1], 0.25), P[:1])
