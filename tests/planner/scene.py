"""A small hand-built handover scene for the planner tests: one object, a hand, a few grasps."""

from __future__ import annotations

import numpy as np

from common import messages as m
from common.geometry import make_transform, matrix_to_pose, rot_axis

# grasps approach forward and down at 45 degrees (from the robot toward the person), fingers
# along base y: a direction the Panda reaches at handover height without wrapping its joints
APPROACH = rot_axis("y", 3 * np.pi / 4) @ rot_axis("z", np.pi / 2)
OBJECT = np.array([0.55, 0.0, 0.40])


def grasp_poses() -> np.ndarray:
    """Three grasps on an object at OBJECT, the hand frame 10 cm before it along the approach (the
    palm clear of the object, which reaches between the pads), all reachable."""
    a = APPROACH[:, 2]
    out = []
    for dy in (0.0, 0.02, -0.02):
        out.append(make_transform(APPROACH, OBJECT - 0.10 * a + [0.0, dy, 0.0]))
    return np.stack(out)


def hand_points(n: int = 300, seed: int = 0) -> np.ndarray:
    """A palm-sized blob on the far side of the object (the human's side)."""
    rng = np.random.default_rng(seed)
    return (OBJECT + [0.14, 0.0, 0.0] + rng.uniform([-0.015, -0.045, -0.045], [0.015, 0.045, 0.045], (n, 3))).astype(np.float32)


def object_points(n: int = 300, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return (OBJECT + rng.uniform(-0.03, 0.03, (n, 3))).astype(np.float32)


def clouds(stamp_ns: int, palm=(0.69, 0.0, 0.38), hand=None, obj=None) -> m.HandObjectClouds:
    return m.HandObjectClouds(
        header=m.Header(stamp_ns=stamp_ns),
        hand_points=hand_points() if hand is None else hand,
        object_points=object_points() if obj is None else obj,
        # the giver faces the robot from +x: wrist-to-palm (the palm frame's x) points at the robot
        palm=m.Pose(position=tuple(palm), quaternion=(0.0, 0.0, 0.0, 1.0)),
    )


def grasp_set(stamp_ns: int, poses=None, scores=None) -> m.GraspSet:
    poses = grasp_poses() if poses is None else poses
    n = len(poses)
    return m.GraspSet(
        header=m.Header(stamp_ns=stamp_ns), poses=np.ascontiguousarray(poses, np.float64),
        scores=np.full(n, 0.8, np.float32) if scores is None else np.asarray(scores, np.float32),
        ids=np.arange(n, dtype=np.int64), widths=np.full(n, 0.05, np.float32),
    )


def robot_state(stamp_ns: int, q, kin, width: float = 0.08, grasped: bool = False) -> m.RobotState:
    q = np.asarray(q, np.float64)
    return m.RobotState(header=m.Header(stamp_ns=stamp_ns), q=q, dq=np.zeros(7), gripper_width=width,
                        grasped=grasped, ee_pose=matrix_to_pose(kin.fk(q, "tcp")))


MS = 1_000_000
T0 = 10**12  # the scene's clock starts here (ns)


def run(planner, n, t0=T0, dt_ms=66, q=None, **kw):
    """n planner ticks dt_ms apart on this scene, the arm at q (home by default): (last result, next t)."""
    q = planner.q_home if q is None else q
    out, t = None, t0
    for _ in range(n):
        out = planner.tick(t, grasp_set(t), clouds(t), robot_state(t, q, planner.kin), **kw)
        t += dt_ms * MS
    return out, t
