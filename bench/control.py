"""Control benchmark: RMPflow tick, 1 kHz interpolation tick, loop jitter, stop time.

Prints one JSON object:
- rmp_tick_p50_ms / rmp_tick_p99_ms: one `RmpFlow.evaluate` (tcp position + orientation target,
  500 obstacle points, the table, joint and velocity limits, damping; coarse spheres) at
  configurations around home (target <= 1.0 ms p50);
- rt_tick_p50_ms / rt_tick_p99_ms: one 1 kHz callback body of a real arm (`RealtimeLoop.tick`:
  measured state in, one ruckig step toward the latest RMPflow reference, the raw state handed
  to the publishing thread every 4th tick) (target <= 0.3 ms p99); rt_tick_cpu_p99_ms is the same tick in thread CPU
  time, i.e. without the time the OS gave other processes in between (the machine is shared);
- jitter_p99_ms: absolute error of the period of a 250 Hz loop that does a full sim-mode control
  tick (update with RMPflow and 500 points, one ruckig step) and sleeps to an absolute deadline
  (target <= 1.0 ms); the period of the loop in handover-control with the sim is set by the
  sim's states, so this is the part control itself adds; jitter_idle_loop_p99_ms is the same
  loop doing nothing, i.e. what the shared machine's scheduler alone adds;
- stop_time_s: from the last MotionCommand to standstill of the commanded arm when the commands
  stop while the arm approaches at full speed (tcp speed in approach_speed_mps), the 200 ms
  watchdog included; brake_time_s is the ruckig brake alone.

Timings are on this CPU (2 cores shared with other work), Python, single thread.

    nice -n 10 .venv/bin/python bench/control.py
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from common import messages as m  # noqa: E402
from common.clock import Clock  # noqa: E402
from common.geometry import matrix_to_pose  # noqa: E402
from common.robot.limits import PANDA  # noqa: E402
from services.control.backends import RealtimeLoop  # noqa: E402
from services.control.controller import Controller  # noqa: E402
from services.control.rmp import PoseTarget, RmpFlow  # noqa: E402

DT = 0.004


class _TickClock(Clock):
    def __init__(self):
        self.t = 10**9

    def now_ns(self):
        return self.t

    def sleep_until(self, t_ns, stop=None):
        self.t = max(self.t, t_ns)
        return True


def _cmd(now: int, pose: m.Pose, obstacles=None) -> m.MotionCommand:
    return m.MotionCommand(header=m.Header(stamp_ns=now), mode="track_pose", target=pose,
                           obstacles=obstacles, deadline_ns=now + 200_000_000)


def bench_rmp(n: int) -> tuple[float, float]:
    rng = np.random.default_rng(0)
    rmp = RmpFlow()
    T0 = rmp.tcp_pose(PANDA.q_home)
    target = PoseTarget(T0[:3, 3] + np.array([0.1, 0.2, -0.1]), T0[:3, :3])
    pts = (T0[:3, 3] + np.array([0.05, 0.15, 0.0]) + rng.normal(0, 0.04, (500, 3))).astype(np.float32)
    qs = PANDA.q_home + rng.normal(0, 0.1, (n, 7))
    qds = rng.normal(0, 0.2, (n, 7))
    ts, cpu = [], []
    for q, qd in zip(qs, qds):
        c0 = time.thread_time_ns()
        t0 = time.perf_counter()
        rmp.evaluate(q, qd, target, pts)
        ts.append(time.perf_counter() - t0)
        cpu.append((time.thread_time_ns() - c0) * 1e-9)
    ts = np.array(ts[20:]) * 1e3
    cpu = np.array(cpu[20:]) * 1e3
    return float(np.percentile(ts, 50)), float(np.percentile(ts, 99)), float(np.percentile(cpu, 50))


def bench_rt(n: int) -> tuple[float, float]:
    clock = _TickClock()
    c = Controller(allow_resync=False)
    published = []
    loop = RealtimeLoop(c, clock, publish_every=4, on_sample=published.append)
    T = c.kin.fk(PANDA.q_home, "hand")
    T[:3, 3] += [0.2, 0.3, -0.1]
    pose = matrix_to_pose(T)
    q = np.array(PANDA.q_home)
    dq = np.zeros(7)
    loop.anchor(q)
    ts, cpu = [], []
    for i in range(n):
        now = clock.now_ns()
        if i % 4 == 0:  # the update side at 250 Hz, outside the timed callback
            if i % 100 == 0:
                c.on_command(_cmd(now, pose), now)
            c.update(now)
        c0 = time.thread_time_ns()
        t0 = time.perf_counter()
        q_cmd = loop.tick(q, dq, 0.001)
        ts.append(time.perf_counter() - t0)
        cpu.append((time.thread_time_ns() - c0) * 1e-9)
        dq = (q_cmd - q) / 0.001
        q = q_cmd
        clock.t += 1_000_000
    ts = np.array(ts[50:]) * 1e3
    cpu = np.array(cpu[50:]) * 1e3
    return float(np.percentile(ts, 50)), float(np.percentile(ts, 99)), float(np.percentile(cpu, 99))


def bench_idle_jitter(seconds: float) -> float:
    """The same 250 Hz absolute-deadline loop doing nothing: what the OS alone adds here."""
    starts = []
    t_next = time.perf_counter()
    for _ in range(int(seconds / DT)):
        starts.append(time.perf_counter())
        t_next += DT
        left = t_next - time.perf_counter()
        if left > 0:
            time.sleep(left)
    return float(np.percentile(np.abs(np.diff(starts) - DT) * 1e3, 99))


def bench_jitter(seconds: float) -> tuple[float, float]:
    c = Controller(allow_resync=False)
    rng = np.random.default_rng(1)
    T = c.kin.fk(PANDA.q_home, "hand")
    T[:3, 3] += [0.15, 0.25, -0.1]
    pose = matrix_to_pose(T)
    pts = (T[:3, 3] + np.array([0.0, 0.1, 0.1]) + rng.normal(0, 0.04, (500, 3))).astype(np.float32)
    q = np.array(PANDA.q_home)
    dq = np.zeros(7)
    period = DT
    starts = []
    t_next = time.perf_counter()
    i = 0
    while i * period < seconds:
        starts.append(time.perf_counter())
        now = time.time_ns()
        if i % 25 == 0:
            c.on_command(_cmd(now, pose, pts), now)
        c.on_state(q, dq, now)
        c.update(now)
        sp = c.step(period)
        q, dq = sp.q.copy(), sp.dq.copy()
        i += 1
        t_next += period
        left = t_next - time.perf_counter()
        if left > 0:
            time.sleep(left)
    err = np.abs(np.diff(starts) - period) * 1e3
    return float(np.percentile(err, 99)), float(np.percentile(err, 50))


def bench_stop() -> dict:
    c = Controller(allow_resync=False)
    T = c.kin.fk(PANDA.q_home, "hand")
    T[:3, 3] += [0.25, 0.45, -0.2]  # far enough for the approach to reach its full speed
    pose = matrix_to_pose(T)
    q = np.array(PANDA.q_home)
    dq = np.zeros(7)
    t_ns = 10**9
    i = 0
    best_speed, last_cmd_ns, prev_tcp = 0.0, None, c.kin.fk(q, "tcp")[:3, 3]
    stop_at_ns = None
    brake_start = None
    while i < 5000:
        now = t_ns + int(round(i * DT * 1e9))
        tcp = c.kin.fk(q, "tcp")[:3, 3]
        speed = float(np.linalg.norm(tcp - prev_tcp)) / DT
        prev_tcp = tcp
        if last_cmd_ns is None:
            if i % 25 == 0:
                c.on_command(_cmd(now, pose), now)
            # stop commanding once the approach speed has stopped rising (its full speed)
            if speed > best_speed:
                best_speed = speed
            elif i > 50 and speed < best_speed * 0.999:
                last_cmd_ns = now - (i % 25) * int(DT * 1e9)
        c.on_state(q, dq, now)
        c.update(now)
        if brake_start is None and c.safety.stop is not None and last_cmd_ns is not None:
            brake_start = now
        sp = c.step(DT)
        q, dq = sp.q.copy(), sp.dq.copy()
        i += 1
        if last_cmd_ns is not None and np.all(dq == 0.0):
            stop_at_ns = now + int(DT * 1e9)
            break
    return {
        "stop_time_s": round((stop_at_ns - last_cmd_ns) * 1e-9, 3),
        "brake_time_s": round((stop_at_ns - brake_start) * 1e-9, 3),
        "approach_speed_mps": round(best_speed, 3),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", type=int, default=2000, help="RMPflow ticks timed")
    p.add_argument("--rt-n", type=int, default=5000, help="1 kHz ticks timed")
    p.add_argument("--jitter-s", type=float, default=5.0, help="seconds of the 250 Hz loop")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.ERROR)  # the watchdog's "stopping" warnings are expected here
    rmp50, rmp99, rmp_cpu50 = bench_rmp(args.n)
    rt50, rt99, rt_cpu99 = bench_rt(args.rt_n)
    j99, j50 = bench_jitter(args.jitter_s)
    out = {
        "rmp_tick_p50_ms": round(rmp50, 3),
        "rmp_tick_p99_ms": round(rmp99, 3),
        "rmp_tick_cpu_p50_ms": round(rmp_cpu50, 3),
        "rt_tick_p50_ms": round(rt50, 4),
        "rt_tick_p99_ms": round(rt99, 4),
        "rt_tick_cpu_p99_ms": round(rt_cpu99, 4),
        "jitter_p99_ms": round(j99, 3),
        "jitter_p50_ms": round(j50, 3),
        "jitter_idle_loop_p99_ms": round(bench_idle_jitter(args.jitter_s), 3),
        **bench_stop(),
        "obstacle_points": 500,
        "cpu": "shared 2-core development machine",
        "load_avg_1min": round(os.getloadavg()[0], 2),
    }
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
