"""Quaternion/matrix conversions and the paper's pose distance."""

from __future__ import annotations

import numpy as np

from common.geometry import make_transform, matrix_to_quat, pose_distance, quat_to_matrix, rot_axis


def test_quaternion_round_trip_single_and_batched():
    rng = np.random.default_rng(1)
    q = rng.normal(size=(500, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q *= np.sign(q[:, :1])
    R = quat_to_matrix(q)
    assert np.allclose(matrix_to_quat(R), q, atol=1e-9)
    for i in range(0, 500, 37):
        assert np.allclose(matrix_to_quat(R[i]), q[i], atol=1e-9)
    # the four branches of the single-matrix path: identity and half turns about each axis
    for R1 in (np.eye(3), rot_axis("x", np.pi), rot_axis("y", np.pi), rot_axis("z", np.pi)):
        assert np.allclose(quat_to_matrix(matrix_to_quat(R1)), R1, atol=1e-9)


def test_pose_distance_treats_q_and_minus_q_alike():
    T = make_transform(rot_axis("z", 0.3), [0.1, 0.2, 0.3])
    assert abs(float(pose_distance(T, T))) < 1e-12
    T2 = make_transform(rot_axis("z", 0.3), [0.1, 0.2, 0.4])
    assert np.isclose(pose_distance(T, T2), 0.01)
    flipped = make_transform(rot_axis("z", 0.3 + np.pi), [0.1, 0.2, 0.3])
    assert pose_distance(T, flipped, w_q=0.1) > 0.09  # a half turn is far
