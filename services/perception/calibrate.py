"""Camera-to-robot calibration with a ChArUco board held by the gripper (the paper used DART).

The camera is fixed (eye-to-hand) and the board is rigidly held by the gripper at an unknown
offset. From N arm poses (the tcp pose in base, from robot/state) and the board's pose in the
camera at each (OpenCV's ChArUco detection + PnP), OpenCV's hand-eye solver gives the camera
pose in base: with a static camera, feeding it base-in-gripper transforms where it expects
gripper-in-base makes its unknown the camera pose in base. A least-squares refinement of that
pose and the board offset on the reprojection error of every detected corner follows (the
DART-like step that makes it millimetre-accurate).

Input is an MCAP recording of camera/rgbd and robot/state while the arm visits the poses
(`handover record`); frames where the arm moves are skipped. Output is the camera pose file that
the camera drivers put into every frame (`drivers.load_camera_pose`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from common.errors import HandoverError
from common.geometry import invert, make_transform, matrix_to_quat, pose_to_matrix, quat_to_matrix


@dataclass(frozen=True)
class BoardSpec:
    squares_x: int = 5
    squares_y: int = 7
    square_m: float = 0.04
    marker_m: float = 0.03
    dictionary: str = "DICT_5X5_100"

    def board(self) -> "cv2.aruco.CharucoBoard":
        d = getattr(cv2.aruco, self.dictionary, None)
        if d is None:
            raise HandoverError(f"unknown ArUco dictionary {self.dictionary!r} (e.g. DICT_5X5_100)")
        return cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square_m, self.marker_m,
                                      cv2.aruco.getPredefinedDictionary(d))

    def image(self, px_per_square: int = 100) -> np.ndarray:
        """The printable board (uint8 grey), no margin: it spans exactly the board's squares."""
        return self.board().generateImage((self.squares_x * px_per_square, self.squares_y * px_per_square), marginSize=0)


@dataclass(frozen=True)
class Detection:
    object_points: np.ndarray  # (N, 3) corners in the board frame
    image_points: np.ndarray  # (N, 2) pixels
    T_cam_board: np.ndarray  # (4, 4) from PnP


def camera_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])


def detect_board(image_rgb: np.ndarray, K: np.ndarray, spec: BoardSpec, min_corners: int = 8,
                 dist: np.ndarray | None = None) -> Detection | None:
    """The board's corners and pose in one image, or None when too few corners are seen."""
    board = spec.board()
    gray = cv2.cvtColor(np.ascontiguousarray(image_rgb), cv2.COLOR_RGB2GRAY)
    corners, ids, _, _ = cv2.aruco.CharucoDetector(board).detectBoard(gray)
    if ids is None or len(ids) < min_corners:
        return None
    obj, img = board.matchImagePoints(corners, ids)
    obj = obj.reshape(-1, 3).astype(np.float64)
    img = img.reshape(-1, 2).astype(np.float64)
    dist = np.zeros(5) if dist is None else dist
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        return None
    R, _ = cv2.Rodrigues(rvec)
    return Detection(obj, img, make_transform(R, tvec.ravel()))


@dataclass(frozen=True)
class Calibration:
    T_base_cam: np.ndarray  # (4, 4) camera optical frame in base
    T_grip_board: np.ndarray  # (4, 4) board in the gripper (tcp) frame
    samples: int
    rms_px: float  # reprojection error after refinement
    initial_T_base_cam: np.ndarray


def _vec_to_T(v: np.ndarray) -> np.ndarray:
    R, _ = cv2.Rodrigues(v[:3])
    return make_transform(R, v[3:])


def _T_to_vec(T: np.ndarray) -> np.ndarray:
    r, _ = cv2.Rodrigues(T[:3, :3])
    return np.concatenate([r.ravel(), T[:3, 3]])


def solve(T_base_grip: list[np.ndarray], detections: list[Detection], K: np.ndarray, refine: bool = True) -> Calibration:
    """The camera pose in base from >= 3 (gripper pose, board detection) pairs."""
    if len(T_base_grip) != len(detections) or len(detections) < 3:
        raise HandoverError(f"hand-eye calibration needs at least 3 board views with robot poses, got {len(detections)}")
    T_grip_base = [invert(T) for T in T_base_grip]
    R, t = cv2.calibrateHandEye(
        [T[:3, :3] for T in T_grip_base], [T[:3, 3] for T in T_grip_base],
        [d.T_cam_board[:3, :3] for d in detections], [d.T_cam_board[:3, 3] for d in detections],
        method=cv2.CALIB_HAND_EYE_PARK,
    )
    X0 = make_transform(R, t.ravel())
    # board in gripper: average of the per-view estimates
    Ys = [Tg @ X0 @ d.T_cam_board for Tg, d in zip(T_grip_base, detections)]
    q = np.array([matrix_to_quat(Y[:3, :3]) for Y in Ys])
    q = q * np.sign(q @ q[0])[:, None]
    Y0 = make_transform(quat_to_matrix(q.mean(0)), np.mean([Y[:3, 3] for Y in Ys], axis=0))

    def residuals(v: np.ndarray) -> np.ndarray:
        X, Y = _vec_to_T(v[:6]), _vec_to_T(v[6:])
        X_inv = invert(X)
        out = []
        for Tb, d in zip(T_base_grip, detections):
            T_cb = X_inv @ Tb @ Y
            rvec, _ = cv2.Rodrigues(T_cb[:3, :3])
            proj, _ = cv2.projectPoints(d.object_points, rvec, T_cb[:3, 3], K, np.zeros(5))
            out.append((proj.reshape(-1, 2) - d.image_points).ravel())
        return np.concatenate(out)

    v0 = np.concatenate([_T_to_vec(X0), _T_to_vec(Y0)])
    v = v0
    if refine:
        from scipy.optimize import least_squares

        v = least_squares(residuals, v0, method="lm").x
    r = residuals(v)
    return Calibration(_vec_to_T(v[:6]), _vec_to_T(v[6:]), len(detections), float(np.sqrt(np.mean(r**2))), X0)


def views_from_recording(path: Path, spec: BoardSpec, max_speed: float = 0.01, max_dt_ms: float = 20.0,
                         min_move_m: float = 0.02) -> tuple[list[np.ndarray], list[Detection], np.ndarray]:
    """(tcp poses in base, detections, K) from a recording of camera/rgbd and robot/state.

    A frame counts when the robot state nearest in stamp is within ``max_dt_ms`` and still
    (every joint below ``max_speed`` rad/s), the board is detected, and the tcp moved at least
    ``min_move_m`` (or 5 degrees) since the last view kept.
    """
    import bisect

    from common import messages as m
    from common.recording import read_messages
    from services.perception.pipeline import decode_color

    states = [r.decode() for r in read_messages(path, keys=["robot/state"])]
    if not states:
        raise HandoverError(f"{path} holds no robot/state: record the robot state while the arm holds the board")
    states.sort(key=lambda s: s.header.stamp_ns)
    stamps = [s.header.stamp_ns for s in states]
    poses, dets, K = [], [], None
    for rec in read_messages(path, keys=["camera/rgbd"]):
        frame = rec.decode()
        if not isinstance(frame, m.RgbdFrame):
            continue
        s = frame.header.stamp_ns
        i = bisect.bisect_left(stamps, s)
        cand = [j for j in (i - 1, i) if 0 <= j < len(states)]
        j = min(cand, key=lambda j: abs(stamps[j] - s))
        st = states[j]
        if abs(stamps[j] - s) > max_dt_ms * 1e6 or np.abs(st.dq).max() > max_speed:
            continue
        T = pose_to_matrix(st.ee_pose)
        if poses:
            prev = poses[-1]
            ang = np.degrees(np.arccos(np.clip((np.trace(prev[:3, :3].T @ T[:3, :3]) - 1) / 2, -1, 1)))
            if np.linalg.norm(prev[:3, 3] - T[:3, 3]) < min_move_m and ang < 5.0:
                continue
        intr = frame.intrinsics
        K = camera_matrix(intr.fx, intr.fy, intr.cx, intr.cy)
        color = decode_color(frame.color)
        if color is None:
            continue
        d = detect_board(color, K, spec)
        if d is None:
            continue
        poses.append(T)
        dets.append(d)
    if K is None:
        raise HandoverError(f"{path} holds no camera/rgbd frame taken while the arm was still")
    return poses, dets, K


def pose_error(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """(translation m, rotation degrees) between two poses."""
    dR = T_a[:3, :3].T @ T_b[:3, :3]
    ang = np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))
    return float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3])), float(ang)
