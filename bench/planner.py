"""Planner benchmark: tick time, feasible grasps found, grasp switches while still and after a turn.

Prints one JSON object:
- tick_p50_ms / tick_p90_ms: one `Planner.tick` (selection with 100 grasps = 200 candidates
  after flips, IK, collision checks, task model, command) on this CPU, batched IK (target <= 30),
  wall clock; tick_cpu_*: the same in thread CPU time, which a machine shared with other jobs
  does not inflate (load_avg_1min says how shared it was); tick_paper_*: ``ik_mode="paper"``
  (one IK at a time in cost order, Trac-IK style 5 ms limit each). Each tick here is the first
  on its scene (planner reset: no warm IK seeds), the planner's worst case; tick_warm_*: the
  ticks of the still-hand runs, as the running planner ticks (seeds from the tick before);
- feasible_found: share of scenes that have a feasible grasp (an exhaustive oracle: every
  candidate, IK from several seeds, RRT allowed for each) where the first planner tick on the
  scene finds one (target >= 0.99); feasible_found_3_ticks: within the first three ticks (0.2 s
  at 15 Hz), as the running planner sees a scene;
- switches_still: changes of the chosen grasp (id and flip) per second while the hand holds
  still (tremor only), grasps coming from the grasping pipeline each frame (target < 0.2);
  standoff_jumps_still: the same counting only changes that move the standoff by more than
  3 cm or 15 degrees (a switch to a near-identical grasp, e.g. when the grasping service drops
  the chosen id from its published best 100, moves the robot by millimetres);
- switch_after_rotation: the share of scenes where turning object and hand by 90 degrees about
  the axis toward the robot makes the planner choose another grasp (reported with the count).

Scenes are SYNTHETIC (said in the output as "scenes": "synthetic"): a box or cylinder object
(4-20 cm) in the handover zone 0.5-0.7 m in front of the robot at 0.3-0.5 m height, tilted 0, 45
or 90 degrees, held by a point-cloud hand (palm and four fingers) from below, from the side or at
one end, on the human's side; surface points with 2 mm noise. Grasps come from the project's
grasping pipeline at its service defaults (services/grasping: analytic sampler +
Metropolis-Hastings refinement, best 100 published), as the planner would receive them; for
the tick-time scenes a set with fewer than 100 is filled to 100 with perturbed copies (+-2 cm,
+-10 degrees about z) so that every timed tick has 200 candidates after flips.

    nice -n 10 .venv/bin/python bench/planner.py --scenes 40
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from common import messages as m  # noqa: E402
from common.geometry import make_transform, matrix_to_pose, rot_axis  # noqa: E402
from services.planner.config import PlannerConfig  # noqa: E402
from services.planner.planner import Planner  # noqa: E402
from services.planner.select import CheckParams, RobotChecker, grasp_cost, make_candidates, pose_error  # noqa: E402

FPS = 15
MS = 1_000_000


# --- synthetic scenes --------------------------------------------------------------------------


def _box_surface(half: np.ndarray, n: int, rng) -> np.ndarray:
    areas = np.array([half[1] * half[2], half[0] * half[2], half[0] * half[1]]) * 2
    face = rng.choice(6, size=n, p=np.repeat(areas, 2) / np.repeat(areas, 2).sum())
    p = rng.uniform(-1, 1, size=(n, 3)) * half
    axis = face // 2
    sign = np.where(face % 2 == 0, 1.0, -1.0)
    p[np.arange(n), axis] = sign * half[axis]
    return p


def _cylinder_surface(r: float, h: float, n: int, rng) -> np.ndarray:
    side = rng.random(n) < (2 * np.pi * r * h) / (2 * np.pi * r * h + 2 * np.pi * r * r)
    a = rng.uniform(0, 2 * np.pi, n)
    rr = np.where(side, r, r * np.sqrt(rng.random(n)))
    z = np.where(side, rng.uniform(-h / 2, h / 2, n), np.where(rng.random(n) < 0.5, h / 2, -h / 2))
    return np.stack([rr * np.cos(a), rr * np.sin(a), z], axis=1)


def _hand_cloud(rng, n: int = 400) -> np.ndarray:
    """A right hand in its own frame: palm in the xy plane (normal +z), fingers along +x."""
    palm = rng.uniform([-0.045, -0.04, -0.012], [0.045, 0.04, 0.012], size=(n // 2, 3))
    fingers = []
    for k, y in enumerate((-0.03, -0.01, 0.01, 0.03)):
        m_ = n // 8
        t = rng.uniform(0, 0.07 + 0.01 * (k in (1, 2)), m_)
        # fingers curl up around what the palm holds
        ang = t / 0.07 * 1.2
        x = 0.045 + 0.035 * np.sin(ang)
        z = 0.035 * (1 - np.cos(ang))
        fingers.append(np.stack([x, np.full(m_, y), z], 1) + rng.normal(0, 0.006, (m_, 3)))
    return np.concatenate([palm, *fingers])


class Scene:
    """Object + hand at a pose; `clouds(t)` gives noisy clouds with tremor at time t."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.center = rng.uniform([0.5, -0.15, 0.3], [0.7, 0.15, 0.5])
        self.kind = str(rng.choice(["box", "cylinder"]))
        if self.kind == "box":
            half = rng.uniform([0.02, 0.02, 0.05], [0.04, 0.05, 0.10])
            self.obj_local = _box_surface(half, 1200, rng)
            self.half = half
        else:
            r, h = rng.uniform(0.025, 0.04), rng.uniform(0.10, 0.20)
            self.obj_local = _cylinder_surface(r, h, 1200, rng)
            self.half = np.array([r, r, h / 2])
        tilt = np.radians(rng.choice([0.0, 45.0, 90.0]))
        yaw = rng.uniform(-np.pi / 4, np.pi / 4)
        self.R_obj = rot_axis("z", yaw) @ rot_axis("y", tilt)
        self.grip = str(rng.choice(["below", "side", "end"]))
        hand = _hand_cloud(rng)
        # the hand in the object frame, on the human's side (+x in base) or under the object
        if self.grip == "below":
            T_h = make_transform(np.eye(3), [0.0, 0.0, -self.half[2] - 0.014])
            hand_obj = hand @ T_h[:3, :3].T + T_h[:3, 3]
            hand_base = hand_obj @ self.R_obj.T
        else:
            # palm facing the object from +x (base), fingers wrapping around it
            R_side = rot_axis("y", -np.pi / 2) @ rot_axis("z", np.pi / 2)
            off = 0.01 if self.grip == "side" else -0.5 * self.half[2]
            hb = hand @ R_side.T
            hb[:, 2] += off
            # put the palm just behind the object's far side along +x
            extent = np.max(np.abs((self.obj_local @ self.R_obj.T)[:, 0]))
            hb[:, 0] += extent + 0.014
            hand_base = hb
        self.hand_local = hand_base  # relative to the object centre, base axes
        self.turn = np.eye(3)

    def rotate(self, angle: float) -> None:
        """Turn object and hand together about the axis toward the robot (base x)."""
        self.turn = rot_axis("x", angle) @ self.turn

    def clouds(self, t: float, stamp_ns: int) -> m.HandObjectClouds:
        rng = self.rng
        tremor = 0.0015 * np.array([np.sin(2 * np.pi * 1.3 * t), np.sin(2 * np.pi * 0.9 * t + 1), np.sin(2 * np.pi * 1.7 * t + 2)])
        c = self.center + tremor
        obj = (self.obj_local @ self.R_obj.T) @ self.turn.T + c + rng.normal(0, 0.002, (len(self.obj_local), 3))
        hand = self.hand_local @ self.turn.T + c + rng.normal(0, 0.002, (len(self.hand_local), 3))
        palm_T = make_transform(self.turn, hand.mean(axis=0))
        return m.HandObjectClouds(
            header=m.Header(stamp_ns=stamp_ns), hand_points=hand.astype(np.float32),
            object_points=obj.astype(np.float32), palm=matrix_to_pose(palm_T),
        )


class GraspSource:
    """The grasping service's pipeline at its defaults (analytic sampler, MH refinement of 200
    kept grasps, resampled below 100), publishing the best 100 as the service does."""

    def __init__(self, seed: int, publish: int = 100):
        from services.grasping.config import GraspingConfig
        from services.grasping.pipeline import pipeline_from_config

        self.pipe = pipeline_from_config(GraspingConfig(seed=seed))
        self.n = publish

    def grasps(self, clouds: m.HandObjectClouds, stamp_ns: int, top_up: bool = False) -> m.GraspSet:
        """The published set; with top_up, filled to `n` with perturbed copies (for tick timing)."""
        from common.geometry import pose_to_matrix

        res = self.pipe.process(np.asarray(clouds.object_points, np.float64), np.asarray(clouds.hand_points, np.float64),
                                pose_to_matrix(clouds.palm))
        st = res.state
        k = min(self.n, len(st))
        poses, scores = st.poses[:k].astype(np.float64), st.scores[:k].astype(np.float32)
        ids, widths = st.ids[:k].astype(np.int64), st.widths[:k].astype(np.float32)
        if top_up and 0 < k < self.n:
            # like the refinement's own perturbations: +-2 cm, and +-10 degrees about z
            rng = np.random.default_rng(int(stamp_ns) % (1 << 32))
            pick = rng.integers(0, k, self.n - k)
            extra = poses[pick].copy()
            extra[:, :3, 3] += rng.uniform(-0.02, 0.02, (len(pick), 3))
            for e, a in zip(extra, rng.uniform(-0.17, 0.17, len(pick))):
                e[:3, :3] = e[:3, :3] @ rot_axis("z", a)
            poses = np.concatenate([poses, extra])
            scores = np.concatenate([scores, 0.9 * scores[pick]]).astype(np.float32)
            ids = np.concatenate([ids, 1_000_000 + np.arange(len(pick))])
            widths = np.concatenate([widths, widths[pick]])
        return m.GraspSet(
            header=m.Header(stamp_ns=stamp_ns), poses=np.ascontiguousarray(poses), scores=scores,
            ids=ids.astype(np.int64), widths=widths.astype(np.float32),
        )


def robot_state(q: np.ndarray, stamp_ns: int, kin) -> m.RobotState:
    return m.RobotState(header=m.Header(stamp_ns=stamp_ns), q=np.asarray(q, np.float64), dq=np.zeros(7),
                        gripper_width=0.08, grasped=False, ee_pose=matrix_to_pose(kin.fk(q, "tcp")))


# --- measurements ------------------------------------------------------------------------------


def oracle_feasible(planner: Planner, grasps: m.GraspSet, clouds: m.HandObjectClouds, q: np.ndarray,
                    rng) -> bool:
    """Is any candidate feasible? Every candidate, IK from 4 seeds, RRT allowed for each."""
    cfg = planner.config
    p = CheckParams(**{**cfg.checks.model_dump(), "max_checked": 10_000, "max_rrt_per_tick": 10_000,
                       "rrt_time_s": 0.2})
    chk = RobotChecker(p, kin=planner.kin, spheres=planner.checker.spheres)
    from services.planner.planner import subsample

    chk.update(q, subsample(np.asarray(clouds.hand_points), cfg.max_check_points))
    w = planner.weights
    cands = make_candidates(np.asarray(grasps.poses), np.asarray(grasps.scores), np.asarray(grasps.ids), w)
    order = np.argsort(grasp_cost(cands.standoff, cands.score, None, planner.home_hand, w))
    for attempt in range(4):
        if attempt:
            chk._seeds = {cands.key(i): planner.kin.limits.clip(q + rng.normal(0, 0.6, 7)) for i in range(len(cands))}
        if chk.check(cands, order).feasible is not None:
            return True
    return False


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", type=int, default=30, help="scenes for tick time and feasible_found")
    ap.add_argument("--still-scenes", type=int, default=4, help="scenes for switches_still / rotation")
    ap.add_argument("--still-s", type=float, default=6.0, help="seconds of still hand per scene")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(args.seed)

    cfg = PlannerConfig()
    planner = Planner(cfg)
    paper = Planner(PlannerConfig(checks={"ik_mode": "paper"}), checker=None)
    kin = planner.kin
    q_home = planner.q_home

    ticks, ticks_paper, n_cand = [], [], []
    cpu, cpu_paper = [], []
    oracle_yes = found_when_oracle = found3_when_oracle = found_any = 0
    rejected: dict[str, int] = {}
    for s in range(args.scenes):
        scene = Scene(np.random.default_rng(args.seed * 1000 + s))
        src = GraspSource(seed=s)
        t_ns = 10**12
        # a few frames so the refined set has settled, as in the running system
        for k in range(4):
            cl = scene.clouds(k / FPS, t_ns)
            gs = src.grasps(cl, t_ns, top_up=True)
            t_ns += 66 * MS
        if not len(gs.poses):
            continue
        st = robot_state(q_home, t_ns, kin)
        cl = cl.model_copy(update={"header": m.Header(stamp_ns=t_ns)})
        gs = gs.model_copy(update={"header": m.Header(stamp_ns=t_ns)})
        for pl, store, cpu_store in ((planner, ticks, cpu), (paper, ticks_paper, cpu_paper)):
            pl.reset()
            t0, c0 = time.perf_counter(), time.thread_time()
            out = pl.tick(t_ns, gs, cl, st)
            store.append((time.perf_counter() - t0) * 1e3)
            cpu_store.append((time.thread_time() - c0) * 1e3)
            if pl is planner:
                sel = out.selection
                n_cand.append(0 if sel is None else sel.n_candidates)
                got = sel is not None and sel.found
                found_any += got
                if sel is not None:
                    for k_, v in sel.rejected.items():
                        rejected[k_] = rejected.get(k_, 0) + v
        # the running planner ticks at 15 Hz on a settling grasp set: also within 3 ticks (0.2 s)
        got3 = got
        for k in range(1, 3):
            if got3:
                break
            t_k = t_ns + k * 66 * MS
            out = planner.tick(t_k, gs.model_copy(update={"header": m.Header(stamp_ns=t_k)}),
                               cl.model_copy(update={"header": m.Header(stamp_ns=t_k)}), robot_state(q_home, t_k, kin))
            got3 = out.selection is not None and out.selection.found
        orc = got3 or oracle_feasible(planner, gs, cl, q_home, rng)
        if orc:
            oracle_yes += 1
            found_when_oracle += got
            found3_when_oracle += got3

    # switches while still, and after a 90 degree turn
    switches, jumps, seconds, turned, turn_scenes = 0, 0, 0.0, 0, 0
    warm, warm_cpu, warm_cand = [], [], []
    for s in range(args.still_scenes):
        scene = Scene(np.random.default_rng(10_000 + args.seed * 1000 + s))
        src = GraspSource(seed=100 + s)
        planner.reset()
        t_ns = 10**12
        last = None
        n_ticks = int(args.still_s * FPS)
        keys, poses = [], []
        for k in range(n_ticks):
            cl = scene.clouds(k / FPS, t_ns)
            gs = src.grasps(cl, t_ns)
            t0, c0 = time.perf_counter(), time.thread_time()
            out = planner.tick(t_ns, gs, cl, robot_state(q_home, t_ns, kin))
            warm.append((time.perf_counter() - t0) * 1e3)
            warm_cpu.append((time.thread_time() - c0) * 1e3)
            warm_cand.append(out.selection.n_candidates if out.selection is not None else 0)
            sel = out.selection
            found = sel is not None and sel.found
            keys.append(sel.key if found else None)
            poses.append(sel.standoff if found else None)
            t_ns += 66 * MS
        # count after the first second (the refined set settles)
        settled = [(k_, p_) for k_, p_ in zip(keys[FPS:], poses[FPS:]) if k_ is not None]
        for (a, pa), (b, pb) in zip(settled, settled[1:]):
            switches += a != b
            dp, dr = pose_error(pa, pb)
            jumps += dp > 0.03 or dr > np.radians(15)
        seconds += len(keys[FPS:]) / FPS
        before = settled[-1] if settled else None
        scene.rotate(np.pi / 2)
        after = None
        for k in range(2 * FPS):
            cl = scene.clouds((n_ticks + k) / FPS, t_ns)
            gs = src.grasps(cl, t_ns)
            out = planner.tick(t_ns, gs, cl, robot_state(q_home, t_ns, kin))
            if out.selection is not None and out.selection.found:
                after = out.selection.key
            t_ns += 66 * MS
        if before is not None and after is not None:
            turn_scenes += 1
            turned += before != after

    print(json.dumps({
        "scenes": "synthetic",
        "n_scenes": args.scenes,
        "candidates_p50": float(np.median(n_cand)) if n_cand else 0,
        "tick_p50_ms": round(float(np.median(ticks)), 2),
        "tick_p90_ms": round(float(np.percentile(ticks, 90)), 2),
        "tick_paper_p50_ms": round(float(np.median(ticks_paper)), 2),
        "tick_cpu_p50_ms": round(float(np.median(cpu)), 2),
        "tick_cpu_p90_ms": round(float(np.percentile(cpu, 90)), 2),
        "tick_paper_cpu_p50_ms": round(float(np.median(cpu_paper)), 2),
        "tick_warm_p50_ms": round(float(np.median(warm)), 2) if warm else None,
        "tick_warm_cpu_p50_ms": round(float(np.median(warm_cpu)), 2) if warm else None,
        "tick_warm_cpu_p90_ms": round(float(np.percentile(warm_cpu, 90)), 2) if warm else None,
        "warm_candidates_p50": float(np.median(warm_cand)) if warm else 0,
        "load_avg_1min": round(os.getloadavg()[0], 2),
        "feasible_found": round(found_when_oracle / max(oracle_yes, 1), 4),
        "feasible_found_3_ticks": round(found3_when_oracle / max(oracle_yes, 1), 4),
        "scenes_with_feasible": oracle_yes,
        "found_any_share": round(found_any / max(len(ticks), 1), 4),
        "rejected_total": rejected,
        "switches_still": round(switches / max(seconds, 1e-9), 4),
        "standoff_jumps_still": round(jumps / max(seconds, 1e-9), 4),
        "still_seconds": round(seconds, 1),
        "switch_after_rotation": bool(turn_scenes and turned / turn_scenes >= 0.5),
        "switch_after_rotation_share": f"{turned}/{turn_scenes}",
    }))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
