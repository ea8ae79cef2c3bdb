"""Helpers for tests: polling, child processes with their output in a log file, bench scripts as
modules, and small MCAP recordings written from messages."""

from __future__ import annotations

import importlib.util
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def wait_for(predicate, timeout: float = 10.0, interval: float = 0.05):
    """Poll until predicate() is truthy; returns its value or None after timeout."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    return None


class Proc:
    """A child process with its output in a log file; stopped with SIGINT, then SIGKILL."""

    def __init__(self, args: list[str], log_path: Path, env: dict | None = None):
        self.args = args
        self.log_path = log_path
        self._log = open(log_path, "wb")
        full_env = dict(os.environ, PYTHONUNBUFFERED="1", **(env or {}))
        self.proc = subprocess.Popen(args, cwd=ROOT, stdout=self._log, stderr=subprocess.STDOUT, env=full_env)

    def log(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text(errors="replace")

    def wait_log(self, text: str, timeout: float = 15.0) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if text in self.log():
                return True
            if self.proc.poll() is not None:
                return text in self.log()
            time.sleep(0.05)
        return False

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, timeout: float = 15.0) -> int:
        # SIGINT, then SIGKILL (returncode -9) after `timeout`. Generous: a service stops in well
        # under a second, but on a loaded 2-core CI machine a sim once took over 5 s (seen once,
        # 21 Dec, not reproduced in 3 runs alone). A clean exit on SIGINT is what callers
        # assert, not its speed.
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                # where it hangs goes into its log before the kill (run_service's SIGUSR1 dump;
                # a sim ignored SIGINT for 15 s twice on 24 Dec under the full suite)
                self.proc.send_signal(signal.SIGUSR1)
                time.sleep(1.0)
                self.proc.kill()
                self.proc.wait()
        self._log.close()
        return self.proc.returncode

    def kill(self) -> None:
        self.proc.kill()
        self.proc.wait()


def load_bench(name: str):
    """bench/<name>.py as a module (the benchmarks are scripts, not a package)."""
    spec = importlib.util.spec_from_file_location(f"bench_{name}", ROOT / "bench" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


def write_recording(path: Path, msgs: list, cell: str = "cell0") -> None:
    """An MCAP file as `handover record` writes it: one channel per key under handover/<cell>/,
    msgpack messages logged at their header stamps. ``msgs``: (key, message) pairs in order."""
    from mcap.writer import Writer

    from common import codec

    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        chans: dict[str, int] = {}
        for key, msg in msgs:
            if key not in chans:
                chans[key] = w.register_channel(f"handover/{cell}/{key}", "msgpack", 0)
            t = msg.header.stamp_ns
            w.add_message(chans[key], log_time=t, publish_time=t, data=codec.encode(msg))
        w.finish()
