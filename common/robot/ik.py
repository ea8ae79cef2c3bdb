"""Batched inverse kinematics for the Panda: many target poses at once, seeded near a configuration.

The planner calls `solve_ik` every cycle on the current grasp set (around 200 grasp poses of frame
"hand", see common/robot/gripper.py) seeded from the robot's present configuration, so that the
solutions it compares stay near where the arm is; `solve_ik_one` is the single-target, time-limited
solver (like Trac-IK's) for the planner's "paper" profile. Control does not use IK (RMPflow works
with Jacobians directly).

Method: damped least squares (Levenberg-Marquardt in its J J^T form), vectorised over the whole
batch in numpy with the batch on the last axis (PandaKinematics.chain_soa), because on this
project's CPUs the cost of numpy is the number of calls, not the arithmetic:

    dq = J^T (J J^T + lambda I)^-1 (e - J k d) + k d,     d = q_ref - q

e is the 6-D pose error in base (position; rotation as sin(angle) * axis of R_target R^T),
lambda = LAMBDA_SCALE * |e|^2 + LAMBDA_MIN damps far from the target and vanishes near it (so
the last iterations are Gauss-Newton steps), and k d is a null-space pull toward q_ref (the seed)
that keeps the 7th degree of freedom near the seed. Each step is scaled to at most MAX_STEP rad
and q is clamped into the joint limits. Targets that have not converged after max_iters are
retried from several starts each (where they stopped, perturbed seeds, uniform ones), all
failures of a round in one batch: a numpy call on 200 rows costs about what it costs on 2000,
so parallel candidates are nearly free while every extra sequential iteration is not.
Unreachable or non-finite targets end with success False and their best errors; nothing raises
for them.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from common.robot.kinematics import PandaKinematics
from common.robot.limits import JointLimits

__all__ = ["IKResult", "solve_ik", "solve_ik_one", "pose_error"]

LAMBDA_SCALE = 0.05
LAMBDA_MIN = 1e-6
MAX_STEP = 0.4  # rad per iteration, largest joint change
NULLSPACE_GAIN = 0.02
# Restart candidates near the seed: seed + N(0, sigma), sigma in rad for rounds 1, 2, ...
RESTART_SIGMAS = (0.3, 0.6, 1.0)


@dataclass(frozen=True, eq=False)
class IKResult:
    """Solutions of a batch of N targets.

    q: (N, 7) best configuration found for each target (within the joint limits);
    success: (N,) both tolerances met; pos_err (N,) m and rot_err (N,) rad at q;
    iters: (N,) damped-least-squares iterations spent on each target, restarts included.
    """

    q: np.ndarray
    success: np.ndarray
    pos_err: np.ndarray
    rot_err: np.ndarray
    iters: np.ndarray

    @property
    def solve_rate(self) -> float:
        return float(np.mean(self.success)) if self.success.size else 0.0


def _as_targets(targets: np.ndarray) -> np.ndarray:
    targets = np.asarray(targets, dtype=np.float64)
    if targets.shape == (4, 4):
        targets = targets[None]
    if targets.ndim != 3 or targets.shape[1:] != (4, 4):
        raise ValueError(f"expected target poses (N, 4, 4), got {targets.shape}")
    return targets


def _as_seeds(q_seed: np.ndarray, n: int) -> np.ndarray:
    q_seed = np.asarray(q_seed, dtype=np.float64)
    if q_seed.shape == (7,):
        return np.tile(q_seed, (n, 1))
    if q_seed.shape != (n, 7):
        raise ValueError(f"expected q_seed of shape (7,) or ({n}, 7), got {q_seed.shape}")
    return q_seed.copy()


def _target_soa(targets: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Targets (N, 4, 4) as the arrays _error_soa wants: rotation columns (3, 3, N), two of their
    component rotations for the cross products, and positions (3, N)."""
    t = np.ascontiguousarray(targets[:, :3, :3].transpose(2, 1, 0))  # [column k, component, n]
    return t, t[:, [2, 0, 1]].copy(), t[:, [1, 2, 0]].copy(), np.ascontiguousarray(targets[:, :3, 3].T)


def _take(target: tuple[np.ndarray, ...], idx: np.ndarray) -> tuple[np.ndarray, ...]:
    return tuple(a[..., idx] for a in target)


def _error_soa(frame: tuple[np.ndarray, np.ndarray], target: tuple[np.ndarray, ...]
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pose error e (6, N) of a frame (R (3 columns, 3, N), p (3, N)) to `target`, with |e_pos|
    and the rotation angle.

    The rotation part of e is 0.5 sum_k c_k x t_k = sin(angle) axis of R_t R^T (Siciliano's
    orientation error): the right direction, and the angle itself near convergence.
    """
    c, p = frame
    t, t_201, t_120 = target[0], target[1], target[2]
    e = np.empty((6, p.shape[1]))
    np.subtract(target[3], p, out=e[:3])
    v = e[3:]
    np.sum(c[:, [1, 2, 0]] * t_201 - c[:, [2, 0, 1]] * t_120, axis=0, out=v)
    v *= 0.5
    cos = 0.5 * (np.einsum("kin,kin->n", c, t) - 1.0)  # trace(R_t R^T) = 1 + 2 cos(angle)
    angle = np.arctan2(np.sqrt(np.einsum("in,in->n", v, v)), cos)
    return e, np.sqrt(np.einsum("in,in->n", e[:3], e[:3])), angle


def _solve_spd(A: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Solve A x = r for a batch of SPD systems A (m, m, N), r (m, N): Gauss-Jordan on rows.

    No pivoting is needed, A = J J^T + lambda I being symmetric positive definite. Gauss-Jordan
    rather than LAPACK: 4 numpy calls per row for the whole batch, where numpy.linalg.solve
    loops over the N matrices in C at a cost per matrix that exceeds this on N = 200.
    """
    m = A.shape[0]
    M = np.concatenate([A, r[:, None, :]], axis=1)  # augmented (m, m + 1, N)
    for k in range(m):
        row = M[k, k:] / M[k, k]
        M[:, k:] -= M[:, k, None] * row  # clears column k everywhere, row k included ...
        M[k, k:] = row  # ... which then gets its normalised self back
    return M[:, m]


def pose_error(kin: PandaKinematics, Q: np.ndarray, targets: np.ndarray, frame: str = "hand"
               ) -> tuple[np.ndarray, np.ndarray]:
    """Position (N,) m and rotation (N,) rad errors of `frame` at Q (N, 7) to targets (N, 4, 4)."""
    targets = _as_targets(targets)
    chain = kin.chain_soa(Q, kin.frame_joint(frame))
    _, pos, rot = _error_soa(kin.frame_soa(chain, frame), _target_soa(targets))
    return pos, rot


def _dls(kin: PandaKinematics, frame: str, target: tuple[np.ndarray, ...], Q: np.ndarray,
         Q_ref: np.ndarray, lo: np.ndarray, hi: np.ndarray, pos_tol: float, rot_tol: float,
         max_iters: int, groups: np.ndarray | None = None, n_groups: int = 0,
         deadline: float | None = None
         ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Damped least squares on a batch of rows; returns q (N, 7), success, pos_err, rot_err, iters.

    With `groups` (row -> target index), rows are candidates for the same target and a row stops
    as soon as any candidate of its group has converged. Stops early at `deadline`
    (time.perf_counter() seconds).
    """
    j = kin.frame_joint(frame)
    n = Q.shape[0]
    Qt = np.ascontiguousarray(Q.T)  # (7, N): the batch on the last axis throughout
    Qref_t = np.ascontiguousarray(Q_ref.T)
    lo_t, hi_t = lo[:, None], hi[:, None]
    iters = np.zeros(n, dtype=np.int64)
    eye = np.eye(6)[:, :, None]
    for it in range(max_iters + 1):
        chain = kin.chain_soa_t(Qt, j)
        pose = kin.frame_soa(chain, frame)
        e, pos_err, rot_err = _error_soa(pose, target)
        converged = (pos_err < pos_tol) & (rot_err < rot_tol)
        if groups is None:
            active = ~converged
        else:
            active = ~np.bincount(groups, weights=converged, minlength=n_groups).astype(bool)[groups]
        if it == max_iters or not active.any():
            break
        if deadline is not None and time.perf_counter() > deadline:
            break
        iters += active
        J = kin.jacobian_soa(chain, frame, pose[1])  # (6, 7, N)
        d = NULLSPACE_GAIN * (Qref_t - Qt)
        A = np.einsum("ikn,jkn->ijn", J, J)
        A += eye * (LAMBDA_SCALE * np.einsum("in,in->n", e, e) + LAMBDA_MIN)
        r = e - np.einsum("ikn,kn->in", J, d)
        dq = np.einsum("ikn,in->kn", J, _solve_spd(A, r)) + d
        # Largest joint step at most MAX_STEP; converged rows stay put.
        dq *= active * np.minimum(1.0, MAX_STEP / np.maximum(np.abs(dq).max(axis=0), 1e-12))
        Qt += dq
        np.minimum(np.maximum(Qt, lo_t, out=Qt), hi_t, out=Qt)
    success = (pos_err < pos_tol) & (rot_err < rot_tol)
    return Qt.T.copy(), success, pos_err, rot_err, iters


def solve_ik(kin: PandaKinematics, targets: np.ndarray, q_seed: np.ndarray, frame: str = "hand",
             pos_tol: float = 1e-4, rot_tol: float = 1e-3, max_iters: int = 6, restarts: int = 2,
             rng: np.random.Generator | None = None, limits: JointLimits | None = None,
             restart_candidates: int = 16) -> IKResult:
    """Solve IK for targets (N, 4, 4) of `frame` in base, seeded from q_seed (7,) or (N, 7).

    Solutions stay near the seed: the first attempt starts there and the null-space term pulls
    toward it. Each of `restarts` extra rounds retries the failures from `restart_candidates`
    starts per target at once (half near the seed, half uniform in the limits), keeping the
    converged candidate nearest the seed. `max_iters` is per round. Never raises for
    unreachable targets: they come back with success False and their smallest errors.
    """
    targets = _as_targets(targets)
    n = targets.shape[0]
    limits = kin.limits if limits is None else limits
    rng = np.random.default_rng() if rng is None else rng
    seeds = limits.clip(_as_seeds(q_seed, n))
    lo, hi = limits.q_min, limits.q_max
    # A NaN target must not poison the batch: solve the seed's own pose instead, report failure.
    broken = ~np.all(np.isfinite(targets), axis=(1, 2))
    if broken.any():
        targets = targets.copy()
        targets[broken] = kin.fk_batch(seeds[broken], frame)
    target = _target_soa(targets)

    q, success, pos_err, rot_err, iters = _dls(kin, frame, target, seeds, seeds, lo, hi,
                                               pos_tol, rot_tol, max_iters)
    k = max(int(restart_candidates), 1)
    for round_ in range(restarts):
        failed = np.flatnonzero(~success)
        if failed.size == 0:
            break
        # Candidates: where the last round ended (slow convergers just go on), the seed perturbed
        # with growing noise, and uniform starts for the second half.
        sigma = RESTART_SIGMAS[min(round_, len(RESTART_SIGMAS) - 1)]
        near = seeds[failed, None, :] + rng.normal(0.0, sigma, (failed.size, k, 7))
        far = rng.uniform(lo, hi, (failed.size, k, 7))
        use_far = np.arange(k) >= (k + 1) // 2
        start = np.where(use_far[None, :, None], far, near)
        start[:, 0] = q[failed]
        start = np.clip(start, lo, hi).reshape(-1, 7)
        rows = np.repeat(failed, k)
        group = np.repeat(np.arange(failed.size), k)
        q2, s2, p2, r2, i2 = _dls(kin, frame, _take(target, rows), start, seeds[rows], lo, hi,
                                  pos_tol, rot_tol, max_iters, group, failed.size)
        iters[failed] += i2.reshape(failed.size, k).max(axis=1)
        # Per target: the converged candidate nearest the seed, else the one with least error.
        distance = np.abs(q2 - seeds[rows]).sum(axis=1)
        score = np.where(s2, distance, 1e6 + p2 + r2).reshape(failed.size, k)
        pick = np.arange(failed.size) * k + score.argmin(axis=1)
        better = s2[pick] | (p2[pick] + r2[pick] < pos_err[failed] + rot_err[failed])
        idx, pick = failed[better], pick[better]
        q[idx], success[idx], pos_err[idx], rot_err[idx] = q2[pick], s2[pick], p2[pick], r2[pick]
    success[broken] = False
    pos_err[broken] = rot_err[broken] = np.inf
    return IKResult(q=q, success=success, pos_err=pos_err, rot_err=rot_err, iters=iters)


def solve_ik_one(kin: PandaKinematics, target: np.ndarray, q_seed: np.ndarray, frame: str = "hand",
                 pos_tol: float = 1e-5, rot_tol: float = 1e-4, time_limit: float = 0.005,
                 max_iters: int = 30, batch: int = 16, rng: np.random.Generator | None = None,
                 limits: JointLimits | None = None) -> IKResult:
    """One target (4, 4), like Trac-IK: keep trying until solved or `time_limit` seconds pass.

    Each round runs `batch` starts at once (the first round: q_seed and batch - 1 random ones;
    later rounds: random ones) and ends when any converges; among converged candidates the one
    nearest q_seed wins. The time limit is checked every iteration. Returns an IKResult, N = 1.
    """
    deadline = time.perf_counter() + time_limit
    target = _as_targets(target)
    if target.shape[0] != 1:
        raise ValueError("solve_ik_one takes one target pose (4, 4)")
    limits = kin.limits if limits is None else limits
    rng = np.random.default_rng() if rng is None else rng
    seed = limits.clip(_as_seeds(q_seed, 1))
    wide = _take(_target_soa(target), np.zeros(batch, dtype=np.int64))
    group = np.zeros(batch, dtype=np.int64)
    best: tuple[np.ndarray, bool, float, float] | None = None
    total_iters = 0
    first = True
    while first or (not best[1] and time.perf_counter() < deadline):
        starts = rng.uniform(limits.q_min, limits.q_max, (batch, 7))
        if first:
            starts[0] = seed[0]
        first = False
        q, ok, pos, rot, iters = _dls(kin, frame, wide, starts, np.repeat(seed, batch, axis=0),
                                      limits.q_min, limits.q_max, pos_tol, rot_tol, max_iters,
                                      group, 1, deadline)
        total_iters += int(iters.max())
        if ok.any():
            k = int(np.argmin(np.where(ok, np.abs(q - seed).sum(axis=1), np.inf)))
        else:
            k = int(np.argmin(pos + rot))
        if best is None or ok[k] or pos[k] + rot[k] < best[2] + best[3]:
            best = (q[k], bool(ok[k]), float(pos[k]), float(rot[k]))
    return IKResult(q=best[0][None].copy(), success=np.array([best[1]]), pos_err=np.array([best[2]]),
                    rot_err=np.array([best[3]]), iters=np.array([total_iters]))
