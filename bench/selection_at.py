"""Why the planner chose what it chose: each grasp of a recorded set, with its verdict.

A diagnostic, not a benchmark (no target). From a `handover eval --record` (or any) recording,
take the latest grasping/grasps, perception/clouds and robot/state at time T of one episode,
and run the planner's own checks (services/planner/checks.py, the default PlannerConfig, no
tick time budget) on every candidate (each grasp and its flip about z), one at a time. Prints
one JSON object: the set's size and, best score first, per candidate: id, flipped, score, cost
(the selection's cost with the arm's current hand pose standing in for the previous standoff,
which it follows during an approach) and the verdict ("feasible: straight|rrt|via" or the
check that rejected it: no_ik, standoff_clearance, line_blocked, ...).

    .venv/bin/python bench/selection_at.py runs/eval-*/ours/eval.mcap systematic_cereal_box_90 3.66

T is in seconds from the episode's start (the sim's `start` event); the planner's task states
and their times come from `handover inspect` or planner/status. Seen with it (24 Dec): a
cereal box dropped from a grasp scored 0.05 while the set held one at 0.40 (`line_blocked`)
and five at 0.10-0.14 (`standoff_clearance`): the better grasps were not feasible, the cost
terms did not pass them over.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from common.recording import read_messages  # noqa: E402
from services.planner.checks import CheckParams, RobotChecker  # noqa: E402
from services.planner.config import PlannerConfig  # noqa: E402
from services.planner.obstacles import check_points  # noqa: E402
from services.planner.planner import Planner  # noqa: E402
from services.planner.select import grasp_cost, make_candidates  # noqa: E402


def inputs_at(path: str, scenario: str, t_s: float):
    """(grasps, clouds, robot state) last received before t_s into the episode of `scenario`."""
    latest: dict[str, object] = {}
    current = False
    t0 = 0
    for r in read_messages(path, ["sim/episode", "grasping/grasps", "perception/clouds", "robot/state"]):
        msg = r.decode()
        key = r.key.split("/", 2)[-1]
        if key == "sim/episode":
            if msg.event == "start":
                current, t0 = msg.scenario == scenario, msg.header.stamp_ns
            continue
        if not current:
            continue
        if (msg.header.stamp_ns - t0) * 1e-9 > t_s:
            break
        latest[key] = msg
    missing = [k for k in ("grasping/grasps", "perception/clouds", "robot/state") if k not in latest]
    if missing:
        raise SystemExit(f"{path}: no {', '.join(missing)} before {t_s} s into {scenario}")
    return latest["grasping/grasps"], latest["perception/clouds"], latest["robot/state"]


def verdicts(grasps, clouds, state, config: PlannerConfig | None = None) -> list[dict]:
    """Per candidate, best score first: id, flipped, score, cost and the checks' verdict."""
    planner = Planner(config or PlannerConfig())
    cfg, w = planner.config, planner.weights
    q = np.asarray(state.q, dtype=np.float64)
    checker = RobotChecker(CheckParams(**{**cfg.checks.model_dump(), "tick_budget_s": 1e9}),
                           kin=planner.kin, spheres=planner.checker.spheres)
    checker.update(q, check_points(clouds, cfg))
    cands = make_candidates(np.asarray(grasps.poses), np.asarray(grasps.scores), np.asarray(grasps.ids), w)
    cost = grasp_cost(cands.standoff, cands.score, planner.kin.fk(q, "hand"), planner.home_hand, w)
    out = []
    for i in np.argsort(-cands.score, kind="stable"):
        report = checker.check(cands, np.array([i]))
        verdict = (f"feasible: {report.feasible.path_kind}" if report.feasible is not None
                   else ", ".join(sorted(report.rejected)) or "not checked")
        out.append({"id": int(cands.ids[i]), "flipped": bool(cands.flipped[i]), "score": round(float(cands.score[i]), 4),
                    "cost": round(float(cost[i]), 4), "verdict": verdict})
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("recording", help="an MCAP recording with grasping/grasps, perception/clouds and robot/state")
    ap.add_argument("scenario", help="the episode's scenario name (as the sim's episode events give it)")
    ap.add_argument("t", type=float, help="seconds from the episode's start")
    args = ap.parse_args(argv)
    grasps, clouds, state = inputs_at(args.recording, args.scenario, args.t)
    rows = verdicts(grasps, clouds, state)
    print(json.dumps({"recording": args.recording, "scenario": args.scenario, "t_s": args.t,
                      "grasps": int(len(grasps.scores)), "candidates": rows}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
