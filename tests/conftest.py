"""Shared fixtures: a private zenoh port per test session, a test bus, real service processes.

Every test session gets its own loopback port (so a demo running on the default port, or
another test run, never crosses it) and its own cell name. Services under test are started as
real processes with `start_service`, on the same zenoh config.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from common.bus import Bus, local_config

ROOT = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="session")
def zenoh_config_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("zenoh") / "local.json5"
    path.write_text(json.dumps(local_config(_free_port())))
    return path


@pytest.fixture
def cell(request) -> str:
    # A cell per test keeps messages of one test from reaching another's services.
    name = "".join(c if c.isalnum() else "_" for c in request.node.name)[:40]
    return f"t{os.getpid()}_{name}"


@pytest.fixture
def bus(zenoh_config_file, cell):
    b = Bus.open(zenoh_config_file, cell)
    yield b
    b.close()


class ServiceProcess:
    def __init__(self, args: list[str], log_path: Path):
        self.args = args
        self.log_path = log_path
        self._log = open(log_path, "wb")
        env = dict(os.environ, PYTHONUNBUFFERED="1", MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"),
                   LP_NUM_THREADS=os.environ.get("LP_NUM_THREADS", "1"))
        self.proc = subprocess.Popen(args, cwd=ROOT, stdout=self._log, stderr=subprocess.STDOUT, env=env)

    def log(self) -> str:
        self._log.flush()
        return self.log_path.read_text(errors="replace")

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, timeout: float = 5.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()
        return self.proc.returncode

    def kill(self) -> None:
        self.proc.kill()
        self.proc.wait()


@pytest.fixture
def start_service(zenoh_config_file, cell, tmp_path):
    """start_service("services.planner.service", "--sim-time", ...) -> ServiceProcess."""
    procs: list[ServiceProcess] = []

    def start(module: str, *args: str) -> ServiceProcess:
        name = module.replace(".", "_")
        cmd = [sys.executable, "-m", module, "--zenoh-config", str(zenoh_config_file), "--cell", cell, *args]
        p = ServiceProcess(cmd, tmp_path / f"{name}-{len(procs)}.log")
        procs.append(p)
        return p

    yield start
    for p in procs:
        p.stop()


from tests.support import wait_for  # noqa: E402,F401  (re-exported for tests)
