"""`handover up` and `handover demo`: every service as its own process on this machine.

`up` is a small supervisor (think roslaunch + systemd's Restart=on-failure): it starts each
service as a separate process on the local zenoh peer network, waits for its health token,
shows live loop rates from ``metrics/<service>``, restarts a process that dies (and says so),
and stops everything cleanly on Ctrl-C.

`demo` runs one simulated handover end to end on top of the same supervisor: sim, perception,
grasping, planner, control and the recorder. It prints a live progress line with the task state,
and at the end the outcome, time to handover and grasp attempts; `runs/<stamp>/` gets the MCAP
recording, a picture of the camera view at the moment of grasp choice and a timeline plot
(`common/report.py`).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from common import messages as m
from common.bus import Bus

ROOT = Path(__file__).resolve().parents[1]
# The sim's default pace for demo and eval. On a 2-core laptop the sim, five services and the
# recorder share the CPU; at half real time every service keeps its rate in sim time (the
# issue's floor is 0.5; `--rtf 1.0` on a machine with cores to spare).
DEFAULT_RTF = 0.5

# name -> python module run with `python -m`; order is start order.
SERVICES: dict[str, str] = {
    "sim": "services.sim.service",
    "perception": "services.perception.service",
    "grasping": "services.grasping.service",
    "planner": "services.planner.service",
    "control": "services.control.service",
}
PROFILES: dict[str, list[str]] = {
    "sim": ["sim", "perception", "grasping", "planner", "control"],
    "camera": ["perception", "grasping"],
    "planning": ["planner"],
    "realtime": ["control"],
}


class LiveLine:
    """One status line that rewrites itself on a terminal; into a file or a pipe (CI, `> log`)
    it writes a plain line only when its text changes, so logs stay readable."""

    def __init__(self, stream=None) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._last_key: str | None = None
        self.open = False  # a tty line is drawn and not yet ended

    def show(self, text: str, key: str | None = None) -> None:
        """Draw `text`; off a terminal, only when `key` (default: the text) differs from the last."""
        if self.tty:
            print(f"\r\033[K{text}", end="", file=self.stream, flush=True)
            self.open = True
            return
        key = text if key is None else key
        if key != self._last_key:
            print(text, file=self.stream, flush=True)
            self._last_key = key

    def say(self, text: str) -> None:
        """A line of its own, ending any drawn live line first."""
        print(f"\r\033[K{text}" if self.tty else text, file=self.stream, flush=True)
        self.open = False

    def end(self) -> None:
        if self.tty and self.open:
            print("", file=self.stream, flush=True)
        self.open = False
        self._last_key = None


@dataclass
class Managed:
    name: str
    cmd: list[str]
    log_path: Path
    restart: bool = True
    proc: subprocess.Popen | None = None
    restarts: int = 0
    started_at: float = 0.0
    exit_codes: list[int] = field(default_factory=list)

    def start(self, env: dict) -> None:
        global _hold_signals
        log = open(self.log_path, "ab")
        _hold_signals = True  # a signal now would leave the child running untracked (exit_on_signals)
        try:
            self.proc = subprocess.Popen(self.cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, env=env,
                                         start_new_session=True)
        finally:
            _hold_signals = False
            log.close()
        self.started_at = time.monotonic()
        _raise_pending()

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, timeout: float = 5.0) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        self.proc.send_signal(signal.SIGINT)
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


# A signal that unwinds (`exit_on_signals`) must not land inside subprocess.Popen: the child
# would be started and never recorded, so no close() would stop it (seen: a SIGTERM during
# start-up left the control service running); nor inside Supervisor.close, which would leave
# the rest running. While a child is being started or the services stopped, it is held.
_hold_signals = False
_pending: int | None = None


def _unwind(signum: int, _frame) -> None:
    global _pending
    if _hold_signals:
        _pending = signum
        return
    _raise_for(signum)


def _raise_for(signum: int) -> None:
    if signum == signal.SIGINT:
        raise KeyboardInterrupt
    raise SystemExit(128 + signum)


def _raise_pending() -> None:
    global _pending
    if _pending is not None:
        signum, _pending = _pending, None
        _raise_for(signum)


def exit_on_signals() -> None:
    """SIGTERM (systemd, `timeout`, `kill`) and SIGINT unwind the main thread as SystemExit and
    KeyboardInterrupt, so `finally: stack.close()` stops the services, which run in sessions of
    their own and get neither signal; never while a service is being started."""
    signal.signal(signal.SIGTERM, _unwind)
    signal.signal(signal.SIGINT, _unwind)


class Supervisor:
    """Starts, watches and restarts service processes; stops them all on close()."""

    def __init__(self, bus: Bus, log_dir: Path, zenoh_config: str | None, quiet: bool = False):
        self.bus = bus
        self.log_dir = log_dir
        self.zenoh_config = zenoh_config
        self.quiet = quiet
        self.line = LiveLine()
        self.procs: dict[str, Managed] = {}
        self.metrics: dict[str, m.ServiceMetrics] = {}
        self.events: list[str] = []
        self._lock = threading.Lock()
        log_dir.mkdir(parents=True, exist_ok=True)
        bus.subscribe_raw(bus.keys.key("metrics/*"), self._on_metrics)
        self.env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.env.setdefault("MUJOCO_GL", "egl")
        self.env.setdefault("LP_NUM_THREADS", "1")
        self.env.setdefault("OMP_NUM_THREADS", "1")

    def _on_metrics(self, sample) -> None:
        from common import codec
        from common.errors import DecodeError

        try:
            msg = codec.decode(sample.payload.to_bytes(), m.ServiceMetrics)
        except DecodeError:
            return
        with self._lock:
            self.metrics[msg.service] = msg

    def add(self, name: str, cmd: list[str], restart: bool = True) -> Managed:
        full = list(cmd)
        if self.zenoh_config:
            full += ["--zenoh-config", self.zenoh_config]
        full += ["--cell", self.bus.keys.cell]
        mp = Managed(name, full, self.log_dir / f"{name}.log", restart)
        self.procs[name] = mp
        mp.start(self.env)
        return mp

    def say(self, text: str) -> None:
        self.events.append(text)
        if not self.quiet:
            self.line.say(f"[handover] {text}")

    def wait_healthy(self, names: list[str], timeout: float = 60.0) -> list[str]:
        """Wait for every health token; returns the names still missing at the timeout."""
        deadline = time.monotonic() + timeout
        missing = list(names)
        while missing and time.monotonic() < deadline:
            live = set(self.bus.live_services(timeout=0.5))
            missing = [n for n in names if n not in live]
            for n in missing:
                p = self.procs.get(n)
                if p is not None and not p.alive() and not p.restart:
                    return missing
            if missing:
                time.sleep(0.2)
        return missing

    def watch_once(self) -> None:
        """Restart what died. A process that exits 0 on its own is done, not dead."""
        for p in self.procs.values():
            if p.proc is None or p.alive():
                continue
            code = p.proc.returncode
            if p.restart and code != 0:
                p.exit_codes.append(code)
                p.restarts += 1
                self.say(f"{p.name} died (exit {code}); restarting it (restart #{p.restarts}); log: {p.log_path}")
                p.start(self.env)

    def rates_line(self) -> str:
        with self._lock:
            parts = []
            for name in self.procs:
                met = self.metrics.get(name)
                state = "up" if self.procs[name].alive() else "down"
                parts.append(f"{name} {met.loop_hz:.0f}Hz" if met and state == "up" else f"{name} {state}")
            return "  ".join(parts)

    def close(self) -> None:
        global _hold_signals
        held, _hold_signals = _hold_signals, True
        try:
            for p in reversed(list(self.procs.values())):
                p.stop()
        finally:
            _hold_signals = held
        if not held:
            _raise_pending()


def refuse_running(bus: Bus, names: list[str], settle_s: float = 1.5) -> None:
    """Raise RuntimeError when any of these services already holds its health token on this
    cell. Two copies of a service on one cell share every key: each sim's episode events, frames
    and commands reach the other's services (seen: a demo started beside another judged the
    other's object). Only the services about to start are checked: the others of a cell may
    run on other machines. A session just opened learns of the other peers by gossip within a
    few hundred milliseconds (a liveliness query before that answers nothing), hence the
    `settle_s` of polling."""
    deadline = time.monotonic() + settle_s
    running: list[str] = []
    while True:
        running = sorted(set(bus.live_services(timeout=0.5)) & set(names))
        if running or time.monotonic() >= deadline:
            break
        time.sleep(0.25)
    if running:
        raise RuntimeError(f"services already running on handover/{bus.keys.cell}: {', '.join(running)}; "
                           "stop them or pick another cell with --cell")


def _common_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--cell", default="cell0", help="robot cell (keys under handover/<cell>/)")
    p.add_argument("--zenoh-config", metavar="FILE.json5", help="zenoh config for every process (default: local peer)")


def service_command(name: str, sim_time: bool, extra: list[str] | None = None) -> list[str]:
    cmd = [sys.executable, "-m", SERVICES[name]]
    if sim_time and name != "sim":
        cmd.append("--sim-time")
    return cmd + list(extra or [])


def up_main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="handover up", description=(
        "Start the services as separate processes on this machine (peer mode on loopback, no router),\n"
        "wait for their health tokens, show live rates, restart any that dies, stop all on Ctrl-C.\n"
        "Profiles: sim (everything, sim time), camera (perception+grasping), planning, realtime."),
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--profile", default="sim", choices=sorted(PROFILES))
    p.add_argument("--services", nargs="*", help="only these services (names: %s)" % ", ".join(SERVICES))
    p.add_argument("--log-dir", default="runs/up", help="one log file per service (default runs/up)")
    p.add_argument("--duration", type=float, default=0.0, help="stop after this many seconds (0 = until Ctrl-C)")
    _common_args(p)
    args = p.parse_args(argv)
    names = args.services or PROFILES[args.profile]
    unknown = [n for n in names if n not in SERVICES]
    if unknown:
        print(f"handover up: unknown services {unknown}; known: {list(SERVICES)}", file=sys.stderr)
        return 2
    sim_time = args.profile == "sim"
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *a: stop.set())
    signal.signal(signal.SIGTERM, lambda *a: stop.set())
    with Bus.open(args.zenoh_config, args.cell) as bus:
        try:
            refuse_running(bus, names)
        except RuntimeError as exc:
            print(f"handover up: {exc}", file=sys.stderr)
            return 1
        sup = Supervisor(bus, Path(args.log_dir), args.zenoh_config)
        try:
            for n in names:
                sup.add(n, service_command(n, sim_time))
            missing = sup.wait_healthy(names, timeout=90)
            if missing:
                sup.say(f"not healthy after 90 s: {missing} (see their logs in {args.log_dir})")
            else:
                sup.say(f"all up: {', '.join(names)} (Ctrl-C stops them)")
            t0 = time.monotonic()
            while not stop.wait(1.0):
                sup.watch_once()
                rates = sup.rates_line()
                # off a terminal, a line when the set of live services changes, not each second
                sup.line.show(rates, key=re.sub(r"\d+Hz", "up", rates))
                if args.duration and time.monotonic() - t0 > args.duration:
                    break
        finally:
            print("", file=sys.stderr)
            sup.say("stopping")
            sup.close()
    return 0


@dataclass
class DemoResult:
    scenario: str
    object: str
    seed: int
    success: bool
    flags: list[str]
    time_s: float | None
    attempts: int
    run_dir: str
    rtf: float

    def episode(self) -> dict:
        return {"scenario": self.scenario, "object": self.object, "seed": self.seed, "success": self.success,
                "flags": self.flags, "time_s": self.time_s, "attempts": self.attempts}


class Stack:
    """The services of a simulated cell (perception, grasping, planner, control, optionally the
    recorder) kept running across episodes; `episode()` runs the sim for one episode."""

    PIPELINE = ("perception", "grasping", "planner", "control")

    def __init__(self, bus: Bus, run_dir: Path, zenoh_config: str | None,
                 extra: dict[str, list[str]] | None = None, record: Path | None = None, quiet: bool = False,
                 record_keys: list[str] | None = None):
        self.bus = bus
        self.extra = extra or {}
        self.quiet = quiet
        self.sup = Supervisor(bus, run_dir / "logs", zenoh_config, quiet=quiet)
        self.episodes = bus.subscribe("sim/episode", m.EpisodeEvent, queue=16)
        self.status = bus.subscribe("planner/status", m.TaskStatus)
        self.clock = bus.subscribe("clock", m.Clock)
        self.commands = bus.subscribe_raw(bus.keys.command, self._on_command)
        self.frames = bus.subscribe_raw(bus.keys.rgbd, self._on_frame)
        self._frame_wall: dict[int, int] = {}
        self._seen_sources: set[int] = set()
        self.latency_sim_ms: list[float] = []
        self.latency_wall_ms: list[float] = []
        self._lock = threading.Lock()
        names = list(self.PIPELINE)
        refuse_running(bus, [*names, "sim", "recorder"])
        try:  # whatever stops the start-up (unhealthy services, Ctrl-C, SIGTERM) stops what started
            if record is not None:
                keys = ["--keys", *record_keys] if record_keys else []
                self.sup.add("recorder", [sys.executable, "-m", "common.cli", "record", "-o", str(record), *keys],
                             restart=False)
                names.append("recorder")
            for n in self.PIPELINE:
                self.sup.add(n, service_command(n, True, self.extra.get(n)))
            missing = self.sup.wait_healthy(names, timeout=120)
            if missing:
                raise RuntimeError(f"services not healthy: {missing}; logs in {run_dir / 'logs'}")
        except BaseException:
            self.sup.close()
            raise

    # Latency tracing through source stamps (zenoh threads: just bookkeeping).
    def _on_frame(self, sample) -> None:
        from common.codec import _unpack

        try:
            stamp = int(_unpack(sample.payload.to_bytes())["header"]["stamp_ns"])
        except Exception:
            return
        with self._lock:
            self._frame_wall[stamp] = time.monotonic_ns()
            if len(self._frame_wall) > 600:
                for k in sorted(self._frame_wall)[:300]:
                    del self._frame_wall[k]

    def _on_command(self, sample) -> None:
        from common.codec import _unpack

        try:
            head = _unpack(sample.payload.to_bytes())["header"]
        except Exception:
            return
        src = head.get("source_stamp_ns")
        if not src:
            return
        with self._lock:
            if src in self._seen_sources:
                return  # only the first command that used this frame counts
            self._seen_sources.add(src)
            self.latency_sim_ms.append((int(head["stamp_ns"]) - int(src)) * 1e-6)
            wall = self._frame_wall.get(int(src))
            if wall is not None:
                self.latency_wall_ms.append((time.monotonic_ns() - wall) * 1e-6)

    def episode(self, scenario: str, seed: int, obj: str | None, timeout_s: float) -> DemoResult:
        self.episodes.drain()
        self.status.forget()  # the last episode's task state is not this one's
        # the sim waits for its links to the pipeline before the episode starts (SimConfig.wait_for)
        wait = ["--set", "wait_for=" + json.dumps(list(self.PIPELINE))]
        sim_cmd = service_command("sim", True, ["--scenario", scenario, "--seed", str(seed), "--episodes", "1"]
                                  + (["--object", obj] if obj else []) + wait + self.extra.get("sim", []))
        self.sup.procs.pop("sim", None)
        sim = self.sup.add("sim", sim_cmd, restart=False)
        t0 = time.monotonic()
        end: m.EpisodeEvent | None = None
        start: m.EpisodeEvent | None = None
        try:
            while time.monotonic() - t0 < timeout_s:
                for ev in self.episodes.drain():
                    if ev.event == "start":
                        start = ev
                    if ev.event == "end":
                        end = ev
                if end is not None:
                    break
                self.sup.watch_once()
                if not sim.alive() and end is None:
                    time.sleep(0.3)  # the end event may still be in flight
                    ends = [e for e in self.episodes.drain() if e.event == "end"]
                    if ends:
                        end = ends[-1]
                        break
                    raise RuntimeError(f"the sim exited with {sim.proc.returncode}; log: {sim.log_path}")
                if not self.quiet:
                    st, ck = self.status.latest(), self.clock.latest()
                    line = (f"{scenario} seed {seed}: t={ck.header.stamp_ns * 1e-9 if ck else 0:5.1f}s "
                            f"rtf={ck.rtf if ck else 0:.2f} task={st.state if st else '-':<10} "
                            f"attempts={st.attempts if st else 0} {st.reason if st else ''}")
                    # off a terminal: one line per task state, not five a second
                    self.sup.line.show(line[:150], key=f"{scenario}/{seed}/{st.state if st else '-'}")
                time.sleep(0.2)
        finally:
            if not self.quiet:
                self.sup.line.end()
            sim.stop()
        ck = self.clock.latest()
        rtf = ck.rtf if ck else 0.0
        if end is None:
            st = self.status.latest()
            return DemoResult(scenario, obj or (start.object if start else ""), seed, False, ["timeout"], None,
                              st.attempts if st else 0, "", rtf)
        return DemoResult(end.scenario, end.object, end.seed, bool(end.success), list(end.flags),
                          end.time_to_handover_s, end.attempts, "", rtf)

    def close(self) -> None:
        self.sup.close()


def demo_main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="handover demo", description=(
        "One simulated handover end to end: sim, perception, grasping, planner, control and the\n"
        "recorder as separate processes. Writes runs/<stamp>/demo.mcap, grasp_choice.png and\n"
        "timeline.png. List scenarios with `handover sim --list`."),
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", default="systematic_banana_flat", help="scenario name (default %(default)s)")
    p.add_argument("--object", help="object name or path to an OBJ/STL mesh in metres (overrides the scenario's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--timeout", type=float, default=240.0, help="wall-clock seconds before giving up")
    p.add_argument("--json", metavar="FILE", help="write the episode as one entry of `handover eval`'s format")
    p.add_argument("--runs", default="runs", help="output folder (default runs/)")
    p.add_argument("--no-report", action="store_true", help="skip the pictures")
    p.add_argument("--rtf", type=float, default=DEFAULT_RTF,
                   help="sim real-time factor (default %(default)s: on 2 cores every service shares the CPU "
                        "with the sim; use 1.0 on a bigger machine)")
    _common_args(p)
    args = p.parse_args(argv)
    run_dir = Path(args.runs) / time.strftime("%Y%m%d-%H%M%S")
    run_dir.mkdir(parents=True, exist_ok=True)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *a: stop.set())
    with Bus.open(args.zenoh_config, args.cell) as bus:
        stack = None
        try:
            stack = Stack(bus, run_dir, args.zenoh_config, record=run_dir / "demo.mcap",
                          extra={"sim": ["--rtf", str(args.rtf)]})
            res = stack.episode(args.scenario, args.seed, args.object, args.timeout)
            res.run_dir = str(run_dir)
            lat = stack.latency_sim_ms, stack.latency_wall_ms
        except (RuntimeError, KeyboardInterrupt) as exc:
            print(f"handover demo: {exc or 'interrupted'}", file=sys.stderr)
            return 1
        finally:
            if stack is not None:
                stack.close()
    outcome = "SUCCESS" if res.success else "FAILURE"
    flags = f" flags={','.join(res.flags)}" if res.flags else ""
    t = f"{res.time_s:.2f} s" if res.time_s is not None else "-"
    print(f"{outcome}: {res.object} in {res.scenario} (seed {res.seed}): time to handover {t}, "
          f"attempts {res.attempts}{flags}, rtf {res.rtf:.2f}")
    import numpy as np

    if lat[0]:
        wall = f", wall {np.median(lat[1]):.0f} ms" if lat[1] else ""
        print(f"latency RGBD capture -> first command using it: p50 sim {np.median(lat[0]):.0f} ms{wall}")
    print(f"recording: {run_dir / 'demo.mcap'}")
    if not args.no_report:
        try:
            from common.report import write_report

            for path in write_report(run_dir / "demo.mcap", run_dir):
                print(f"picture: {path}")
        except Exception as exc:  # the pictures are a bonus; never lose the outcome over them
            print(f"(no pictures: {exc})", file=sys.stderr)
    if args.json:
        Path(args.json).write_text(json.dumps(res.episode(), indent=2))
    return 0 if res.success else 1
