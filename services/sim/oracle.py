"""A scripted robot that knows the ground truth: the sim's own end-to-end check.

It drives a `World`'s Franka driver directly (no bus), the way HandoverSim's oracle policies
do: once the giver presents the object it reads the object's true pose, takes the object's
known-good grasp (`ObjectHandle.oracle_in_body`, services/sim/objects.py), moves to a standoff
`standoff_m` behind it along the approach axis (minimum-jerk joint motion), goes straight in
(IK along the line), closes the gripper, waits for the giver to let go, and carries the object
to the drop region. Used by tests (a whole handover judged a success; a deliberate jab at the
hand judged hand_contact) and by anyone checking a new object or scenario:

    python -m services.sim.oracle --scenario systematic_banana_flat --seed 0

It is not the paper's method: no perception, no re-planning against the hand.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass

import mujoco
import numpy as np

from common.robot.ik import solve_ik, solve_ik_one
from common.robot.kinematics import PandaKinematics
from common.robot.limits import Q_HOME, V_MAX
from services.sim.objects import GRASP_DEPTH
from services.sim.world import World

_KIN: PandaKinematics | None = None


def _kin() -> PandaKinematics:
    global _KIN
    if _KIN is None:
        _KIN = PandaKinematics()
    return _KIN


def _min_jerk(s: float) -> float:
    s = min(max(s, 0.0), 1.0)
    return s * s * s * (10 - 15 * s + 6 * s * s)


@dataclass
class _Move:
    q0: np.ndarray
    q1: np.ndarray
    t0: float
    duration: float

    def at(self, t: float) -> tuple[np.ndarray, bool]:
        s = (t - self.t0) / self.duration
        return self.q0 + (self.q1 - self.q0) * _min_jerk(s), s >= 1.0


class OracleHandover:
    """Call `step()` before every `world.tick()`; `phase` says where it is."""

    def __init__(self, world: World, standoff_m: float = 0.12, speed_scale: float = 0.3,
                 target: np.ndarray | None = None):
        if world.object_handle is None:
            raise ValueError("the oracle needs an object to take")
        self.world = world
        self.kin = _kin()
        self.standoff = standoff_m
        self.speed_scale = speed_scale
        self.phase = "wait"
        self._move: _Move | None = None
        self._line: list[np.ndarray] = []
        self._t_phase = 0.0
        self.target = target  # optional hand pose override (tests aim it at the giver's hand)
        self._scratch = None

    def _duration(self, q0: np.ndarray, q1: np.ndarray) -> float:
        # min-jerk peaks at 1.875x the mean speed: keep that under speed_scale * V_MAX
        return max(0.5, float(np.max(np.abs(q1 - q0) / (self.speed_scale * V_MAX))) * 1.875)

    def grasp_pose(self) -> np.ndarray:
        """Pose of the Franka hand frame in base at closing (object's oracle grasp, now)."""
        if self.target is not None:
            return self.target
        w, h = self.world, self.world.object_handle
        body = w.model.body(h.oracle_body).id
        T = np.eye(4)
        T[:3, :3] = w.data.xmat[body].reshape(3, 3)
        T[:3, 3] = w.data.xpos[body]
        return T @ h.oracle_in_body

    def grasp_candidates(self) -> list[np.ndarray]:
        """The oracle grasp turned about its closing axis (through the point between the pads)
        and flipped about its approach axis, best first: approaching from the robot's side,
        away from the giver, and not from below. The pads keep touching the same two faces."""
        G = self.grasp_pose()
        if self.target is not None:
            return [G]
        depth = GRASP_DEPTH
        out = []
        for theta in np.deg2rad(np.arange(-90, 91, 15)):
            c, s_ = np.cos(theta), np.sin(theta)
            Ry = np.array([[c, 0, s_, 0], [0, 1, 0, 0], [-s_, 0, c, 0], [0, 0, 0, 1]])
            shift = np.eye(4)
            shift[2, 3] = depth
            for flip in (False, True):
                Rz = np.diag([-1.0, -1.0, 1.0, 1.0]) if flip else np.eye(4)
                out.append(G @ shift @ Ry @ np.linalg.inv(shift) @ Rz)
        p = G[:3, 3]
        forward = np.array([p[0], p[1], 0.0])
        forward /= max(np.linalg.norm(forward), 1e-9)

        def score(T):
            a = T[:3, 2]
            return float(a @ forward) - 0.5 * max(a[2], 0.0) - 0.2 * abs(theta_of(T))

        def theta_of(T):
            return float(np.arccos(np.clip(T[:3, 2] @ G[:3, 2], -1, 1)))

        ranked = sorted(out, key=score, reverse=True)
        return ranked + sorted(self._box_grasps(), key=score, reverse=True)

    def _box_grasps(self) -> list[np.ndarray]:
        """Grasps on the object's bounding box: pads closing across any side under 7 cm,
        approaching along another axis from either side, at points spread over the third
        (2 cm deep past the near face). Covers the parts the giver's hand leaves free."""
        w = self.world
        T_obj = w.object_pose()
        ext = np.asarray(w.object_spec.extents, float)
        out = []
        for c in range(3):
            if ext[c] > 0.07:
                continue
            for a in range(3):
                if a == c:
                    continue
                o = 3 - a - c  # the axis the grasp point slides along
                n_pts = max(1, int(ext[o] / 0.03))
                for sign in (1.0, -1.0):
                    approach = np.zeros(3)
                    approach[a] = sign
                    closing = np.zeros(3)
                    closing[c] = 1.0
                    x = np.cross(closing, approach)
                    R = np.stack([x, closing, approach], axis=1)
                    for k in range(n_pts):
                        p = np.zeros(3)
                        p[o] = (k + 0.5) / n_pts * ext[o] - ext[o] / 2 if n_pts > 1 else 0.0
                        p[a] = -sign * (ext[a] / 2 - min(0.02, ext[a] / 2))
                        H = np.eye(4)
                        H[:3, :3] = R
                        H[:3, 3] = p - GRASP_DEPTH * approach
                        out.append(T_obj @ H)
        return out

    def _ik(self, T: np.ndarray, seed: np.ndarray) -> np.ndarray | None:
        res = solve_ik(self.kin, T[None], seed, frame="hand", rng=np.random.default_rng(0))
        if bool(res.success[0]):
            return res.q[0]
        # the batched solver gives up quickly; the Trac-IK-like one keeps trying a while
        res = solve_ik_one(self.kin, T, seed, frame="hand", time_limit=0.03, rng=np.random.default_rng(0))
        return res.q[0] if bool(res.success[0]) else None

    def _plan(self, G: np.ndarray, q: np.ndarray):
        """Standoff configuration and the straight line in (IK every 5 mm), or None when IK
        fails or the arm would come within `clearance_m` of the giver on the way."""
        pre = G.copy()
        pre[:3, 3] -= self.standoff * G[:3, 2]
        q_pre = self._ik(pre, q)
        if q_pre is None:
            return None
        n = max(2, int(self.standoff / 0.005))
        seed, line = q_pre, []
        for k in range(1, n + 1):
            P = G.copy()
            P[:3, 3] -= self.standoff * (1 - k / n) * G[:3, 2]
            qk = self._ik(P, seed)
            if qk is None or np.max(np.abs(qk - seed)) > 0.2:  # no flips along the line
                return None
            line.append(qk)
            seed = qk
        if self.target is None:
            # Clear of the giver all the way in; clear of the object until the last 3 cm.
            move = [q + (q_pre - q) * s for s in np.linspace(0, 1, 12)]
            if any(self._near_giver(qk, with_object=True) for qk in move + line[:max(0, n - 6):2]):
                return None
            if any(self._near_giver(qk) for qk in line[::2]):
                return None
        return q_pre, line

    def _near_giver(self, q: np.ndarray, clearance_m: float = 0.01, with_object: bool = False) -> bool:
        """Would the arm at q (fingers open) be within clearance of the giver's hand and arm?
        MuJoCo's own collision detection on a scratch copy, with the giver's geoms inflated."""
        w = self.world
        m = w.model
        if self._scratch is None:
            self._scratch = mujoco.MjData(m)
        d = self._scratch
        d.qpos[:] = w.data.qpos
        d.mocap_pos[:] = w.data.mocap_pos
        d.mocap_quat[:] = w.data.mocap_quat
        w.set_arm(q, data=d)
        human = np.flatnonzero(w.geom_human | (w.geom_object if with_object else False))
        saved = m.geom_margin[human].copy()
        m.geom_margin[human] = clearance_m
        try:
            mujoco.mj_kinematics(m, d)
            mujoco.mj_collision(m, d)
        finally:
            m.geom_margin[human] = saved
        g = d.contact.geom[:d.ncon]
        if not len(g):
            return False
        rob, hum = w.geom_robot, w.geom_human | (w.geom_object if with_object else False)
        return bool(np.any((rob[g[:, 0]] & hum[g[:, 1]]) | (rob[g[:, 1]] & hum[g[:, 0]])))

    def step(self) -> None:
        w = self.world
        t = w.time
        robot = w.robot
        q = w.data.qpos[robot.qadr].copy()
        if self.phase == "wait":
            if w.judge.t_presented is not None and t - w.judge.t_presented > 0.3:
                for G in self.grasp_candidates():
                    plan = self._plan(G, q)
                    if plan is not None:
                        q_pre, self._line = plan
                        self.grasp = G
                        self._move = _Move(q, q_pre, t, self._duration(q, q_pre))
                        self.phase = "pregrasp"
                        return
                self.phase = "failed"
        elif self.phase == "pregrasp":
            qc, done = self._move.at(t)
            self._command(qc)
            if done:
                self.phase, self._t_phase = "approach", t
        elif self.phase == "approach":
            k = int((t - self._t_phase) / 0.04)  # 5 mm per 40 ms: 0.125 m/s
            if k >= len(self._line):
                self._command(self._line[-1])
                from common import messages as m

                robot.command_gripper(m.GripperCommand(header=m.Header(stamp_ns=0), action="grasp", width=0.0,
                                                       speed=0.1, force=40.0))
                self.phase, self._t_phase = "close", t
            else:
                self._command(self._line[k])
        elif self.phase == "close":
            self._command(self._line[-1])
            if w.released and t - self._t_phase > 0.2:
                self.phase, self._t_phase = "retreat", t
        elif self.phase == "retreat":
            # back out along the approach line first, away from the giver's hand
            k = len(self._line) - 1 - int((t - self._t_phase) / 0.02)
            if k < 0:
                q_home = Q_HOME.copy()
                self._move = _Move(q, q_home, t, self._duration(q, q_home))
                self.phase = "carry"
            else:
                self._command(self._line[k])
        elif self.phase == "carry":
            qc, done = self._move.at(t)
            self._command(qc)
            if done:
                self.phase = "hold"
        elif self.phase == "hold":
            self._command(Q_HOME)

    def _command(self, q: np.ndarray) -> None:
        self.world.robot.command_joint(q, None, self.world.time)


def run_episode(world: World, max_s: float = 40.0, oracle: OracleHandover | None = None):
    """Run the world with the oracle until the judge ends the episode; returns the end event."""
    oracle = oracle or OracleHandover(world)
    while world.time < max_s and not world.done:
        oracle.step()
        world.tick()
    ends = [e for e in world.events if e.kind == "end"]
    return (ends[-1] if ends else None), oracle


def main(argv: list[str] | None = None) -> int:
    from services.sim.scenario import load_scenario

    p = argparse.ArgumentParser(prog="python -m services.sim.oracle", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", default="systematic_banana_flat")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--object", help="object name or OBJ/STL path overriding the scenario's")
    args = p.parse_args(argv)
    world = World(load_scenario(args.scenario), args.seed, object_override=args.object)
    end, oracle = run_episode(world)
    print({"scenario": args.scenario, "seed": args.seed, "phase": oracle.phase,
           "success": None if end is None else end.success, "flags": None if end is None else list(end.flags),
           "time_to_handover_s": None if end is None else end.time_to_handover_s, "sim_s": round(world.time, 3)})
    return 0 if end is not None and end.success else 1


if __name__ == "__main__":
    sys.exit(main())
