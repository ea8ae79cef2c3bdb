"""Shared fixtures: a private zenoh port per test session, a test bus, real service processes.

Every test session gets its own loopback port (so a demo running on the default port, or
another test run, never crosses it) and its own cell name. Services under test are started as
real processes with `start_service`, on the same zenoh config.
"""

from __future__ import annotations

import json
import os
import socket
import sys
from pathlib import Path

import pytest

from common.bus import Bus, local_config
from tests.support import Proc, wait_for  # noqa: F401  (wait_for re-exported for tests)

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


@pytest.fixture
def start_service(zenoh_config_file, cell, tmp_path):
    """start_service("services.planner.service", "--sim-time", ...) -> Proc."""
    procs: list[Proc] = []

    def start(module: str, *args: str) -> Proc:
        name = module.replace(".", "_")
        cmd = [sys.executable, "-m", module, "--zenoh-config", str(zenoh_config_file), "--cell", cell, *args]
        env = {"MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "LP_NUM_THREADS": os.environ.get("LP_NUM_THREADS", "1")}
        p = Proc(cmd, tmp_path / f"{name}-{len(procs)}.log", env)
        procs.append(p)
        return p

    yield start
    for p in procs:
        p.stop()

