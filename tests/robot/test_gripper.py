"""gripper: grasp-frame conventions, GraspNet conversion, region and collision queries."""

from __future__ import annotations

import numpy as np
import pytest

from common.robot import gripper as g
from common.robot.kinematics import PandaKinematics
from common.robot.limits import Q_HOME


def _pose(R=np.eye(3), t=(0.0, 0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def _random_poses(n: int, rng: np.random.Generator) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.random(n, random_state=rng.integers(1 << 31)).as_matrix()
    T[:, :3, 3] = rng.uniform(-0.5, 0.5, (n, 3))
    return T


def test_tcp_offset_matches_the_robot_model():
    kin = PandaKinematics()
    hand, tcp = kin.fk(Q_HOME, "hand"), kin.fk(Q_HOME, "tcp")
    np.testing.assert_allclose(g.grasp_to_tcp(hand), tcp, atol=1e-12)
    np.testing.assert_allclose(g.tcp_to_grasp(tcp), hand, atol=1e-12)


def test_standoff_backs_off_along_minus_approach():
    rng = np.random.default_rng(0)
    T = _random_poses(5, rng)
    S = g.standoff(T, 0.1)
    np.testing.assert_allclose(S[:, :3, :3], T[:, :3, :3])
    np.testing.assert_allclose(S[:, :3, 3], T[:, :3, 3] - 0.1 * T[:, :3, 2])
    assert g.standoff(T[0], 0.1).shape == (4, 4)


def test_flip_swaps_fingers_and_keeps_approach():
    rng = np.random.default_rng(1)
    T = _random_poses(4, rng)
    F = g.flip_about_z(T)
    np.testing.assert_allclose(F[:, :3, 2], T[:, :3, 2])
    np.testing.assert_allclose(F[:, :3, 1], -T[:, :3, 1])
    np.testing.assert_allclose(g.flip_about_z(F), T, atol=1e-15)


def test_graspnet_conversion():
    # GraspNet's fingers lie along its x; after conversion our y must be that same line.
    rng = np.random.default_rng(2)
    theirs = _random_poses(6, rng)
    ours = g.graspnet_to_ours(theirs)
    np.testing.assert_allclose(np.abs(np.einsum("nk,nk->n", ours[:, :3, 1], theirs[:, :3, 0])), 1.0)
    np.testing.assert_allclose(ours[:, :3, 2], theirs[:, :3, 2])  # same approach axis
    np.testing.assert_allclose(ours[:, :3, 3], theirs[:, :3, 3])  # same origin (gripper base = hand)
    np.testing.assert_allclose(g.ours_to_graspnet(ours), theirs, atol=1e-15)
    # Control points computed in their frame equal ours computed from the converted pose.
    theirs_pts = g.GRASPNET_CONTROL_POINTS @ theirs[:, :3, :3].transpose(0, 2, 1) + theirs[:, None, :3, 3]
    np.testing.assert_allclose(g.control_points(ours), theirs_pts, atol=1e-15)


def test_control_points_in_our_frame():
    pts = g.control_points(np.eye(4))
    assert pts.shape == (6, 3)
    np.testing.assert_allclose(pts[:2], 0.0)
    # Finger points straddle the closing axis y, within the finger's reach along z.
    assert np.all(np.abs(pts[2:, 1]) > g.MAX_WIDTH / 2)
    assert np.all(np.abs(pts[2:, 0]) < 1e-3)
    assert np.all((pts[2:, 2] > g.FINGER_BASE_Z) & (pts[2:, 2] < g.FINGER_BASE_Z + g.FINGER_LENGTH))
    assert g.control_points(np.tile(np.eye(4), (3, 1, 1))).shape == (3, 6, 3)


def test_closing_region_and_collision():
    T = _pose(t=(0.1, 0.2, 0.3))
    centre = np.array([0.1, 0.2, 0.3 + g.FINGER_BASE_Z + g.FINGER_LENGTH / 2])
    between = centre + [0.0, 0.03, 0.0]
    on_left_finger = centre + [0.0, g.MAX_WIDTH / 2 + 0.005, 0.0]
    in_palm = np.array([0.1, 0.2, 0.32])
    behind = np.array([0.1, 0.2, 0.2])
    beside = centre + [0.05, 0.0, 0.0]
    pts = np.stack([between, on_left_finger, in_palm, behind, beside])
    np.testing.assert_array_equal(g.points_in_closing_region(T, pts), [True, False, False, False, False])
    # A narrower opening shrinks the region.
    assert not g.points_in_closing_region(T, between[None], width=0.04)[0]
    assert not g.gripper_collision(T, pts[[0, 3, 4]])
    assert g.gripper_collision(T, pts[[1]]) and g.gripper_collision(T, pts[[2]])
    near_finger = (centre + [0.015, 0.045, 0.0])[None]  # 4 mm beside the left finger's side face
    assert not g.gripper_collision(T, near_finger)
    assert g.gripper_collision(T, near_finger, margin=0.01)
    batch = np.stack([T, _pose(t=(5.0, 5.0, 5.0))])
    np.testing.assert_array_equal(g.gripper_collision(batch, pts), [True, False])


def test_min_distance():
    T = _pose()
    boxes = g.gripper_boxes()
    palm_top = np.array([[0.0, 0.0, -0.05]])  # 5 cm behind the palm's back face (z = 0)
    np.testing.assert_allclose(g.gripper_min_distance(T, palm_top), 0.05)
    inside = boxes[1].center[None]
    np.testing.assert_allclose(g.gripper_min_distance(T, inside), -g.FINGER_THICKNESS / 2)
    assert g.gripper_min_distance(T, np.zeros((0, 3))) == np.inf
    rng = np.random.default_rng(3)
    poses = _random_poses(20, rng)
    pts = rng.uniform(-0.6, 0.6, (500, 3))
    d = g.gripper_min_distance(poses, pts)
    np.testing.assert_array_equal(d <= 0.0, g.gripper_collision(poses, pts))
    np.testing.assert_array_equal(d <= 0.01, g.gripper_collision(poses, pts, margin=0.01) | (d <= 0.01))


def test_width_validation():
    with pytest.raises(ValueError):
        g.gripper_boxes(0.2)
    with pytest.raises(ValueError):
        g.points_in_closing_region(np.eye(4), np.zeros((3, 2)))
