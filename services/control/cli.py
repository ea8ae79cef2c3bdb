"""`handover control ...` and `handover estop`: operator tools of the control service.

    handover estop                      stop the arm now (m.Estop engage=True on control/estop)
    handover estop --release            release it; motion resumes on the next fresh command
    handover control estop [--release]  the same
    handover control status             print control/status messages as they arrive

The estop is sent several times over a short interval (zenoh is best effort over a lossy link);
control treats repeats as one.
"""

from __future__ import annotations

import argparse
import sys
import time

from common import messages as m


def _bus_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--cell", default="cell0", help="robot cell (keys under handover/<cell>/)")
    p.add_argument("--zenoh-config", metavar="FILE.json5", help="zenoh config (default: local peer)")


def _estop_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--release", action="store_true", help="release the estop instead of engaging it")
    p.add_argument("--reason", default="operator", help="reason recorded in the message and control's status")
    p.add_argument("--repeat", type=int, default=5, help="times to send it, 20 ms apart (default 5)")
    _bus_args(p)


def _send_estop(args: argparse.Namespace) -> int:
    from common.bus import Bus
    from common.clock import WallClock
    from common.errors import HandoverError

    try:
        bus = Bus.open(args.zenoh_config, args.cell)
    except HandoverError as exc:
        print(f"handover estop: {exc}", file=sys.stderr)
        return 2
    clock = WallClock()
    with bus:
        pub = bus.publisher("control/estop", m.Estop)
        time.sleep(0.3)  # let the session find its peers before the first put
        for i in range(max(1, args.repeat)):
            pub.put(m.Estop(header=clock.header(seq=i), engage=not args.release, reason=args.reason[:256]))
            time.sleep(0.02)
        time.sleep(0.1)
    print(("released" if args.release else "ESTOP sent") + f" on handover/{args.cell}/control/estop")
    return 0


def estop_main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="handover estop", description=(
        "Emergency stop: control brakes the arm (jerk-limited) and holds it until --release and a "
        "fresh motion command. Not a replacement for the robot's hardware stop button."))
    _estop_args(p)
    return _send_estop(p.parse_args(argv))


def _status(args: argparse.Namespace) -> int:
    from common.bus import Bus

    with Bus.open(args.zenoh_config, args.cell) as bus:
        sub = bus.subscribe("control/status", m.ControlStatus, queue=16)
        end = time.monotonic() + args.duration
        while time.monotonic() < end:
            msg = sub.wait(0.5)
            if msg is not None:
                print(msg.model_dump_json())
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="handover control", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("estop", help="send an emergency stop (or --release)")
    _estop_args(e)
    s = sub.add_parser("status", help="print control/status as JSON lines")
    s.add_argument("--duration", type=float, default=5.0, help="seconds to listen (default 5)")
    _bus_args(s)
    args = p.parse_args(argv)
    if args.cmd == "estop":
        return _send_estop(args)
    return _status(args)


if __name__ == "__main__":
    raise SystemExit(main())
