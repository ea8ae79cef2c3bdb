"""`handover eval`: run scenarios N times with different seeds and print the paper's tables.

Suites (scenario files in services/sim/scenarios/):
- systematic: the paper's Table I: banana, mayo bottle and cereal box at each hand orientation,
  plus the two reactivity rows (rotated once the robot moves);
- household: Household-A (the user-study table: approach time, attempts, success) and B;
- reactivity: only the rotation rows; all: everything above.

Beside the paper's columns it reports HandoverSim's failure flags (hand contact, drop, timeout),
success within HandoverSim's 13 s, the sim's real-time factor, and the end-to-end latency from
RGBD capture to the first motion command that used the frame (sim and wall time).
`--compare paper` runs the `paper` profile on the same seeds and prints both side by side.
The services run once for the whole evaluation; the sim is started per episode.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from common.keys import TOPICS
from services.sim.scenario import list_scenarios, load_scenario

HANDOVERSIM_LIMIT_S = 13.0

# The `paper` profile: the method as published, the baseline every claim is measured against.
# Perception and grasping take the newest input each loop, so their loop rate is their output
# rate: 9 FPS segmentation and 5 Hz grasps as in the paper. The planner runs at 10 Hz with IK one
# candidate at a time under a time limit (Trac-IK's way). The refinement drops a grasp that
# touches the hand at once, as the paper does, whatever ours is set to (`hand_frames_to_drop`
# can hold it back); it keeps our tempered acceptance and low-score dropping. The planner takes
# any feasible grasp from the start (no early score floor, `selection.min_score`). Not reproduced: segmentation of the full frame
# (ours always segments the crop's region of interest).
PAPER_PROFILE: dict[str, list[str]] = {
    "perception": ["--set", "rate_hz=9"],
    "grasping": ["--set", "rate_hz=5", "--set", "hand_frames_to_drop=1"],
    "planner": ["--set", "rate_hz=10", "--set", "checks.ik_mode=paper", "--set", "selection.min_score=0"],
}


def suite_scenarios(suite: str) -> list[str]:
    names = list_scenarios()
    groups = {name: load_scenario(name) for name in names}
    if suite == "systematic":
        return [n for n, s in groups.items() if s.group == "systematic"]
    if suite == "reactivity":
        return [n for n, s in groups.items() if s.group == "systematic" and s.rotate_deg]
    if suite == "household":
        return [n for n, s in groups.items() if s.group in ("household_a", "household_b")]
    if suite == "all":
        return [n for n, s in groups.items() if s.group in ("systematic", "household_a", "household_b")]
    raise SystemExit(f"unknown suite {suite!r}")


def summarise(episodes: list[dict], rtf: float, latency_sim: list[float], latency_wall: list[float]) -> dict:
    n = len(episodes)
    ok = [e for e in episodes if e["success"]]
    times = [e["time_s"] for e in ok if e["time_s"] is not None]

    def rate(flag: str) -> float:
        return sum(flag in e["flags"] for e in episodes) / n if n else 0.0

    return {
        "episodes_n": n,
        "success_rate": len(ok) / n if n else 0.0,
        "success_rate_13s": sum(t <= HANDOVERSIM_LIMIT_S for t in times) / n if n else 0.0,
        "hand_contact_rate": rate("hand_contact"),
        "drop_rate": rate("drop"),
        "timeout_rate": rate("timeout"),
        "median_time_s": float(np.median(times)) if times else None,
        "mean_time_s": float(np.mean(times)) if times else None,
        "mean_attempts": float(np.mean([e["attempts"] for e in episodes])) if episodes else None,
        "latency_p50_ms": float(np.median(latency_sim)) if latency_sim else None,
        "latency_wall_p50_ms": float(np.median(latency_wall)) if latency_wall else None,
        "rtf": rtf,
        "episodes": episodes,
    }


def _row_key(e: dict) -> tuple[str, str]:
    sc = load_scenario(e["scenario"]) if e["scenario"] in list_scenarios() else None
    if sc is None:
        return e["object"], "?"
    if sc.rotate_deg:
        return sc.object or "", f"0->{sc.rotate_deg:.0f}"
    return sc.object or "", f"{sc.hand_angle_deg:.0f}"


def table(episodes: list[dict], title: str, by_orientation: bool) -> str:
    rows: dict[tuple, list[dict]] = defaultdict(list)
    for e in episodes:
        key = _row_key(e) if by_orientation else (e["object"], "")
        rows[key].append(e)
    lines = [title, f"{'object':<18} {'hand':<7} {'success':>8} {'time s':>8} {'attempts':>9} {'contact':>8} {'drop':>6} {'timeout':>8}"]
    for (obj, orient), es in sorted(rows.items()):
        ok = [e for e in es if e["success"]]
        t = np.mean([e["time_s"] for e in ok]) if ok else float("nan")
        lines.append(f"{obj:<18} {orient:<7} {len(ok):>3}/{len(es):<4} {t:>8.2f} "
                     f"{np.mean([e['attempts'] for e in es]):>9.2f} "
                     f"{sum('hand_contact' in e['flags'] for e in es):>8} {sum('drop' in e['flags'] for e in es):>6} "
                     f"{sum('timeout' in e['flags'] for e in es):>8}")
    return "\n".join(lines)


def _num(x) -> str:
    return "-" if x is None else f"{x:.3g}"


def print_report(summary: dict, label: str) -> None:
    eps = summary["episodes"]
    groups: dict[str, list[dict]] = defaultdict(list)
    for e in eps:
        sc = load_scenario(e["scenario"]) if e["scenario"] in list_scenarios() else None
        groups[sc.group if sc else "user"].append(e)
    if groups.get("systematic"):
        print(table(groups["systematic"], f"\n[{label}] Table I: systematic evaluation (hand orientation in degrees)", True))
    if groups.get("household_a"):
        print(table(groups["household_a"], f"\n[{label}] User-study objects (Household-A)", False))
    if groups.get("household_b"):
        print(table(groups["household_b"], f"\n[{label}] Household-B", False))
    s = summary

    def f(v, fmt="{:.3f}"):
        return "-" if v is None else fmt.format(v)

    print(f"\n[{label}] {s['episodes_n']} episodes: success {f(s['success_rate'])}, within 13 s {f(s['success_rate_13s'])}, "
          f"hand contact {f(s['hand_contact_rate'])}, drop {f(s['drop_rate'])}, timeout {f(s['timeout_rate'])}, "
          f"median time {f(s['median_time_s'], '{:.2f}')} s, latency p50 {f(s['latency_p50_ms'], '{:.0f}')} ms sim / "
          f"{f(s['latency_wall_p50_ms'], '{:.0f}')} ms wall, rtf {f(s['rtf'], '{:.2f}')}")


def run_suite(scenarios: list[str], trials: int, profile: dict[str, list[str]], label: str, timeout: float,
              run_dir: Path, zenoh_config: str | None, cell: str, first_seed: int, record: bool = False) -> dict:
    from common.bus import Bus
    from common.launch import Stack

    episodes: list[dict] = []
    rtfs: list[float] = []
    with Bus.open(zenoh_config, cell) as bus:
        mcap = run_dir / label / "eval.mcap" if record else None
        if mcap is not None:
            print(f"[{label}] recording every episode to {mcap}", file=sys.stderr)
        # everything but the camera images (8 MB/s of the sim's 2 cores): enough to replay the
        # robot's commands into a fresh world and to read every decision (resim, diagnosis)
        keys = [k for k in TOPICS if k != "camera/rgbd"] + ["metrics/**"]
        stack = Stack(bus, run_dir / label, zenoh_config, extra=profile, record=mcap, record_keys=keys)
        try:
            total = len(scenarios) * trials
            k = 0
            for name in scenarios:
                for t in range(trials):
                    k += 1
                    seed = first_seed + t
                    print(f"[{label}] episode {k}/{total}: {name} seed {seed}", file=sys.stderr)
                    try:
                        res = stack.episode(name, seed, None, timeout)
                    except RuntimeError as exc:
                        print(f"[{label}] {name} seed {seed}: {exc}", file=sys.stderr)
                        episodes.append({"scenario": name, "object": load_scenario(name).object or "", "seed": seed,
                                         "success": False, "flags": ["timeout"], "time_s": None, "attempts": 0,
                                         "error": str(exc)})
                        continue
                    episodes.append(res.episode())
                    rtfs.append(res.rtf)
                    print(f"[{label}] episode {k}/{total}: {outcome_line(episodes[-1])}", file=sys.stderr)
        finally:
            stack.close()
        lat_sim, lat_wall = stack.latency_sim_ms, stack.latency_wall_ms
    return summarise(episodes, float(np.mean(rtfs)) if rtfs else 0.0, lat_sim, lat_wall)


def outcome_line(ep: dict) -> str:
    """One episode's result as the progress log prints it: 'success in 3.9 s, 1 attempt' or
    'failed (drop, timeout), 2 attempts'."""
    n = int(ep.get("attempts") or 0)
    tries = f"{n} attempt{'' if n == 1 else 's'}"
    if ep.get("success"):
        t = ep.get("time_s")
        return f"success in {t:.1f} s, {tries}" if t is not None else f"success, {tries}"
    flags = ", ".join(ep.get("flags") or []) or "no success"
    return f"failed ({flags}), {tries}"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="handover eval", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("suite", choices=["systematic", "household", "reactivity", "all"])
    p.add_argument("--trials", type=int, default=3, help="episodes per scenario, seeds first-seed.. (default 3)")
    p.add_argument("--first-seed", type=int, default=0)
    p.add_argument("--scenarios", nargs="*", help="only these scenarios of the suite")
    p.add_argument("--json", metavar="FILE", help="write the summary and every episode as JSON")
    p.add_argument("--compare", choices=["paper"], help="also run the paper profile on the same seeds")
    p.add_argument("--timeout", type=float, default=300.0, help="wall seconds per episode before giving up")
    p.add_argument("--runs", default="runs", help="logs under runs/eval-<stamp>/")
    p.add_argument("--rtf", type=float, default=None, help="sim real-time factor (default: handover demo's)")
    p.add_argument("--record", action="store_true",
                   help="record every episode to runs/eval-<stamp>/<profile>/eval.mcap (for replay and failure analysis; costs CPU)")
    p.add_argument("--cell", default="cell0")
    p.add_argument("--zenoh-config", metavar="FILE.json5")
    args = p.parse_args(argv)
    scenarios = suite_scenarios(args.suite)
    if args.scenarios:
        scenarios = [s for s in scenarios if s in set(args.scenarios)]
    if not scenarios:
        print(f"handover eval: no scenarios in suite {args.suite!r}", file=sys.stderr)
        return 2
    from common.launch import DEFAULT_RTF, exit_on_signals

    # SIGTERM (systemd, `timeout`, `kill`) unwinds like Ctrl-C, through run_suite's stack.close():
    # Python's default exit on SIGTERM left every service running (and the next evaluation
    # refused to start beside them)
    exit_on_signals()
    run_dir = Path(args.runs) / time.strftime("eval-%Y%m%d-%H%M%S")
    sim = {"sim": ["--rtf", str(args.rtf or DEFAULT_RTF)]}
    ours = run_suite(scenarios, args.trials, sim, "ours", args.timeout, run_dir, args.zenoh_config, args.cell,
                     args.first_seed, args.record)
    print_report(ours, "ours")
    out = {"suite": args.suite, "trials": args.trials, **ours}
    if args.compare == "paper":
        paper = run_suite(scenarios, args.trials, {**PAPER_PROFILE, **sim}, "paper", args.timeout, run_dir, args.zenoh_config,
                          args.cell, args.first_seed, args.record)
        print_report(paper, "paper")
        print("\nours / paper:")
        print(f"  {'':<20} {'ours':>10} {'paper':>10}")
        for key in ("success_rate", "median_time_s", "latency_p50_ms", "hand_contact_rate"):
            a, b = ours.get(key), paper.get(key)
            ratio = f"{a / b:.2f}" if a is not None and b else "-"
            print(f"  {key:<20} {_num(a):>10} {_num(b):>10}  ratio {ratio}")
        out["paper"] = paper
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))
    return 0
