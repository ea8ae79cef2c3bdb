"""IK benchmark: our batched damped least squares against Trac-IK on the same reachable poses.

    .venv/bin/python bench/ik.py [--poses 10000] [--batch 200] [--noise 0.25]

Targets are poses of frame "hand" at configurations drawn uniformly in the Panda's joint limits;
both solvers start from the same nearby seed (the true configuration plus uniform noise of
+-noise rad per joint, clipped to the limits: the planner's situation, solving from where the
arm is). Ours solves batches of `batch` targets at once; Trac-IK (PyPI pytracik) one target at a
time with its 5 ms timeout and eps 1e-5, on a URDF written at run time from the same joint
placements that pinocchio read from panda.xml (generated in memory; --urdf writes it out). A solution counts as solved when its hand pose is
within 1e-4 m and 1e-3 rad of the target, checked with our forward kinematics for both.
Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from common.robot.ik import pose_error, solve_ik
from common.robot.kinematics import PandaKinematics

POS_TOL, ROT_TOL = 1e-4, 1e-3


def _origin(T: np.ndarray) -> str:
    xyz = " ".join(f"{v:.17g}" for v in T[:3, 3])
    rpy = " ".join(f"{v:.17g}" for v in Rotation.from_matrix(T[:3, :3]).as_euler("xyz"))
    return f'<origin xyz="{xyz}" rpy="{rpy}"/>'


def panda_urdf(kin: PandaKinematics) -> str:
    """A kinematic-only URDF of base -> hand, from the model pinocchio built out of panda.xml.

    No <safety_controller> tags: with them KDL's parser (in Trac-IK) reads every limit as 0.
    """
    links = ["link0"] + [f"link{i}" for i in range(1, 8)] + ["hand"]
    parts = ['<?xml version="1.0"?>', '<robot name="panda">']
    parts += [f'  <link name="{name}"/>' for name in links]
    for i in range(1, 8):
        placement = kin.model.jointPlacements[i].homogeneous
        lo, hi = kin.limits.q_min[i - 1], kin.limits.q_max[i - 1]
        parts.append(
            f'  <joint name="joint{i}" type="revolute"><parent link="link{i - 1}"/><child link="link{i}"/>'
            f'{_origin(placement)}<axis xyz="0 0 1"/>'
            f'<limit lower="{lo}" upper="{hi}" effort="{kin.limits.tau_max[i - 1]}" '
            f'velocity="{kin.limits.v_max[i - 1]}"/></joint>')
    frame = kin.model.frames[kin.model.getFrameId("hand")]
    parts.append(f'  <joint name="hand_joint" type="fixed"><parent link="link7"/><child link="hand"/>'
                 f'{_origin(frame.placement.homogeneous)}</joint>')
    parts.append("</robot>")
    return "\n".join(parts)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--poses", type=int, default=10_000)
    parser.add_argument("--batch", type=int, default=200)
    parser.add_argument("--noise", type=float, default=0.25, help="seed noise, rad per joint")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--urdf", help="also write the generated URDF to this path")
    args = parser.parse_args()

    kin = PandaKinematics()
    rng = np.random.default_rng(args.seed)
    q_true = kin.random_configurations(args.poses, rng)
    targets = kin.fk_batch(q_true, "hand")
    seeds = kin.limits.clip(q_true + rng.uniform(-args.noise, args.noise, q_true.shape))

    # Ours, in batches.
    solve_ik(kin, targets[: args.batch], seeds[: args.batch], rng=rng)  # warm-up
    ours_q = np.empty_like(q_true)
    load = os.getloadavg()[0]
    start, start_cpu = time.perf_counter(), time.process_time()
    for i in range(0, args.poses, args.batch):
        sl = slice(i, i + args.batch)
        ours_q[sl] = solve_ik(kin, targets[sl], seeds[sl], pos_tol=POS_TOL, rot_tol=ROT_TOL, rng=rng).q
    ours_time, ours_cpu = time.perf_counter() - start, time.process_time() - start_cpu
    pos, rot = pose_error(kin, ours_q, targets)
    ours_ok = (pos < POS_TOL) & (rot < ROT_TOL)

    # Trac-IK, one pose at a time.
    import pytracik

    # pytracik's TRAC_IK takes the URDF text itself; the file is kept only for a look with --urdf.
    urdf = panda_urdf(kin)
    if args.urdf:
        Path(args.urdf).write_text(urdf)
    solver = pytracik.TRAC_IK("link0", "hand", urdf, 0.005, 1e-5, pytracik.SolveType.Speed)
    quats = Rotation.from_matrix(targets[:, :3, :3]).as_quat()  # x, y, z, w
    tracik_q = np.full_like(q_true, np.nan)
    start, start_cpu = time.perf_counter(), time.process_time()
    for k in range(args.poses):
        x, y, z = targets[k, :3, 3]
        qx, qy, qz, qw = quats[k]
        # pytracik returns [Trac-IK's return code (< 0: no solution), q1 .. q7].
        sol = pytracik.ik(solver, seeds[k], x, y, z, qx, qy, qz, qw)
        if sol[0] >= 0:
            tracik_q[k] = sol[1:8]
    tracik_time, tracik_cpu = time.perf_counter() - start, time.process_time() - start_cpu
    found = np.all(np.isfinite(tracik_q), axis=1)
    tracik_ok = np.zeros(args.poses, dtype=bool)
    if found.any():
        p2, r2 = pose_error(kin, tracik_q[found], targets[found])
        tracik_ok[found] = (p2 < POS_TOL) & (r2 < ROT_TOL)

    print(json.dumps({
        "poses": args.poses,
        "batch": args.batch,
        "seed_noise_rad": args.noise,
        "pos_tol_m": POS_TOL,
        "rot_tol_rad": ROT_TOL,
        "ours_solve_rate": round(float(ours_ok.mean()), 5),
        "ours_per_s": round(args.poses / ours_time, 1),
        "ours_median_distance_to_seed_rad": round(float(np.median(np.abs(ours_q - seeds).max(axis=1))), 4),
        "tracik_solve_rate": round(float(tracik_ok.mean()), 5),
        "tracik_per_s": round(args.poses / tracik_time, 1),
        "tracik_mean_ms": round(1e3 * tracik_time / args.poses, 4),
        # CPU time of this process, and the machine's load when it started: on a shared
        # machine wall-clock rates drop with the load, CPU-time rates much less.
        "ours_per_cpu_s": round(args.poses / ours_cpu, 1),
        "tracik_per_cpu_s": round(args.poses / tracik_cpu, 1),
        "load_avg_1min": round(load, 2),
    }))


if __name__ == "__main__":
    main()
