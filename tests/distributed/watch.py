"""An observer for tests/distributed: what the pipeline did, as JSON lines, from one machine.

    python -m tests.distributed.watch --zenoh-config C --cell X --out FILE.jsonl

Writes one line per sim/episode event, planner/status change, control/status change and
metrics/* message, and for every robot/state and robot/command a compact line with the
receive time, the stamp and whether the Franka limits hold; every second a line with the live
services (health tokens). Tests read the file while it grows.
"""

from __future__ import annotations

import argparse
import json
import signal
import threading
import time

import numpy as np

from common import messages as m
from common.bus import Bus
from common.robot.limits import A_MAX, Q_MAX, Q_MIN, V_MAX

TOL = 1e-6


class Writer:
    def __init__(self, path: str):
        self.f = open(path, "w", buffering=1)
        self.lock = threading.Lock()

    def __call__(self, kind: str, **fields) -> None:
        line = json.dumps({"k": kind, "t": time.time(), **fields})
        with self.lock:
            self.f.write(line + "\n")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--zenoh-config")
    p.add_argument("--cell", default="cell0")
    p.add_argument("--out", required=True)
    a = p.parse_args(argv)
    out = Writer(a.out)
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    last = {"status": None, "control": None}

    def on_state(s: m.RobotState) -> None:
        q, dq = np.asarray(s.q), np.asarray(s.dq)
        ok = bool(np.all(q >= Q_MIN - TOL) and np.all(q <= Q_MAX + TOL) and np.all(np.abs(dq) <= V_MAX + 1e-3))
        extra = {} if ok else {"q": q.tolist(), "dq_all": dq.tolist()}  # what exactly was out of bounds
        out("state", s=s.header.stamp_ns, dq=float(np.max(np.abs(dq))), ok=ok, **extra)

    def on_cmd(c: m.JointCommand) -> None:
        q, dq, ddq = np.asarray(c.q), np.asarray(c.dq), np.asarray(c.ddq)
        out("cmd", s=c.header.stamp_ns, ok=bool(np.all(q >= Q_MIN - TOL) and np.all(q <= Q_MAX + TOL)
                                                 and np.all(np.abs(dq) <= V_MAX + TOL)
                                                 and np.all(np.abs(ddq) <= A_MAX + TOL)))

    def on_status(s: m.TaskStatus) -> None:
        if s.state != last["status"]:
            last["status"] = s.state
            out("status", s=s.header.stamp_ns, state=s.state, reason=s.reason, attempts=s.attempts)

    def on_control(s: m.ControlStatus) -> None:
        key = (s.state, s.mode, s.limit_hits)
        if key != last["control"]:
            last["control"] = key
            out("control", s=s.header.stamp_ns, state=s.state, mode=s.mode, reason=s.reason,
                limit_hits=s.limit_hits, watchdog_ok=s.watchdog_ok)

    def on_episode(e: m.EpisodeEvent) -> None:
        out("episode", s=e.header.stamp_ns, event=e.event, success=e.success, flags=list(e.flags),
            time_s=e.time_to_handover_s, attempts=e.attempts)

    def on_metrics(x: m.ServiceMetrics) -> None:
        out("metrics", service=x.service, received=x.received, decode_errors=x.decode_errors,
            future_stamp_max_ms=x.future_stamp_max_ms)

    with Bus.open(a.zenoh_config, a.cell) as bus:
        bus.subscribe("robot/state", m.RobotState, on_message=on_state)
        bus.subscribe("robot/command", m.JointCommand, on_message=on_cmd)
        bus.subscribe("planner/status", m.TaskStatus, on_message=on_status)
        bus.subscribe("control/status", m.ControlStatus, on_message=on_control)
        bus.subscribe("sim/episode", m.EpisodeEvent, queue=16, on_message=on_episode)
        bus.subscribe("metrics/*", m.ServiceMetrics, queue=64, on_message=on_metrics)
        out("ready")
        while not stop.wait(1.0):
            out("live", names=bus.live_services(timeout=0.5))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
