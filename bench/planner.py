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
  still (tremor only), on the recorded grasp sets (sim) or the pipeline's each frame (synthetic)
  (target < 0.2); standoff_jumps_still: the same counting only changes that move the standoff
  by more than 3 cm or 15 degrees (a switch to a near-identical grasp, e.g. when the grasping
  service drops the chosen id from its published best 100, moves the robot by millimetres);
  standoff_step_still_p50/p90_cm: how far the standoff of an unchanged choice moves per tick;
- switch_after_rotation: the share of scenes where turning object and hand by 90 degrees about
  the axis toward the robot makes the planner choose another grasp (reported with the count).

Scenes come from the sim by default ("scenes": "sim" in the output): bench/data/sim_scenes.npz,
made by ``--extract-scenes`` (bench/planner_scenes.py extracts and loads them) from recordings of sim episodes (`handover eval ... --record`,
`handover demo`) in which the real perception and grasping services ran. Each scene is one
recorded grasp set with the clouds it was computed from and the robot's q at the set's stamp,
while the sim said the hand was presented (and the gripper was still open); still sequences are
runs of consecutive such frames of one episode while the giver holds still. How each figure uses
them:
- tick time / feasible_found: each scene ticked once from a reset planner at the set's recorded
  stamp, with the recorded q; a set with fewer than 100 grasps (the recorded sets hold 10-100)
  is filled to 100 as below (`fill_grasps`); the oracle gets the same filled set;
- switches_still: each still sequence replayed through one Planner (config defaults) at 15 Hz
  with the recorded stamps, each tick on the latest set and latest clouds captured by then, as
  the service takes them; counted after the first 0.5 s (the planner's smoothing settling);
  still_ticks_without_selection says why a tick chose nothing (grasping: the task model started
  a grasp because the recorded arm had reached the chosen standoff);
- switch_after_rotation: the still sequence's first 2 s replayed again with hand, object and
  grasps turned rigidly 90 degrees about base x through the palm, the arm at its last q.

``--synthetic`` builds the old scenes instead: a box or cylinder object (4-20 cm) in the handover
zone 0.5-0.7 m in front of the robot at 0.3-0.5 m height, tilted 0, 45 or 90 degrees, held by a
point-cloud hand (palm and four fingers) from below, from the side or at one end, on the human's
side; surface points with 2 mm noise; the robot at home. Grasps come from the project's grasping
pipeline at its service defaults (services/grasping: analytic sampler + Metropolis-Hastings
refinement, best 100 published), as the planner would receive them; for the tick-time scenes a
set with fewer than 100 is filled to 100 with perturbed copies (+-2 cm, +-10 degrees about z)
so that every timed tick has 200 candidates after flips.

    nice -n 10 .venv/bin/python bench/planner.py                      # the shipped sim scenes
    nice -n 10 .venv/bin/python bench/planner.py --synthetic --scenes 40
    .venv/bin/python bench/planner.py --extract-scenes runs/eval-*/ours/eval.mcap -o bench/data/sim_scenes.npz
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
from services.planner.checks import CheckParams, RobotChecker  # noqa: E402
from services.planner.select import grasp_cost, make_candidates, pose_error  # noqa: E402
from bench.planner_scenes import SIM_SCENES, SimScenes, extract_scenes  # noqa: E402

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
        # the giver stands at +x: the palm frame's x (wrist to palm) points at the robot
        palm_T = make_transform(self.turn @ rot_axis("z", np.pi), hand.mean(axis=0))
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
        gs = m.GraspSet(
            header=m.Header(stamp_ns=stamp_ns), poses=np.ascontiguousarray(poses), scores=scores,
            ids=ids.astype(np.int64), widths=widths.astype(np.float32),
        )
        return fill_grasps(gs, self.n) if top_up else gs


def fill_grasps(gs: m.GraspSet, n: int = 100) -> m.GraspSet:
    """A set with fewer than n grasps filled to n with perturbed copies of its own grasps, like the
    refinement's own perturbations (+-2 cm, +-10 degrees about z; 0.9 of the score; new ids), so
    that every timed tick has 2n candidates after flips. Seeded by the set's stamp."""
    poses, scores = np.asarray(gs.poses, np.float64), np.asarray(gs.scores, np.float32)
    ids, widths = np.asarray(gs.ids, np.int64), np.asarray(gs.widths, np.float32)
    k = len(poses)
    if not 0 < k < n:
        return gs
    rng = np.random.default_rng(int(gs.header.stamp_ns) % (1 << 32))
    pick = rng.integers(0, k, n - k)
    extra = poses[pick].copy()
    extra[:, :3, 3] += rng.uniform(-0.02, 0.02, (len(pick), 3))
    for e, a in zip(extra, rng.uniform(-0.17, 0.17, len(pick))):
        e[:3, :3] = e[:3, :3] @ rot_axis("z", a)
    return gs.model_copy(update={
        "poses": np.ascontiguousarray(np.concatenate([poses, extra])),
        "scores": np.concatenate([scores, 0.9 * scores[pick]]).astype(np.float32),
        "ids": np.concatenate([ids, 1_000_000 + np.arange(len(pick))]).astype(np.int64),
        "widths": np.concatenate([widths, widths[pick]]).astype(np.float32),
    })


def robot_state(q: np.ndarray, stamp_ns: int, kin) -> m.RobotState:
    return m.RobotState(header=m.Header(stamp_ns=stamp_ns), q=np.asarray(q, np.float64), dq=np.zeros(7),
                        gripper_width=0.08, grasped=False, ee_pose=matrix_to_pose(kin.fk(q, "tcp")))


# --- measurements ------------------------------------------------------------------------------


def oracle_feasible(planner: Planner, grasps: m.GraspSet, clouds: m.HandObjectClouds, q: np.ndarray,
                    rng, rejected: dict[str, int] | None = None) -> bool:
    """Is any candidate feasible? Every candidate, IK from 4 seeds (100 iterations each), RRT
    allowed for each, no tick time budget (the planner's 40 ms budget used to end the oracle's
    own search too, so scenes it had not finished counted as infeasible). ``rejected``, when
    given, gets the first search's rejections by reason added to it."""
    cfg = planner.config
    p = CheckParams(**{**cfg.checks.model_dump(), "max_checked": 10_000, "max_rrt_per_tick": 10_000,
                       "rrt_time_s": 0.2, "tick_budget_s": 1e9, "ik_iters": 100})
    chk = RobotChecker(p, kin=planner.kin, spheres=planner.checker.spheres)
    from services.planner.obstacles import check_points

    chk.update(q, check_points(clouds, cfg))  # the hand and the forearm, as the planner sees them
    w = planner.weights
    cands = make_candidates(np.asarray(grasps.poses), np.asarray(grasps.scores), np.asarray(grasps.ids), w)
    order = np.argsort(grasp_cost(cands.standoff, cands.score, None, planner.home_hand, w))
    for attempt in range(4):
        if attempt:
            chk._seeds = {cands.key(i): planner.kin.limits.clip(q + rng.normal(0, 0.6, 7)) for i in range(len(cands))}
        report = chk.check(cands, order)
        if report.feasible is not None:
            return True
        if attempt == 0 and rejected is not None:
            for reason, n in report.rejected.items():
                rejected[reason] = rejected.get(reason, 0) + int(n)
    return False


def synthetic_tick_scenes(n: int, seed: int, q_home: np.ndarray):
    """(label, stamp, grasps filled to 100, clouds, q) per synthetic scene, after 4 settling frames."""
    for s in range(n):
        scene = Scene(np.random.default_rng(seed * 1000 + s))
        src = GraspSource(seed=s)
        t_ns = 10**12
        # a few frames so the refined set has settled, as in the running system
        for k in range(4):
            cl = scene.clouds(k / FPS, t_ns)
            gs = src.grasps(cl, t_ns, top_up=True)
            t_ns += 66 * MS
        if not len(gs.poses):
            continue
        cl = cl.model_copy(update={"header": m.Header(stamp_ns=t_ns)})
        gs = gs.model_copy(update={"header": m.Header(stamp_ns=t_ns)})
        yield f"synthetic {s} {scene.kind} {scene.grip}", t_ns, gs, cl, q_home


def sim_tick_scenes(sim: SimScenes, n: int):
    """(label, stamp, grasps filled to 100, clouds, recorded q) per shipped sim scene, as recorded:
    the tick at the set's stamp, its clouds at theirs."""
    for f in sim.scenes[:n]:
        gs, cl = sim.frame(f)
        yield f"{sim.episode(f)} t={sim.stamp(f) * 1e-9:.2f}", sim.stamp(f), fill_grasps(gs, 100), cl, sim.q(f)


def synthetic_still_runs(n: int, seed: int, still_s: float, q_home: np.ndarray):
    """Per scene, a generator of ("still"|"turn", stamp, grasps, clouds, q): still_s of a still
    hand, then 2 s after object and hand turned 90 degrees; grasps from the pipeline each frame."""
    def run(s):
        scene = Scene(np.random.default_rng(10_000 + seed * 1000 + s))
        src = GraspSource(seed=100 + s)
        t_ns, n_ticks = 10**12, int(still_s * FPS)
        for k in range(n_ticks):
            cl = scene.clouds(k / FPS, t_ns)
            yield "still", t_ns, src.grasps(cl, t_ns), cl, q_home
            t_ns += 66 * MS
        scene.rotate(np.pi / 2)
        for k in range(2 * FPS):
            cl = scene.clouds((n_ticks + k) / FPS, t_ns)
            yield "turn", t_ns, src.grasps(cl, t_ns), cl, q_home
            t_ns += 66 * MS
    for s in range(n):
        yield f"synthetic {s}", run(s)


def sim_still_runs(sim: SimScenes, n: int | None, turn_s: float = 2.0):
    """Per recorded still sequence, a generator of ("still"|"turn", stamp, grasps, clouds, q): the
    planner ticks at 15 Hz from the sequence's first set to its last, as the service does on the
    latest of each input: the latest grasp set that had arrived (its recorded stamp <= now), the
    latest clouds captured by then (capture stamp <= now; their publish time is not recorded, so
    this is early by perception's latency), and the robot's recorded q. Then, turned: the
    sequence's first ``turn_s`` replayed with hand, object and grasps turned 90 degrees about base
    x (toward the robot) through the last palm position, stamps continuing, the robot at its last
    recorded q."""
    dt = int(round(1e9 / FPS))

    cloud_t = sim.d["frame_cloud_stamp_ns"]

    def replay(a, b, turn=None, shift_ns=0, until_ns=None, q_fixed=None):
        j, i, now = a, a, sim.stamp(a)
        end = sim.stamp(b - 1) if until_ns is None else min(sim.stamp(b - 1), until_ns)
        cache: dict[int, tuple] = {}
        while now <= end:
            while j + 1 < b and sim.stamp(j + 1) <= now:
                j += 1  # the latest grasp set that had arrived
            while i + 1 < b and cloud_t[i + 1] <= now:
                i += 1  # the latest clouds (captured by now; the planner takes clouds and grasps apart)
            for f in (i, j):
                if f not in cache:
                    gs, cl = sim.frame(f, turn)
                    if shift_ns:
                        gs = gs.model_copy(update={"header": m.Header(stamp_ns=gs.header.stamp_ns + shift_ns,
                                                                      source_stamp_ns=cl.header.stamp_ns + shift_ns)})
                        cl = cl.model_copy(update={"header": m.Header(stamp_ns=cl.header.stamp_ns + shift_ns)})
                    cache[f] = gs, cl
            for f in [f for f in cache if f < min(i, j)]:
                del cache[f]
            yield now + shift_ns, cache[j][0], cache[i][1], sim.q(j) if q_fixed is None else q_fixed
            now += dt

    def run(a, b):
        last = None
        for t, gs, cl, q in replay(a, b):
            last = t
            yield "still", t, gs, cl, q
        c = sim.d["frame_palm"][b - 1, :3].astype(np.float64)
        R = rot_axis("x", np.pi / 2)
        turn = make_transform(R, c - R @ c)
        shift = last + dt - sim.stamp(a)
        for t, gs, cl, q in replay(a, b, turn, shift, sim.stamp(a) + int(turn_s * 1e9), sim.q(b - 1)):
            yield "turn", t, gs, cl, q

    for a, b in sim.sequences[:n]:
        yield f"{sim.episode(a)} t={sim.stamp(a) * 1e-9:.2f}-{sim.stamp(b - 1) * 1e-9:.2f}", run(a, b)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", type=int, default=None,
                    help="scenes for tick time and feasible_found (default: all shipped sim scenes; 30 synthetic)")
    ap.add_argument("--still-scenes", type=int, default=None,
                    help="still runs for switches_still / rotation (default: all recorded sequences; 4 synthetic)")
    ap.add_argument("--still-s", type=float, default=6.0, help="seconds of still hand per synthetic scene")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--synthetic", action="store_true", help="the synthetic scene generator instead of the sim scenes")
    ap.add_argument("--sim-scenes", type=Path, default=SIM_SCENES, help="the sim scenes npz (default: %(default)s)")
    ap.add_argument("--extract-scenes", type=Path, nargs="+", metavar="REC.mcap",
                    help="write sim scenes from these recordings to -o, and exit")
    ap.add_argument("-o", "--output", type=Path, default=SIM_SCENES, help="npz written by --extract-scenes")
    ap.add_argument("--n-extract", type=int, default=40, help="scenes --extract-scenes picks")
    ap.add_argument("--seq-s", type=float, default=4.0, help="longest still sequence --extract-scenes keeps")
    ap.add_argument("-v", "--verbose", action="store_true", help="one line per scene and run on stderr")
    args = ap.parse_args(argv)
    if args.extract_scenes:
        print(json.dumps(extract_scenes(args.extract_scenes, args.output, n_scenes=args.n_extract, seq_s=args.seq_s),
                         indent=1))
        return 0
    rng = np.random.default_rng(args.seed)

    cfg = PlannerConfig()
    planner = Planner(cfg)
    paper = Planner(PlannerConfig(checks={"ik_mode": "paper"}), checker=None)
    kin = planner.kin
    q_home = planner.q_home
    say = (lambda *a: print(*a, file=sys.stderr, flush=True)) if args.verbose else (lambda *a: None)
    if args.synthetic:
        sim = None
        tick_scenes = synthetic_tick_scenes(30 if args.scenes is None else args.scenes, args.seed, q_home)
        still_runs = synthetic_still_runs(4 if args.still_scenes is None else args.still_scenes, args.seed,
                                          args.still_s, q_home)
        warm_up = FPS  # the synthetic pipeline's refined set settles in the first second
    else:
        sim = SimScenes(args.sim_scenes)
        tick_scenes = sim_tick_scenes(sim, len(sim.scenes) if args.scenes is None else args.scenes)
        still_runs = sim_still_runs(sim, args.still_scenes)
        warm_up = FPS // 2  # the recorded set had settled; the planner's own smoothing takes ~0.5 s

    ticks, ticks_paper, n_cand = [], [], []
    cpu, cpu_paper = [], []
    oracle_yes = found_when_oracle = found3_when_oracle = found_any = 0
    rejected: dict[str, int] = {}
    for label, t_ns, gs, cl, q in tick_scenes:
        st = robot_state(q, t_ns, kin)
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
                why_not = {} if sel is None else dict(sel.rejected)
                for k_, v in why_not.items():
                    rejected[k_] = rejected.get(k_, 0) + v
        # the running planner ticks at 15 Hz on a settling grasp set: also within 3 ticks (0.2 s)
        got3 = got
        for k in range(1, 3):
            if got3:
                break
            dk = k * 66 * MS
            out = planner.tick(t_ns + dk, gs.model_copy(update={"header": m.Header(stamp_ns=gs.header.stamp_ns + dk)}),
                               cl.model_copy(update={"header": m.Header(stamp_ns=cl.header.stamp_ns + dk)}),
                               robot_state(q, t_ns + dk, kin))
            got3 = out.selection is not None and out.selection.found
        orc = got3 or oracle_feasible(planner, gs, cl, q, rng)
        if orc:
            oracle_yes += 1
            found_when_oracle += got
            found3_when_oracle += got3
        say(f"scene {label}: {len(gs.poses)} grasps, tick {ticks[-1]:.1f} ms ({cpu[-1]:.1f} cpu), found {got}, "
            f"in 3 ticks {got3}, oracle {orc}, rejected {why_not}")

    # switches while still, and after a 90 degree turn
    switches, jumps, seconds, turned, turn_scenes, n_runs = 0, 0, 0.0, 0, 0, 0
    no_sel: dict[str, int] = {}
    steps: list[float] = []
    warm, warm_cpu, warm_cand = [], [], []
    for label, run in still_runs:
        n_runs += 1
        planner.reset()
        keys, poses, after = [], [], None
        for phase, t_ns, gs, cl, q in run:
            t0, c0 = time.perf_counter(), time.thread_time()
            out = planner.tick(t_ns, gs, cl, robot_state(q, t_ns, kin))
            sel = out.selection
            found = sel is not None and sel.found
            if phase == "turn":
                if found:
                    after = sel.key
                continue
            warm.append((time.perf_counter() - t0) * 1e3)
            warm_cpu.append((time.thread_time() - c0) * 1e3)
            warm_cand.append(sel.n_candidates if sel is not None else 0)
            keys.append(sel.key if found else None)
            poses.append(sel.standoff if found else None)
            if sel is None and len(keys) > warm_up:  # why no selection ran this tick
                why = ("grasping" if planner.task.mem.grasp_active else
                       "stale_" + "_".join(k_ for k_, v in out.fresh.items() if not v) if not all(out.fresh.values())
                       else "no_hand")
                no_sel[why] = no_sel.get(why, 0) + 1
        # count after the warm-up
        settled = [(k_, p_) for k_, p_ in zip(keys[warm_up:], poses[warm_up:]) if k_ is not None]
        n_sw = n_j = 0
        for (a, pa), (b, pb) in zip(settled, settled[1:]):
            n_sw += a != b
            dp, dr = pose_error(pa, pb)
            if a != b:
                n_j += dp > 0.03 or dr > np.radians(15)
            else:
                steps.append(dp)  # the same choice's standoff moving with the perceived palm
        switches, jumps = switches + n_sw, jumps + n_j
        seconds += len(keys[warm_up:]) / FPS
        before = settled[-1][0] if settled else None
        if before is not None and after is not None:
            turn_scenes += 1
            turned += before != after
        say(f"still {label}: {len(keys[warm_up:]) / FPS:.1f} s counted, {len(settled)} ticks with a choice, "
            f"{n_sw} switches, {n_j} jumps; turn: before {before}, after {after}")

    print(json.dumps({
        "scenes": "synthetic" if sim is None else "sim",
        "scene_source": ("synthetic boxes and cylinders in a point-cloud hand" if sim is None else
                         f"{args.sim_scenes.name}: {len(sim.scenes)} scenes, {len(sim.sequences)} still sequences from "
                         f"{', '.join(sim.meta['sources'])} (objects: {', '.join(sim.objects())})"),
        "n_scenes": len(ticks),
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
        "standoff_step_still_p50_cm": round(float(np.median(steps)) * 100, 2) if steps else None,
        "standoff_step_still_p90_cm": round(float(np.percentile(steps, 90)) * 100, 2) if steps else None,
        "still_seconds": round(seconds, 1),
        "still_runs": n_runs,
        "still_ticks_without_selection": no_sel,
        "switch_after_rotation": bool(turn_scenes and turned / turn_scenes >= 0.5),
        "switch_after_rotation_share": f"{turned}/{turn_scenes}",
        "switch_after_rotation_scenes": ("synthetic: object and hand turned, grasps from the pipeline" if sim is None
                                         else "sim still sequences replayed turned 90 deg about base x through the "
                                              "palm (clouds and recorded grasps turned rigidly)"),
    }))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
