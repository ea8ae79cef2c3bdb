"""`handover eval` stopped by SIGTERM (systemd, `timeout`, `kill`) stops every service it started.

The services run in sessions of their own (a Ctrl-C in the terminal reaches only the parent,
which stops them in order); Python's default exit on SIGTERM skipped that, every service kept
running, and the next evaluation on the cell refused to start beside them.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys

import pytest

from tests.support import wait_for


def _cell_processes(cell: str) -> dict[int, str]:
    """pid -> command line of this machine's processes started for `cell` (the services get
    --cell), the evaluation itself left out."""
    out = {}
    for pid in os.listdir("/proc"):
        if not pid.isdigit() or int(pid) == os.getpid():
            continue
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                args = f.read().split(b"\0")
        except OSError:
            continue
        if b"--cell" in args and cell.encode() in args and b"eval" not in args:
            out[int(pid)] = " ".join(a.decode(errors="replace") for a in args)
    return out


@pytest.mark.slow
def test_sigterm_stops_every_service_of_an_evaluation(zenoh_config_file, cell, tmp_path):
    cmd = [sys.executable, "-m", "common.cli", "eval", "systematic", "--scenarios", "systematic_banana_45",
           "--trials", "1", "--cell", cell, "--zenoh-config", str(zenoh_config_file), "--runs", str(tmp_path),
           "--record"]
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)
    try:
        # the planner and the recorder are up: the stack is starting or running an episode
        assert wait_for(lambda: sum(("services.planner" in c) or (" record " in f" {c} ")
                                    for c in _cell_processes(cell).values()) >= 2, timeout=120), _cell_processes(cell)
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=60)
        assert rc == 128 + signal.SIGTERM
        assert wait_for(lambda: not _cell_processes(cell), timeout=15), _cell_processes(cell)
    finally:
        if proc.poll() is None:
            proc.kill()
        for pid in _cell_processes(cell):  # never leave a stray service to the next test
            with contextlib.suppress(OSError):  # it may have exited since
                os.kill(pid, signal.SIGKILL)
