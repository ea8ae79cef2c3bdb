"""RMPflow for the Panda: the reactive policy behind `track_pose` and `home` (Ratliff et al. 2018;
Cheng et al. 2018).

Each leaf is a Riemannian motion policy (a, M) on a task space x = phi(q): a desired acceleration
and a metric saying how much that leaf matters in which directions. Leaves are pulled back to the
joints and resolved there:

    f = sum_i J_i^T M_i (a_i - Jdot_i qdot),   M = sum_i J_i^T M_i J_i,   qddot = M^+ f.

Leaves (parameters and their meaning in `RmpConfig`, starting values from RMP2's Franka config;
the attractor gains are scaled down from RMP2's 50 / 70 to 10 / 20 because the Panda's joint
acceleration limits cannot give 50 m/s^2 at the tcp, and a saturated attractor loses its damping
and oscillates: the resolved acceleration is scaled into the planning limits as a whole vector):
- target attractor on the tcp position: a = g d / (|d| + s) - k xdot, metric heavier near the target;
- two axis attractors (hand z = approach, hand y = finger axis) for the orientation;
- collision avoidance for each control sphere against its nearest obstacle point (the hand points
  of MotionCommand.obstacles) and against the table plane: a 1-D distance leaf
  a = g exp(-d/l) - (approach damping), metric (1 - d/r)^2 / d inside r, zero beyond;
- joint-limit barriers and a joint-velocity cap, in joint space;
- c-space damping and a weak posture spring toward home (resolves the arm's redundancy); in
  `home` mode the posture leaf becomes a primary task.

Approximations (for speed; one tick with 500 obstacle points stays well under a millisecond):
- Jdot qdot is neglected for every leaf (the curvature terms); at the speeds of a handover the
  velocity-dependent part they carry is small against the damping terms, and the last stage
  (ruckig) bounds what the resulting acceleration can do anyway;
- each control sphere sees only its nearest obstacle point (not every point within range);
- the control spheres are a coarse subset (28 of 44) of common/robot/collision.py's
  SphereModel on links 3..7, hand and fingers; obstacle clouds over `max_obstacle_points` are
  strided down.

Pure numpy over common/robot kinematics (pinocchio placements of the joints and frames); knows
nothing of the bus. `RmpFlow.evaluate(q, qdot, target, obstacles)` is one tick.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from common.robot.kinematics import PandaKinematics
from common.robot.limits import PANDA, JointLimits
from services.control.config import RmpConfig

__all__ = ["ControlSpheres", "control_spheres", "PoseTarget", "RmpResult", "RmpFlow"]


@dataclass(frozen=True, eq=False)
class ControlSpheres:
    """Spheres fixed on the arm's frames: frame name, centre in that frame (S, 3), radius (S,)."""

    frames: tuple[str, ...]
    centres: np.ndarray
    radii: np.ndarray

    def __len__(self) -> int:
        return len(self.frames)


CONTROL_LINKS = ("link3", "link4", "link5", "link6", "link7", "hand", "left_finger", "right_finger")


def control_spheres(kind: str = "coarse", kin: PandaKinematics | None = None) -> ControlSpheres:
    """RMPflow's control spheres, taken from common/robot/collision.py's SphereModel.

    Links 3..7, the hand and the fingers (link0..link2 sit below the shoulder, where neither the
    table nor a person's hand reaches them before reaching the links above). full: every sphere
    of SphereModel on those links (they enclose panda.xml's collision geometry); coarse: every
    other sphere of each link plus its last one, about half as many, for speed; the gaps this
    leaves are far smaller than the collision leaf's reach (`collision_radius`).
    """
    if kind not in ("coarse", "full"):
        raise ValueError(f"sphere set must be 'coarse' or 'full', not {kind!r}")
    from common.robot.collision import SphereModel

    model = SphereModel(kin)
    links = np.array(model.sphere_links)
    keep: list[int] = []
    for link in CONTROL_LINKS:
        idx = np.flatnonzero(links == link)
        if kind == "coarse" and len(idx) > 2:
            idx = np.unique(np.append(idx[::2], idx[-1]))
        keep += idx.tolist()
    keep_a = np.array(keep)
    return ControlSpheres(tuple(str(v) for v in links[keep_a]), model.local_centers[keep_a].copy(), model.radii[keep_a].copy())


@dataclass(frozen=True)
class PoseTarget:
    """Where the tcp should go: position (3,) and, optionally, rotation (3, 3) of the tcp/hand."""

    position: np.ndarray
    rotation: np.ndarray | None = None

    @classmethod
    def from_hand_pose(cls, T_hand: np.ndarray, hand_to_tcp: np.ndarray) -> "PoseTarget":
        """Target for the tcp from a hand-frame pose (4, 4) in base (MotionCommand.target)."""
        T = T_hand @ hand_to_tcp
        return cls(T[:3, 3].copy(), T[:3, :3].copy())


@dataclass(frozen=True)
class RmpResult:
    """One RMPflow tick: joint acceleration and what the leaves saw."""

    qdd: np.ndarray
    tcp_position: np.ndarray
    position_error: float
    rotation_error: float  # rad, between tcp and target orientation (0 without a rotation target)
    min_clearance: float  # m, smallest sphere-to-obstacle/table distance (inf when none)
    nearest_sphere: int
    saturation: float = 1.0  # > 1: the resolved acceleration was scaled down by this factor


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * x))


class RmpFlow:
    """The RMPflow tree of the Panda; one instance per thread (holds pinocchio data)."""

    def __init__(self, cfg: RmpConfig | None = None, limits: JointLimits = PANDA,
                 kin: PandaKinematics | None = None, spheres: ControlSpheres | None = None,
                 posture: np.ndarray | None = None):
        self.cfg = cfg or RmpConfig()
        self.limits = limits
        self.kin = kin or PandaKinematics(limits=limits)
        self.spheres = spheres or control_spheres(self.cfg.spheres, self.kin)
        self.posture = np.array(limits.q_home if posture is None else posture, dtype=np.float64)
        # per-joint bound on the resolved acceleration (the caller may lower it to what its
        # interpolator plans with)
        self.acc_limit = np.array(limits.a_max, dtype=np.float64)
        model = self.kin.model
        self._model = model
        self._data = model.createData()
        # Every sphere is fixed in its frame, and every frame in its parent joint: store each centre
        # in its parent joint's frame once, so a tick needs only the 7 joint placements.
        fids = [model.getFrameId(f) for f in self.spheres.frames]
        parent = np.array([model.frames[f].parentJoint for f in fids])
        self._sphere_joint = parent - 1  # index into joints 1..7
        self._sphere_local = np.array([model.frames[f].placement.act(c)
                                       for f, c in zip(fids, self.spheres.centres)])
        self._mask = (np.arange(1, 8)[None, :] <= parent[:, None]).astype(np.float64)  # (S, 7)
        tcp = model.frames[model.getFrameId("tcp")]
        if tcp.parentJoint != 7:
            raise ValueError("the tcp frame must hang on joint7")
        self._tcp_local = tcp.placement.homogeneous.copy()
        self._up = np.tile([0.0, 0.0, 1.0], (len(self.spheres), 1))
        self._obs_key: tuple | None = None
        T_hand = self.kin.fk(limits.q_home, "hand")
        T_tcp = self.kin.fk(limits.q_home, "tcp")
        self.hand_to_tcp = np.linalg.inv(T_hand) @ T_tcp

    # ------------------------------------------------------------------ kinematics of one tick

    def _placements(self, q: np.ndarray):
        """Joint axes Z (7, 3), origins O (7, 3), all joint frames (7, 4, 4) in base, tcp (4, 4)."""
        pin.forwardKinematics(self._model, self._data, q)
        oMi = self._data.oMi
        H = np.array([oMi[j].homogeneous for j in range(1, 8)])
        return H[:, :3, 2], H[:, :3, 3], H, H[6] @ self._tcp_local

    @staticmethod
    def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        # written out: np.cross costs several times more on small arrays
        out = np.empty(np.broadcast_shapes(a.shape, b.shape))
        out[..., 0] = a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1]
        out[..., 1] = a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2]
        out[..., 2] = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
        return out

    def _directional_jacobians(self, Z, ZxO, P, N, mask) -> np.ndarray:
        """Rows n_l^T J_l (L, 7) of points P (L, 3) along unit directions N (L, 3).

        n . (z_j x (p - o_j)) = z_j . (p x n) - n . (z_j x o_j): two small GEMMs instead of the
        (L, 7, 3) tensor of full point Jacobians.
        """
        return (self._cross(P, N) @ Z.T - N @ ZxO.T) * mask

    def sphere_centres(self, q: np.ndarray) -> np.ndarray:
        """Centres (S, 3) of the control spheres in base at q (for tests and tools)."""
        _, _, H, _ = self._placements(np.asarray(q, dtype=np.float64))
        return self._centres(H)

    def _centres(self, H: np.ndarray) -> np.ndarray:
        Hs = H[self._sphere_joint]
        return (Hs[:, :3, :3] * self._sphere_local[:, None, :]).sum(2) + Hs[:, :3, 3]

    # ------------------------------------------------------------------ the tick

    def evaluate(self, q: np.ndarray, qd: np.ndarray, target: PoseTarget | None,
                 obstacles: np.ndarray | None = None, home: bool = False) -> RmpResult:
        """Resolved joint acceleration (7,) at (q, qd) for a tcp target and obstacle points (N, 3).

        home=True makes the posture leaf a primary task (`home_posture_*`): going home means
        reaching the home configuration, not only its tcp pose.
        """
        cfg = self.cfg
        if home:
            p_metric, p_gain, p_damp = cfg.home_posture_metric, cfg.home_posture_gain, cfg.home_posture_damping
        else:
            p_metric, p_gain, p_damp = cfg.posture_metric, cfg.posture_gain, cfg.posture_damping
        q = np.asarray(q, dtype=np.float64)
        qd = np.asarray(qd, dtype=np.float64)
        Z, O, H, T_tcp = self._placements(q)
        M = np.zeros((7, 7))
        f = np.zeros(7)

        R_tcp, p_tcp = T_tcp[:3, :3], T_tcp[:3, 3]
        pos_err = 0.0
        rot_err = 0.0
        if target is not None:
            # Position attractor and the two axis attractors as one 9-row task with a diagonal
            # metric: one pullback instead of three.
            J_tcp = self._cross(Z, p_tcp[None, :] - O).T  # (3, 7): column j is z_j x (p - o_j)
            d = np.asarray(target.position, dtype=np.float64) - p_tcp
            dist = float(np.linalg.norm(d))
            pos_err = dist
            w_pos = cfg.target_metric_far + cfg.target_metric_near * np.exp(-dist * dist / (2 * cfg.target_metric_radius ** 2))
            rows, acc, wts = [J_tcp], [cfg.target_gain * d / (dist + cfg.target_softness)], [np.full(3, w_pos)]
            damp = [np.full(3, cfg.target_damping)]
            if target.rotation is not None and cfg.axis_metric > 0:
                R_t = np.asarray(target.rotation, dtype=np.float64)
                cosang = (np.trace(R_t.T @ R_tcp) - 1.0) / 2.0
                rot_err = float(np.arccos(min(max(cosang, -1.0), 1.0)))
                # d(R e_k)/dt = w x (R e_k): for the axes k = z, y, rows of -[x]_x Jw
                X = R_tcp[:, [2, 1]].T  # (2, 3)
                Jx = -self._cross(X[:, None, :], Z[None, :, :]).transpose(0, 2, 1)  # (2, 3, 7)
                E = R_t[:, [2, 1]].T - X
                En = np.sqrt((E * E).sum(1))
                rows.append(Jx.reshape(6, 7))
                acc.append((cfg.axis_gain * E / (En[:, None] + cfg.axis_softness)).reshape(6))
                wts.append(np.full(6, cfg.axis_metric))
                damp.append(np.full(6, cfg.axis_damping))
            J = np.concatenate(rows)
            a = np.concatenate(acc) - np.concatenate(damp) * (J @ qd)
            w = np.concatenate(wts)
            M += (J.T * w) @ J
            f += J.T @ (w * a)

        # --- collision avoidance: nearest obstacle point and the table, per sphere
        min_clear = np.inf
        nearest = -1
        have_obs = obstacles is not None and len(obstacles) > 0
        if (have_obs or cfg.table_enabled) and cfg.collision_metric > 0:
            C = self._centres(H)
            ZxO = self._cross(Z, O)
            r = self.spheres.radii
            dists, dirs, pts, masks = [], [], [], []
            if have_obs:
                P, P2 = self._obstacle_cache(obstacles)
                # |c - p|^2 = |c|^2 - 2 c.p + |p|^2 as one GEMM: far cheaper than (S, N, 3) diffs
                d2 = (C * C).sum(1)[:, None] - 2.0 * (C @ P.T) + P2[None, :]
                idx = np.argmin(d2, axis=1)
                diff = C - P[idx]
                centre_d = np.sqrt((diff * diff).sum(1))
                dists.append(centre_d - r)
                dirs.append(diff / np.maximum(centre_d, 1e-9)[:, None])
                pts.append(C)
                masks.append(self._mask)
            if cfg.table_enabled:
                dists.append(C[:, 2] - r - cfg.table_height)
                dirs.append(self._up)
                pts.append(C)
                masks.append(self._mask)
            x = np.concatenate(dists)
            if len(dists) == 1:
                J = self._directional_jacobians(Z, ZxO, pts[0], dirs[0], masks[0])
            else:  # obstacles and table leaves in one pass
                J = self._directional_jacobians(Z, ZxO, np.concatenate(pts), np.concatenate(dirs),
                                                np.concatenate(masks))  # (L, 7)
            xd = J @ qd
            k = int(np.argmin(x))
            min_clear = float(x[k])
            nearest = k % len(C)
            active = x < cfg.collision_radius
            if np.any(active):
                x, J, xd = x[active], J[active], xd[active]
                xc = np.maximum(x, 0.005)
                approach = np.minimum(xd, 0.0)
                a = (cfg.collision_gain * np.exp(-np.maximum(x, 0.0) / cfg.collision_length)
                     - cfg.collision_damping * approach * np.exp(-np.maximum(x, 0.0) / cfg.collision_damping_length))
                w = cfg.collision_metric * (1.0 - x / cfg.collision_radius) ** 2 / xc
                w *= 0.25 + 0.75 * _sigmoid(-xd / 0.05)  # weigh approaching more than leaving
                M += (J.T * w) @ J
                f += J.T @ (w * a)

        # --- joint limits (barrier per side) and velocity cap, diagonal in joint space
        lim = self.limits
        lo = q - lim.q_min - cfg.joint_limit_buffer
        hi = lim.q_max - q - cfg.joint_limit_buffer
        ell = cfg.joint_limit_length
        toward_lo = _sigmoid(-qd / 0.1)
        toward_hi = _sigmoid(qd / 0.1)
        e_lo = np.exp(np.minimum(-lo / ell, 10.0))  # capped: beyond the buffer it saturates
        e_hi = np.exp(np.minimum(-hi / ell, 10.0))
        w_lo = cfg.joint_limit_metric * e_lo * toward_lo
        w_hi = cfg.joint_limit_metric * e_hi * toward_hi
        a_lo = cfg.joint_limit_gain * e_lo - cfg.joint_limit_damping * np.minimum(qd, 0.0)
        a_hi = -cfg.joint_limit_gain * e_hi - cfg.joint_limit_damping * np.maximum(qd, 0.0)
        diag = w_lo + w_hi
        f += w_lo * a_lo + w_hi * a_hi
        s = np.abs(qd) / cfg.velocity_cap
        w_v = cfg.velocity_metric * np.minimum(np.maximum((s - 0.8) / 0.2, 0.0), 1.0) ** 2
        a_v = -cfg.velocity_gain * np.sign(qd) * np.maximum(np.abs(qd) - 0.8 * cfg.velocity_cap, 0.0)
        diag = diag + w_v
        f += w_v * a_v
        # --- c-space damping and posture
        w_d = cfg.damping_metric + cfg.damping_metric_speed * float(np.linalg.norm(qd))
        f += w_d * (-cfg.damping_gain * qd)
        f += p_metric * (p_gain * (self.posture - q) - p_damp * qd)
        diag = diag + w_d + p_metric + cfg.regularisation
        M[np.diag_indices(7)] += diag

        qdd = np.linalg.solve(M, f)
        # Scale the whole vector into the acceleration bound: clipping joint by joint would turn
        # the resolved acceleration and send the tcp sideways (and the null space spinning).
        bound = np.minimum(cfg.max_joint_acceleration, self.acc_limit)
        over = float(np.max(np.abs(qdd) / bound))
        if over > 1.0:
            qdd = qdd / over
        return RmpResult(qdd, p_tcp.copy(), pos_err, rot_err, min_clear, nearest, max(over, 1.0))

    def _obstacle_cache(self, obstacles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # The same cloud comes back every tick until the next MotionCommand: convert, stride and
        # square it once per cloud, not once per tick.
        if self._obs_key is not None and self._obs_key[0] is obstacles:
            return self._obs_key[1], self._obs_key[2]
        P = np.asarray(obstacles, dtype=np.float64)
        if len(P) > self.cfg.max_obstacle_points:
            P = P[:: int(np.ceil(len(P) / self.cfg.max_obstacle_points))]
        P = np.ascontiguousarray(P)
        P2 = (P * P).sum(1)
        self._obs_key = (obstacles, P, P2)
        return P, P2

    def tcp_pose(self, q: np.ndarray) -> np.ndarray:
        return self.kin.fk(np.asarray(q, dtype=np.float64), "tcp")
