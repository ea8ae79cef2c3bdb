"""Forward kinematics and Jacobians of the Panda arm, read from panda.xml.

Used by the planner (IK, grasp reachability, Cartesian lines), control (RMPflow task maps, the
end-effector pose in RobotState), the sim (sanity checks against MuJoCo) and collision.py (link
frames for the collision spheres). q is always the 7 arm joints in radians, in joint1..joint7
order; the fingers are locked at a fixed opening (default fully open, 0.08 m), which only moves
the `left_finger` / `right_finger` frames.

Two implementations of the same chain, kept equal by the tests:
- single configurations go through pinocchio (model built with pinocchio.buildModelFromMJCF,
  about a microsecond a call);
- batches go through a vectorised numpy product of the joint placements that pinocchio read from
  the same file, because calling pinocchio once per configuration from Python costs several
  microseconds of interpreter overhead each, which the batched IK cannot afford.

Frames: every body of panda.xml (link0..link7, hand, left_finger, right_finger) and its sites
(flange, tcp). Poses are (4, 4) homogeneous transforms of the frame in `base` (= link0 = the
world of panda.xml). Jacobians are LOCAL_WORLD_ALIGNED: rows 0-2 are the linear velocity of the
frame origin in base axes, rows 3-5 the angular velocity in base axes.

A PandaKinematics holds pinocchio Data: use one instance per thread.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np
import pinocchio as pin

from common.robot.limits import GRIPPER_WIDTH_MAX, PANDA, JointLimits

__all__ = ["PANDA_XML", "ARM_JOINTS", "FINGER_JOINTS", "LINK_FRAMES", "PandaKinematics"]

PANDA_XML = Path(__file__).with_name("panda.xml")
ARM_JOINTS = tuple(f"joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("finger_joint1", "finger_joint2")
LINK_FRAMES = ("link0", "link1", "link2", "link3", "link4", "link5", "link6", "link7", "hand",
               "left_finger", "right_finger")
_NAMED_FRAMES = LINK_FRAMES + ("flange", "tcp")


def _as_batch(Q: np.ndarray) -> np.ndarray:
    Q = np.asarray(Q, dtype=np.float64)
    if Q.ndim != 2 or Q.shape[1] != 7:
        raise ValueError(f"expected joint configurations of shape (N, 7), got {Q.shape}")
    return Q


def _as_single(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    if q.shape != (7,):
        raise ValueError(f"expected one joint configuration of shape (7,), got {q.shape}")
    return q


_EPS = 1e-12

# A "plan" is a constant weight vector w reduced to its non-zero terms: ((k, w_k), ...), with
# w_k = +-1 kept exact so that applying it costs no multiplication.
_Plan = tuple[tuple[int, float], ...]


def _plan(w: np.ndarray) -> _Plan:
    terms = []
    for k, wk in enumerate(np.asarray(w, dtype=float)):
        if abs(wk) < _EPS:
            continue
        if abs(abs(wk) - 1.0) < _EPS:
            wk = float(np.sign(wk))
        terms.append((k, float(wk)))
    return tuple(terms)


def _combine(cols: tuple[np.ndarray, ...], plan: _Plan) -> np.ndarray | None:
    """sum_k w_k cols[k] over the plan's terms; None for an all-zero w."""
    out = None
    for k, wk in plan:
        col = cols[k]
        term = col if wk == 1.0 else (-col if wk == -1.0 else col * wk)
        out = term if out is None else out + term
    return out


def _combine_into(cols: tuple[np.ndarray, ...], plan: _Plan, out: np.ndarray,
                  base: np.ndarray | None = None) -> None:
    """out = base + sum_k w_k cols[k] (base optional), with as few numpy calls as possible."""
    if not plan:
        if base is None:
            out[...] = 0.0
        else:
            out[...] = base
        return
    (k0, w0), rest = plan[0], plan[1:]
    if base is None:
        if w0 == 1.0:
            out[...] = cols[k0]
        elif w0 == -1.0:
            # Not np.negative(..., out=out): numpy 2.4 computes it wrongly for (3, 1) strided
            # views (a batch of one); the binary ufuncs are fine.
            np.multiply(cols[k0], -1.0, out=out)
        else:
            np.multiply(cols[k0], w0, out=out)
    else:
        if w0 == 1.0:
            np.add(base, cols[k0], out=out)
        elif w0 == -1.0:
            np.subtract(base, cols[k0], out=out)
        else:
            np.add(base, cols[k0] * w0, out=out)
    for k, wk in rest:
        if wk == 1.0:
            out += cols[k]
        elif wk == -1.0:
            out -= cols[k]
        else:
            out += cols[k] * wk


class SoAChain(NamedTuple):
    """Joint frames of a batch: R[column, component, joint, n] (3, 3, J+1, N) and origins
    P[component, joint, n] (3, J+1, N); joint 0 is the base. Read-only for callers."""

    R: np.ndarray
    P: np.ndarray


class PandaKinematics:
    """Kinematics of the 7 arm joints of panda.xml, fingers locked at `finger_width`."""

    def __init__(self, mjcf_path: str | Path = PANDA_XML, finger_width: float = GRIPPER_WIDTH_MAX,
                 limits: JointLimits = PANDA) -> None:
        if not 0.0 <= finger_width <= GRIPPER_WIDTH_MAX:
            raise ValueError(f"finger_width must be in [0, {GRIPPER_WIDTH_MAX}] m, got {finger_width}")
        full = pin.buildModelFromMJCF(str(mjcf_path))
        lock = [full.getJointId(name) for name in FINGER_JOINTS]
        q_lock = pin.neutral(full)
        for joint_id in lock:
            q_lock[full.joints[joint_id].idx_q] = finger_width / 2.0
        self.model: pin.Model = pin.buildReducedModel(full, lock, q_lock)
        self.data: pin.Data = self.model.createData()
        self.finger_width = float(finger_width)
        self.limits = limits

        names = [self.model.names[i] for i in range(1, self.model.njoints)]
        if tuple(names) != ARM_JOINTS:
            raise ValueError(f"{mjcf_path}: expected arm joints {ARM_JOINTS}, found {tuple(names)}")
        for i in range(1, 8):
            # The numpy chain below assumes a serial chain of z-axis hinges, like Franka's DH.
            if self.model.parents[i] != i - 1 or self.model.joints[i].shortname() != "JointModelRZ":
                raise ValueError(f"{mjcf_path}: joint{i} is not a z hinge on joint{i - 1}")

        self._frame_ids: dict[str, int] = {}
        for name in _NAMED_FRAMES:
            if not self.model.existFrame(name):
                raise ValueError(f"{mjcf_path}: frame {name!r} missing")
            self._frame_ids[name] = self.model.getFrameId(name)
        self.frame_names: tuple[str, ...] = _NAMED_FRAMES

        # Joint placements M_i (joint i in joint i-1 at q = 0) and each frame's placement in its
        # parent joint: everything the numpy chain needs, read from the same pinocchio model.
        self._joint_rot = np.array([self.model.jointPlacements[i].rotation for i in range(1, 8)])
        self._joint_pos = np.array([self.model.jointPlacements[i].translation for i in range(1, 8)])
        self._frame_joint = {n: int(self.model.frames[f].parentJoint) for n, f in self._frame_ids.items()}
        self._frame_rot = {n: self.model.frames[f].placement.rotation.copy() for n, f in self._frame_ids.items()}
        self._frame_pos = {n: self.model.frames[f].placement.translation.copy() for n, f in self._frame_ids.items()}
        self._joint_plans = [(_plan(t), _plan(A[:, 0]), _plan(A[:, 1]), _plan(A[:, 2]))
                             for A, t in zip(self._joint_rot, self._joint_pos)]
        self._frame_plans = {n: (_plan(self._frame_rot[n][:, 0]), _plan(self._frame_rot[n][:, 1]),
                                 _plan(self._frame_rot[n][:, 2]), _plan(self._frame_pos[n]))
                             for n in self._frame_ids}

    # ----------------------------------------------------------------------------- single q

    def _frame_id(self, frame: str) -> int:
        try:
            return self._frame_ids[frame]
        except KeyError:
            raise ValueError(f"unknown frame {frame!r}; known frames: {self.frame_names}") from None

    def fk(self, q: np.ndarray, frame: str = "tcp") -> np.ndarray:
        """Pose (4, 4) of `frame` in base at configuration q (7,)."""
        fid = self._frame_id(frame)
        pin.forwardKinematics(self.model, self.data, _as_single(q))
        return pin.updateFramePlacement(self.model, self.data, fid).homogeneous.copy()

    def jacobian(self, q: np.ndarray, frame: str = "tcp") -> np.ndarray:
        """Jacobian (6, 7) of `frame`, LOCAL_WORLD_ALIGNED, linear rows first."""
        fid = self._frame_id(frame)
        return pin.computeFrameJacobian(self.model, self.data, _as_single(q), fid,
                                        pin.LOCAL_WORLD_ALIGNED).copy()

    def fk_all(self, q: np.ndarray) -> dict[str, np.ndarray]:
        """Poses (4, 4) of every named frame at q (7,), keyed by frame name."""
        pin.framesForwardKinematics(self.model, self.data, _as_single(q))
        return {n: self.data.oMf[f].homogeneous.copy() for n, f in self._frame_ids.items()}

    # ----------------------------------------------------------------------------- batches

    def chain_soa(self, Q: np.ndarray, last: int = 7) -> SoAChain:
        """Frames of joints 0 (base) .. last for configurations Q (N, 7): the batch core.

        Arrays are "structure of arrays" (the batch on the last axis) and the constant joint
        placements enter through their non-zero entries only (Franka's are signed permutations),
        because on small batches numpy's cost is the number of calls, not the arithmetic: a
        stacked (N, 3, 3) matmul, or even an np.stack, costs several times one of these column
        updates. See SoAChain for the layout.
        """
        return self.chain_soa_t(np.ascontiguousarray(_as_batch(Q)[:, :last].T), last)

    def chain_soa_t(self, Qt: np.ndarray, last: int = 7) -> SoAChain:
        """chain_soa for configurations already laid out as (7, N) (or (last, N))."""
        n = Qt.shape[1]
        c = np.cos(Qt[:last])
        s = np.sin(Qt[:last])
        R = np.empty((3, 3, last + 1, n))
        P = np.empty((3, last + 1, n))
        R[:, :, 0] = np.eye(3)[:, :, None]
        P[:, 0] = 0.0
        for i in range(last):
            plan_t, plan_x, plan_y, plan_z = self._joint_plans[i]
            cols = (R[0, :, i], R[1, :, i], R[2, :, i])
            _combine_into(cols, plan_t, P[:, i + 1], base=P[:, i])
            _combine_into(cols, plan_z, R[2, :, i + 1])
            xa = _combine(cols, plan_x)
            ya = _combine(cols, plan_y)
            # Columns of (R A) RotZ(q): only x and y mix.
            x, y = R[0, :, i + 1], R[1, :, i + 1]
            np.multiply(xa, c[i], out=x)
            x += ya * s[i]
            np.multiply(ya, c[i], out=y)
            y -= xa * s[i]
        return SoAChain(R, P)

    def frame_soa(self, chain: SoAChain, frame: str) -> tuple[np.ndarray, np.ndarray]:
        """Rotation (3 columns, 3, N) and origin (3, N) of a named frame from a chain."""
        j = self._frame_joint[frame]
        R = chain.R[:, :, j]
        cols = (R[0], R[1], R[2])
        plan_x, plan_y, plan_z, plan_t = self._frame_plans[frame]
        n = R.shape[-1]
        Rf = np.empty((3, 3, n))
        _combine_into(cols, plan_x, Rf[0])
        _combine_into(cols, plan_y, Rf[1])
        _combine_into(cols, plan_z, Rf[2])
        pf = np.empty((3, n))
        _combine_into(cols, plan_t, pf, base=chain.P[:, j])
        return Rf, pf

    def jacobian_soa(self, chain: SoAChain, frame: str, origin: np.ndarray) -> np.ndarray:
        """LOCAL_WORLD_ALIGNED Jacobian (6, 7, N) of a point `origin` (3, N) moving with `frame`."""
        j = self._frame_joint[frame]
        n = origin.shape[1]
        J = np.zeros((6, 7, n)) if j < 7 else np.empty((6, 7, n))
        if j == 0:
            return J
        Z = chain.R[2, :, 1:j + 1]  # joint axes (3, j, N)
        D = origin[:, None, :] - chain.P[:, 1:j + 1]
        J[0, :j] = Z[1] * D[2] - Z[2] * D[1]
        J[1, :j] = Z[2] * D[0] - Z[0] * D[2]
        J[2, :j] = Z[0] * D[1] - Z[1] * D[0]
        J[3:, :j] = Z
        return J

    @staticmethod
    def _homogeneous(R: np.ndarray, p: np.ndarray) -> np.ndarray:
        n = p.shape[1]
        T = np.zeros((n, 4, 4))
        T[:, :3, :3] = R.transpose(2, 1, 0)  # R[column, component, n] -> T[n, component, column]
        T[:, :3, 3] = p.T
        T[:, 3, 3] = 1.0
        return T

    def fk_batch(self, Q: np.ndarray, frame: str = "tcp") -> np.ndarray:
        """Poses (N, 4, 4) of `frame` for configurations Q (N, 7)."""
        self._frame_id(frame)
        chain = self.chain_soa(Q, self._frame_joint[frame])
        return self._homogeneous(*self.frame_soa(chain, frame))

    def fk_all_batch(self, Q: np.ndarray, frames: tuple[str, ...] | None = None) -> np.ndarray:
        """Poses (N, F, 4, 4) of `frames` (default: all of frame_names, in that order)."""
        names = self.frame_names if frames is None else tuple(frames)
        for f in names:
            self._frame_id(f)
        chain = self.chain_soa(Q, max(self._frame_joint[f] for f in names))
        return np.stack([self._homogeneous(*self.frame_soa(chain, f)) for f in names], axis=1)

    def fk_jacobian_batch(self, Q: np.ndarray, frame: str = "tcp") -> tuple[np.ndarray, np.ndarray]:
        """Poses (N, 4, 4) and LOCAL_WORLD_ALIGNED Jacobians (N, 6, 7) of `frame`, one chain pass."""
        self._frame_id(frame)
        chain = self.chain_soa(Q, self._frame_joint[frame])
        R, p = self.frame_soa(chain, frame)
        J = self.jacobian_soa(chain, frame, p)
        return self._homogeneous(R, p), np.ascontiguousarray(J.transpose(2, 0, 1))

    def jacobian_batch(self, Q: np.ndarray, frame: str = "tcp") -> np.ndarray:
        """LOCAL_WORLD_ALIGNED Jacobians (N, 6, 7) of `frame` for Q (N, 7)."""
        return self.fk_jacobian_batch(Q, frame)[1]

    def frame_joint(self, frame: str) -> int:
        """Index (0 = base, 1..7) of the last arm joint that moves `frame`."""
        self._frame_id(frame)
        return self._frame_joint[frame]

    # ----------------------------------------------------------------------------- helpers

    def random_configurations(self, n: int, rng: np.random.Generator | None = None,
                              margin: float = 0.0) -> np.ndarray:
        """n configurations (n, 7) uniform in the joint limits shrunk by margin."""
        rng = np.random.default_rng() if rng is None else rng
        return rng.uniform(self.limits.q_min + margin, self.limits.q_max - margin, size=(n, 7))
