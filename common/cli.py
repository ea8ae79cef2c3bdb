"""`handover`: the umbrella command. Each subcommand lives with the code it drives.

Bus tools (the ROS habits): topics, echo, health, record, replay, inspect. Service areas
(sim, perception, grasping, planner, control) add their own subcommands in services/<x>/cli.py;
they are imported only when asked for, so `handover topics` works on a machine with no torch.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
import threading
import time

COMMANDS: dict[str, tuple[str, str]] = {
    # name: (module:function, one-line help)
    "demo": ("common.launch:demo_main", "run one simulated handover end to end (sim + every service + recorder)"),
    "up": ("common.launch:up_main", "start the services as processes on this machine and watch them"),
    "eval": ("services.sim.evaluate:main", "run scenarios N times and print the paper's tables"),
    "topics": ("common.cli:topics_main", "live keys with rate and bandwidth"),
    "echo": ("common.cli:echo_main", "print decoded messages of one key as JSON lines"),
    "health": ("common.cli:health_main", "list live services (health tokens)"),
    "record": ("common.recording:record_main", "record the bus to MCAP"),
    "replay": ("common.recording:replay_main", "publish an MCAP recording back onto the bus"),
    "inspect": ("common.recording:inspect_main", "channels, counts, rates and span of an MCAP file"),
    "estop": ("services.control.cli:estop_main", "send an emergency stop (or --release) to control"),
    "router": ("common.router:main", "run a zenoh router from a deploy/zenoh config"),
    "sim": ("services.sim.service:main", "the simulated cell (same as handover-sim)"),
    "perception": ("services.perception.cli:main", "hand segmentation: label, train, eval; calibrate"),
    "calibrate": ("services.perception.cli:calibrate_main", "camera-to-robot calibration with a ChArUco board on the gripper"),
    "grasping": ("services.grasping.cli:main", "grasp networks: dataset, train, eval"),
    "planner": ("services.planner.cli:main", "planner tools"),
    "control": ("services.control.cli:main", "control tools"),
}


def _load(target: str):
    mod, fn = target.split(":")
    return getattr(importlib.import_module(mod), fn)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    width = max(len(k) for k in COMMANDS)
    usage = "usage: handover COMMAND [ARGS...]   (handover COMMAND --help for each)\n\ncommands:\n" + "\n".join(
        f"  {k:<{width}}  {h}" for k, (_, h) in COMMANDS.items())
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(__doc__.strip() + "\n\n" + usage)
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"handover: unknown command {name!r}\n\n{usage}", file=sys.stderr)
        return 2
    try:
        fn = _load(COMMANDS[name][0])
    except ModuleNotFoundError as exc:
        print(f"handover {name}: needs {exc.name!r}, which is not installed here "
              f"(install the extra for this machine's role, e.g. pip install -e '.[all]')", file=sys.stderr)
        return 2
    return int(fn(rest) or 0)


def _bus_parser(prog: str, desc: str) -> argparse.ArgumentParser:
    from common.recording import add_bus_args

    p = argparse.ArgumentParser(prog=prog, description=desc)
    add_bus_args(p)
    return p


def topics_main(argv: list[str] | None = None) -> int:
    p = _bus_parser("handover topics", "Live keys under handover/<cell>/ with message rate and bandwidth.")
    p.add_argument("--duration", type=float, default=2.0, help="seconds to listen (default 2)")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    from common.bus import Bus

    counts: dict[str, list[int]] = {}
    lock = threading.Lock()

    def on_sample(sample) -> None:
        n = len(sample.payload)
        with lock:
            c = counts.setdefault(str(sample.key_expr), [0, 0])
            c[0] += 1
            c[1] += n

    with Bus.open(args.zenoh_config, args.cell) as bus:
        sub = bus.subscribe_raw(bus.keys.all(), on_sample)
        time.sleep(args.duration)
        sub.undeclare()
    rows = {k: {"hz": c[0] / args.duration, "kB_s": c[1] / args.duration / 1e3} for k, c in sorted(counts.items())}
    if args.json:
        print(json.dumps(rows))
    elif not rows:
        print("no messages seen (is anything running on this cell? handover health)")
    else:
        print(f"{'key':<48} {'Hz':>8} {'kB/s':>10}")
        for k, r in rows.items():
            print(f"{k:<48} {r['hz']:>8.1f} {r['kB_s']:>10.1f}")
    return 0


def echo_main(argv: list[str] | None = None) -> int:
    p = _bus_parser("handover echo", "Print the decoded messages of one key as JSON lines (big arrays summarised).")
    p.add_argument("key", help="key suffix under handover/<cell>/, e.g. robot/state or metrics/planner")
    p.add_argument("-n", "--count", type=int, default=0, help="stop after N messages (0 = until Ctrl-C)")
    p.add_argument("--timeout", type=float, default=0.0, help="give up after this many seconds (0 = never)")
    args = p.parse_args(argv)
    from common import codec
    from common.bus import Bus
    from common.errors import DecodeError
    from common.keys import message_type

    cls = message_type(args.key)
    done = threading.Event()
    seen = [0]

    def on_sample(sample) -> None:
        if done.is_set():
            return
        data = sample.payload.to_bytes()
        try:
            msg = codec.decode(data, cls) if cls else codec.decode_any(data)
            line = json.dumps(codec.to_jsonable(msg))
        except DecodeError as exc:
            line = json.dumps({"decode_error": str(exc)})
        print(line, flush=True)
        seen[0] += 1
        if args.count and seen[0] >= args.count:
            done.set()

    with Bus.open(args.zenoh_config, args.cell) as bus:
        sub = bus.subscribe_raw(bus.keys.key(args.key), on_sample)
        try:
            done.wait(args.timeout or None)
        except KeyboardInterrupt:
            pass
        sub.undeclare()
    return 0 if seen[0] or not args.count else 1


def health_main(argv: list[str] | None = None) -> int:
    p = _bus_parser("handover health", "List the services whose health token is alive on this cell.")
    p.add_argument("--json", action="store_true")
    p.add_argument("--wait", type=float, default=0.5, help="seconds to let the session connect first")
    args = p.parse_args(argv)
    from common.bus import Bus

    with Bus.open(args.zenoh_config, args.cell) as bus:
        time.sleep(args.wait)
        live = bus.live_services()
    if args.json:
        print(json.dumps(live))
    else:
        print("\n".join(live) if live else "no live services")
    return 0


if __name__ == "__main__":
    sys.exit(main())
