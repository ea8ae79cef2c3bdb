"""`handover planner ...`: tools around the planner (the daemon itself is `handover-planner`).

    handover planner actions            the task model's actions, in task order, with pre/effects
    handover planner plan --set holding=true --set retreated=true
                                        the symbolic plan from a world state to delivery
    handover planner config             the default planner config as TOML-ready JSON
    handover planner bench [ARGS...]    bench/planner.py (tick time, feasible share, switches)
"""

from __future__ import annotations

import argparse
import json
import runpy
import sys
from pathlib import Path


def _actions() -> int:
    from services.planner.task import ACTIONS

    print("checked every tick from the bottom up; the first whose preconditions hold runs")
    for a in ACTIONS:
        pre = " | ".join(
            "(" + ", ".join(f"{k}={v}" for k, v in clause.items()) + ")" if clause else "(always)"
            for clause in a.pre
        )
        eff = ", ".join(f"{k}={v}" for k, v in a.eff.items()) or "-"
        print(f"{a.name:13s} mode={a.intent.mode:11s} pre {pre}\n{'':13s} eff {eff}")
    return 0


def _plan(settings: list[str]) -> int:
    from services.planner.task import PREDICATES, World, plan

    values = {"robot_fresh": True, "vision_fresh": True}
    for item in settings:
        key, _, val = item.partition("=")
        if key not in PREDICATES:
            print(f"unknown predicate {key!r}; known: {', '.join(PREDICATES)}", file=sys.stderr)
            return 2
        values[key] = val.strip().lower() in ("1", "true", "yes", "on")
    seq = plan(World(**values), {"delivered": True})
    print(" -> ".join(seq) if seq else "no plan reaches delivery from this state")
    return 0 if seq is not None else 1


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="handover planner", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="cmd", required=True)
    sub.add_parser("actions", help="list the task model's actions")
    p = sub.add_parser("plan", help="symbolic plan from a world state to delivery")
    p.add_argument("--set", action="append", default=[], metavar="PREDICATE=BOOL",
                   help="a predicate of the world state (repeatable); robot_fresh and vision_fresh default true")
    sub.add_parser("config", help="print the default planner config")
    b = sub.add_parser("bench", help="run bench/planner.py")
    b.add_argument("args", nargs=argparse.REMAINDER)
    args = parser.parse_args(argv)
    if args.cmd == "actions":
        return _actions()
    if args.cmd == "plan":
        return _plan(args.set)
    if args.cmd == "config":
        from services.planner.config import PlannerConfig

        print(json.dumps(PlannerConfig().model_dump(), indent=2))
        return 0
    script = Path(__file__).resolve().parents[2] / "bench" / "planner.py"
    sys.argv = [str(script), *args.args]
    try:
        runpy.run_path(str(script), run_name="__main__")
    except SystemExit as exc:
        return int(exc.code or 0)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
