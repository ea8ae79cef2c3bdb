"""deploy/systemd/: one unit per service, the recorder and the router, as the issue asks."""

from __future__ import annotations

import re
import shutil
import subprocess
import tomllib

import pytest

from tests.deploy.static import console_scripts, etc_file, etc_paths, handover_subcommands, read_unit, values
from tests.deploy.support import DEPLOY, ROOT

UNITS = DEPLOY / "systemd"
SERVICES = ["handover-perception", "handover-grasping", "handover-planner", "handover-control",
            "handover-recorder", "handover-router"]
MACHINE = {"handover-perception": ["camera"], "handover-grasping": ["camera"], "handover-planner": ["planning"],
           "handover-recorder": ["planning"], "handover-control": ["realtime"],
           "handover-router": ["camera", "planning", "realtime"]}
VENV_BIN = "/opt/handover/venv/bin/"


@pytest.mark.parametrize("name", SERVICES)
def test_unit_restarts_stops_on_sigint_waits_for_network_runs_unprivileged(name):
    u = read_unit(UNITS / f"{name}.service")
    assert values(u, "Service", "Restart") == ["on-failure"]
    assert values(u, "Service", "KillSignal") == ["SIGINT"]
    after = " ".join(values(u, "Unit", "After")).split()
    assert "network-online.target" in after and "network-online.target" in " ".join(values(u, "Unit", "Wants"))
    assert values(u, "Service", "User") == ["handover"] and values(u, "Service", "Group") == ["handover"]
    assert len(values(u, "Service", "RestartSec")) == 1
    if name != "handover-router":
        assert "handover-router.service" in after  # the local router is the way onto the bus


@pytest.mark.parametrize("name", SERVICES)
def test_unit_runs_a_real_command_with_configs_that_exist(name):
    u = read_unit(UNITS / f"{name}.service")
    (cmd,) = values(u, "Service", "ExecStart")
    progs = re.findall(re.escape(VENV_BIN) + r"([\w-]+)", cmd)
    assert progs, f"{name}: ExecStart does not run a program from {VENV_BIN}"
    for prog in progs:
        assert prog in console_scripts(), f"{name}: {prog} is not a console script of pyproject.toml"
    if progs == ["handover"]:
        sub = cmd.split(VENV_BIN + "handover", 1)[1].split()[0]
        assert sub in handover_subcommands()
    paths = etc_paths(cmd)
    assert paths, f"{name}: no config passed"
    for machine in MACHINE[name]:
        for p in paths:
            assert etc_file(p, machine).is_file(), f"{name} on {machine}: {p} has no source in deploy/"


def test_control_is_realtime():
    u = read_unit(UNITS / "handover-control.service")
    assert values(u, "Service", "CPUSchedulingPolicy") == ["fifo"]
    assert 1 <= int(values(u, "Service", "CPUSchedulingPriority")[0]) <= 99
    assert values(u, "Service", "CPUAffinity")[0].split()
    assert values(u, "Service", "LimitMEMLOCK") == ["infinity"]
    assert int(values(u, "Service", "LimitRTPRIO")[0]) >= int(values(u, "Service", "CPUSchedulingPriority")[0])


def test_the_dedicated_user_is_declared():
    lines = [x.split() for x in (UNITS / "handover-sysusers.conf").read_text().splitlines()
             if x.strip() and not x.startswith("#")]
    assert ["u", "handover"] == lines[0][:2]


@pytest.mark.parametrize("toml", sorted((DEPLOY / "etc").glob("*.toml")), ids=lambda p: p.name)
def test_service_tomls_are_valid_configs_of_their_service(toml):
    import importlib

    service = toml.stem
    mod = importlib.import_module(f"services.{service}.config")
    model = next(getattr(mod, n) for n in dir(mod) if n.lower() == f"{service}config")
    cfg = model(**tomllib.loads(toml.read_text()))
    machine = {"perception": "camera", "grasping": "camera", "planner": "planning", "control": "realtime"}[service]
    assert etc_file(cfg.zenoh_config, machine).is_file()


def test_systemd_analyze_verify(tmp_path):
    """`systemd-analyze verify`, with the venv's programs stubbed (they install on the machines)."""
    if shutil.which("systemd-analyze") is None:
        pytest.skip("systemd-analyze is not installed here (apt install systemd)")
    stubs = tmp_path / "bin"
    stubs.mkdir()
    for prog in console_scripts():
        (stubs / prog).write_text("#!/bin/sh\n")
        (stubs / prog).chmod(0o755)
    units = []
    for src in [*UNITS.glob("*.service"), *UNITS.glob("*.target")]:
        dst = tmp_path / src.name
        dst.write_text(src.read_text().replace(VENV_BIN, f"{stubs}/"))
        units.append(str(dst))
    r = subprocess.run(["systemd-analyze", "verify", *units], cwd=ROOT, capture_output=True, text=True)
    if r.returncode != 0 and "Failed to" in r.stderr and "bus" in r.stderr.lower():
        pytest.skip(f"systemd-analyze cannot run here: {r.stderr.strip()[:200]}")
    assert r.returncode == 0 and r.stderr.strip() == "", r.stderr
