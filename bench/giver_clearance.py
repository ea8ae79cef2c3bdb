"""How close the robot came to the giver in recorded sim evaluations. Prints one JSON object.

HandoverSim counts a hand contact (any touch, any force) and nothing short of it, so a run
without contacts says little about how near the robot came. This script replays each episode
of a `handover eval --record` recording kinematically into a fresh sim `World` of the same
scenario and seed: the arm and the gripper at every third recorded robot/state (40 Hz), the
giver's palm where its script puts it at that time (the script is deterministic given the
seed; its one input, "the robot moves", is read from the recorded joint velocities with the
sim's own threshold), up to the giver's release (after it the giver withdraws, which the
script does not know from the recording). At each sample it measures MuJoCo's distance
between every robot geom and every giver geom (hand, fingers, forearm, sleeve), capped at
`--cap` metres.

    .venv/bin/python bench/giver_clearance.py runs/eval-*/ours/eval.mcap
    .venv/bin/python bench/giver_clearance.py A.mcap B.mcap --cap 0.05 --per-episode

Fields: episodes; min_cm_median / min_cm_p10 (over episodes, of each episode's smallest
distance); under_1cm / under_2cm (episodes whose robot came that near, contacts included);
contacts (episodes flagged hand_contact); grasp_under_1cm (episodes that came within 1 cm
during the planner's grasp state: the open-loop line in, the close, the retreat); and with
`--per-episode`, one entry per episode: scenario, seed, result, min_cm, pair (robot geom /
giver geom), t_s (episode time), task (the planner's task state then).

Only sim recordings replay: a real giver has no script. Nothing here needs the services.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "1")

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from common.recording import read_messages  # noqa: E402

MOVING_RAD_S = 0.05  # services/sim/robot.py SimRobot.moving's threshold: the giver script's trigger


@dataclass
class Episode:
    scenario: str
    seed: int
    t0_ns: int
    states: list = field(default_factory=list)   # (t_s, q, dq, gripper_width)
    status: list = field(default_factory=list)   # (t_s, task state)
    released_s: float | None = None
    result: str = ""


def episodes(path: str) -> Iterator[Episode]:
    """The recording's episodes, in order, with their robot states and task states."""
    cur: Episode | None = None
    for r in read_messages(path, ["sim/episode", "robot/state", "planner/status"]):
        kind = r.key.split("/", 2)[-1]
        msg = r.decode()
        if kind == "sim/episode":
            if msg.event == "start":
                cur = Episode(msg.scenario, msg.seed, msg.header.stamp_ns)
            elif cur is not None and msg.event == "released" and cur.released_s is None:
                cur.released_s = (msg.header.stamp_ns - cur.t0_ns) * 1e-9
            elif cur is not None and msg.event == "end":
                cur.result = "success" if msg.success else ",".join(msg.flags) or "failure"
                yield cur
                cur = None
            continue
        if cur is None:
            continue
        t = (msg.header.stamp_ns - cur.t0_ns) * 1e-9
        if kind == "robot/state":
            cur.states.append((t, np.asarray(msg.q), np.asarray(msg.dq), float(msg.gripper_width)))
        else:
            cur.status.append((t, msg.state))


def closest_approach(ep: Episode, cap: float, every: int = 3) -> dict:
    """Replay one episode into a fresh World; the smallest robot-giver distance overall and in
    the grasp state."""
    from services.sim.scenario import load_scenario
    from services.sim.world import World

    w = World(load_scenario(ep.scenario), ep.seed)
    m, d = w.model, w.data
    robot, giver = np.flatnonzero(w.geom_robot), np.flatnonzero(w.geom_human)
    fromto = np.zeros(6)
    best = {"min": (cap, "", None, None), "grasp": (cap, "", None, None)}
    task, k = None, 0
    for i, (t, q, dq, width) in enumerate(ep.states):
        # the script must see every sample in order: its trigger latches on the first motion
        palm = w.script.palm_pose(t, bool(np.abs(dq).max() > MOVING_RAD_S))
        while k < len(ep.status) and ep.status[k][0] <= t:
            task = ep.status[k][1]
            k += 1
        if ep.released_s is not None and t > ep.released_s:
            break
        if i % every:
            continue
        w.set_palm(palm)
        w.set_arm(q, width)
        mujoco.mj_kinematics(m, d)
        for a in robot:
            for b in giver:
                dist = mujoco.mj_geomDistance(m, d, int(a), int(b), cap, fromto)
                if dist < best["min"][0] or (task == "grasp" and dist < best["grasp"][0]):
                    entry = (float(dist), f"{m.geom(int(a)).name} / {m.geom(int(b)).name}", round(t, 2), task)
                    if dist < best["min"][0]:
                        best["min"] = entry
                    if task == "grasp" and dist < best["grasp"][0]:
                        best["grasp"] = entry
    (dmin, pair, t_min, task_min), dgrasp = best["min"], best["grasp"][0]
    return {"scenario": ep.scenario, "seed": ep.seed, "result": ep.result, "min_cm": round(100 * dmin, 2),
            "pair": pair, "t_s": t_min, "task": task_min, "grasp_min_cm": round(100 * dgrasp, 2)}


def summarize(rows: list[dict]) -> dict:
    mins = np.array([r["min_cm"] for r in rows], float)
    grasp = np.array([r["grasp_min_cm"] for r in rows], float)
    return {
        "episodes": len(rows),
        "min_cm_median": float(np.median(mins)) if len(mins) else None,
        "min_cm_p10": float(np.percentile(mins, 10)) if len(mins) else None,
        "under_1cm": int((mins < 1.0).sum()),
        "under_2cm": int((mins < 2.0).sum()),
        "contacts": int(sum("hand_contact" in r["result"] for r in rows)),
        "grasp_under_1cm": int((grasp < 1.0).sum()),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("recordings", nargs="+", help="eval.mcap files of `handover eval --record`")
    ap.add_argument("--cap", type=float, default=0.05, help="distances are measured up to this (m)")
    ap.add_argument("--per-episode", action="store_true", help="list every episode in the JSON")
    args = ap.parse_args(argv)
    rows = []
    for path in args.recordings:
        if not Path(path).is_file():
            ap.error(f"{path}: no such recording")
        for ep in episodes(path):
            row = closest_approach(ep, args.cap)
            rows.append(row)
            print(f"{row['scenario']:36s} seed {row['seed']:<3d} {row['result']:14s} min {row['min_cm']:5.2f} cm "
                  f"{row['pair']} at {row['t_s']} s ({row['task']})", file=sys.stderr, flush=True)
    out = {"recordings": [str(p) for p in args.recordings], "cap_cm": 100 * args.cap, **summarize(rows)}
    if args.per_episode:
        out["per_episode"] = rows
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
