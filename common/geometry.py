"""SE(3) and quaternion helpers shared by every service, and the paper's pose distance.

Quaternions are (w, x, y, z) everywhere in this project. Functions accept single items or
batches (leading axes) where that costs nothing, and return plain ndarrays.
"""

from __future__ import annotations

import numpy as np

from common import messages as m


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) wxyz -> (..., 3, 3). The input is normalised first."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    out = np.empty(q.shape[:-1] + (3, 3))
    out[..., 0, 0] = 1 - 2 * (y * y + z * z)
    out[..., 0, 1] = 2 * (x * y - w * z)
    out[..., 0, 2] = 2 * (x * z + w * y)
    out[..., 1, 0] = 2 * (x * y + w * z)
    out[..., 1, 1] = 1 - 2 * (x * x + z * z)
    out[..., 1, 2] = 2 * (y * z - w * x)
    out[..., 2, 0] = 2 * (x * z - w * y)
    out[..., 2, 1] = 2 * (y * z + w * x)
    out[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return out


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation -> (..., 4) wxyz with w >= 0 (Shepperd's method, batched)."""
    R = np.asarray(R, dtype=np.float64)
    if R.shape == (3, 3):
        return _matrix_to_quat_one(R)
    batch = R.shape[:-2]
    R = R.reshape(-1, 3, 3)
    tr = np.trace(R, axis1=1, axis2=2)
    diag = np.stack([tr, R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]], axis=1)
    k = np.argmax(diag, axis=1)
    q = np.empty((len(R), 4))
    for case in range(4):
        idx = np.nonzero(k == case)[0]
        if not len(idx):
            continue
        r = R[idx]
        if case == 0:
            s = np.sqrt(1.0 + tr[idx]) * 2
            q[idx] = np.stack([0.25 * s, (r[:, 2, 1] - r[:, 1, 2]) / s,
                               (r[:, 0, 2] - r[:, 2, 0]) / s, (r[:, 1, 0] - r[:, 0, 1]) / s], 1)
        elif case == 1:
            s = np.sqrt(1.0 + r[:, 0, 0] - r[:, 1, 1] - r[:, 2, 2]) * 2
            q[idx] = np.stack([(r[:, 2, 1] - r[:, 1, 2]) / s, 0.25 * s,
                               (r[:, 0, 1] + r[:, 1, 0]) / s, (r[:, 0, 2] + r[:, 2, 0]) / s], 1)
        elif case == 2:
            s = np.sqrt(1.0 + r[:, 1, 1] - r[:, 0, 0] - r[:, 2, 2]) * 2
            q[idx] = np.stack([(r[:, 0, 2] - r[:, 2, 0]) / s, (r[:, 0, 1] + r[:, 1, 0]) / s,
                               0.25 * s, (r[:, 1, 2] + r[:, 2, 1]) / s], 1)
        else:
            s = np.sqrt(1.0 + r[:, 2, 2] - r[:, 0, 0] - r[:, 1, 1]) * 2
            q[idx] = np.stack([(r[:, 1, 0] - r[:, 0, 1]) / s, (r[:, 0, 2] + r[:, 2, 0]) / s,
                               (r[:, 1, 2] + r[:, 2, 1]) / s, 0.25 * s], 1)
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return q.reshape(batch + (4,))


def _matrix_to_quat_one(R: np.ndarray) -> np.ndarray:
    """One rotation, in plain floats: ~50x faster than the batched path for a single matrix."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R.tolist()
    tr = r00 + r11 + r22
    if tr > max(r00, r11, r22):
        s = (1.0 + tr) ** 0.5 * 2
        q = (0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s)
    elif r00 >= r11 and r00 >= r22:
        s = (1.0 + r00 - r11 - r22) ** 0.5 * 2
        q = ((r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s)
    elif r11 >= r22:
        s = (1.0 + r11 - r00 - r22) ** 0.5 * 2
        q = ((r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s)
    else:
        s = (1.0 + r22 - r00 - r11) ** 0.5 * 2
        q = ((r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s)
    sign = -1.0 if q[0] < 0 else 1.0
    n = sign / (q[0] ** 2 + q[1] ** 2 + q[2] ** 2 + q[3] ** 2) ** 0.5
    return np.array([q[0] * n, q[1] * n, q[2] * n, q[3] * n])


def make_transform(R: np.ndarray, p: np.ndarray) -> np.ndarray:
    R = np.asarray(R, dtype=np.float64)
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = p
    T[..., 3, 3] = 1.0
    return T


def invert(T: np.ndarray) -> np.ndarray:
    R = T[..., :3, :3]
    Rt = np.swapaxes(R, -1, -2)
    return make_transform(Rt, -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3]))


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply one (4, 4) transform to (N, 3) points."""
    return points @ T[:3, :3].T + T[:3, 3]


def rot_axis(axis: str, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    if axis == "z":
        return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    raise ValueError(f"axis must be x, y or z, not {axis!r}")


def pose_to_matrix(pose: m.Pose) -> np.ndarray:
    return make_transform(quat_to_matrix(np.asarray(pose.quaternion)), np.asarray(pose.position))


def matrix_to_pose(T: np.ndarray) -> m.Pose:
    q = matrix_to_quat(T[:3, :3])
    return m.Pose(position=tuple(float(v) for v in T[:3, 3]), quaternion=tuple(float(v) for v in q))


def rotation_angle(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """Angle (rad) of the rotation between R_a and R_b, batched over leading axes."""
    R = np.einsum("...ji,...jk->...ik", R_a, R_b)
    c = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.arccos(np.clip(c, -1.0, 1.0))


def pose_distance(T1: np.ndarray, T2: np.ndarray, w_q: float = 0.1) -> np.ndarray:
    """The paper's d(x1, x2) = ||p1 - p2||^2 + w_q (1 - |<q1, q2>|), batched.

    The paper prints 1 - <q1, q2>; q and -q are the same rotation, so the absolute value is
    what it means (otherwise the distance of a pose to itself can be 2 w_q).
    """
    dp = T1[..., :3, 3] - T2[..., :3, 3]
    q1 = matrix_to_quat(T1[..., :3, :3])
    q2 = matrix_to_quat(T2[..., :3, :3])
    dot = np.abs(np.sum(q1 * q2, axis=-1))
    return np.sum(dp * dp, axis=-1) + w_q * (1.0 - dot)
