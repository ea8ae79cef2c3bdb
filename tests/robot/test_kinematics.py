"""PandaKinematics: the numpy batch chain equals pinocchio, Jacobians equal finite differences."""

from __future__ import annotations

import numpy as np
import pytest

from common.robot.kinematics import LINK_FRAMES, PandaKinematics
from common.robot.limits import Q_HOME


@pytest.fixture(scope="module")
def kin() -> PandaKinematics:
    return PandaKinematics()


def _rotation_log(R: np.ndarray) -> np.ndarray:
    angle = np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2
    return w if angle < 1e-9 else w * angle / np.sin(angle)


def test_frames(kin):
    assert {"flange", "hand", "tcp"} <= set(kin.frame_names)
    assert set(LINK_FRAMES) <= set(kin.frame_names)
    with pytest.raises(ValueError, match="unknown frame"):
        kin.fk(Q_HOME, "nose")
    with pytest.raises(ValueError, match=r"\(7,\)"):
        kin.fk(np.zeros(6))
    with pytest.raises(ValueError, match=r"\(N, 7\)"):
        kin.fk_batch(np.zeros(7))


def test_home_pose(kin):
    T = kin.fk(Q_HOME, "tcp")
    np.testing.assert_allclose(T[:3, 3], [0.30689, 0.0, 0.48688], atol=1e-4)
    np.testing.assert_allclose(T[:3, :3], np.diag([1.0, -1.0, -1.0]), atol=1e-9)
    flange = kin.fk(Q_HOME, "flange")
    np.testing.assert_allclose(flange[:3, 3], [0.30689, 0.0, 0.59028], atol=1e-4)


@pytest.mark.parametrize("n", [1, 2, 100])
def test_batch_equals_pinocchio_for_every_frame(kin, n):
    Q = kin.random_configurations(n, np.random.default_rng(1))
    for frame in kin.frame_names:
        T_pin = np.array([kin.fk(q, frame) for q in Q])
        J_pin = np.array([kin.jacobian(q, frame) for q in Q])
        T, J = kin.fk_jacobian_batch(Q, frame)
        np.testing.assert_allclose(T, T_pin, atol=1e-12)
        np.testing.assert_allclose(J, J_pin, atol=1e-12)
        np.testing.assert_allclose(kin.fk_batch(Q, frame), T_pin, atol=1e-12)
        np.testing.assert_allclose(kin.jacobian_batch(Q, frame), J_pin, atol=1e-12)
    all_poses = kin.fk_all_batch(Q[:5])
    for i in range(min(n, 5)):
        single = kin.fk_all(Q[i])
        for k, name in enumerate(kin.frame_names):
            np.testing.assert_allclose(all_poses[i, k], single[name], atol=1e-12)


@pytest.mark.parametrize("frame", ["tcp", "hand", "link4", "left_finger"])
def test_jacobian_matches_finite_differences(kin, frame):
    rng = np.random.default_rng(2)
    h = 1e-6
    for q in kin.random_configurations(20, rng, margin=0.01):
        J = kin.jacobian(q, frame)
        T0 = kin.fk(q, frame)
        J_fd = np.empty((6, 7))
        for k in range(7):
            dq = np.zeros(7)
            dq[k] = h
            Tp, Tm = kin.fk(q + dq, frame), kin.fk(q - dq, frame)
            J_fd[:3, k] = (Tp[:3, 3] - Tm[:3, 3]) / (2 * h)
            # Angular velocity in base axes (LOCAL_WORLD_ALIGNED): log(R(q+h) R(q-h)^T) / 2h.
            J_fd[3:, k] = _rotation_log(Tp[:3, :3] @ Tm[:3, :3].T) / (2 * h)
        np.testing.assert_allclose(J, J_fd, atol=1e-6)
        assert np.allclose(T0[3], [0, 0, 0, 1])


def test_finger_width_moves_only_the_fingers():
    closed, open_ = PandaKinematics(finger_width=0.0), PandaKinematics(finger_width=0.08)
    a, b = closed.fk_all(Q_HOME), open_.fk_all(Q_HOME)
    for name in a:
        if name in ("left_finger", "right_finger"):
            hand = b["hand"]
            offset = np.linalg.inv(hand) @ b[name] - np.linalg.inv(hand) @ a[name]
            np.testing.assert_allclose(np.abs(offset[:3, 3]), [0, 0.04, 0], atol=1e-12)
        else:
            np.testing.assert_allclose(a[name], b[name], atol=1e-15)
    with pytest.raises(ValueError):
        PandaKinematics(finger_width=0.1)
