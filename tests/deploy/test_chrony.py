"""deploy/chrony/: the camera and realtime machines follow the planning machine."""

from __future__ import annotations

import shutil
import subprocess

import pytest

from tests.deploy.support import DEPLOY

CHRONY = DEPLOY / "chrony"
KNOWN = {"pool", "server", "local", "allow", "hwtimestamp", "makestep", "rtcsync", "driftfile", "logdir", "log",
         "maxdistance"}


def directives(name: str) -> list[list[str]]:
    return [line.split() for line in (CHRONY / f"{name}.conf").read_text().splitlines()
            if line.strip() and not line.lstrip().startswith("#")]


@pytest.mark.parametrize("name", ["camera", "planning", "realtime"])
def test_only_known_directives(name):
    assert {d[0] for d in directives(name)} <= KNOWN


@pytest.mark.parametrize("name", ["camera", "realtime"])
def test_follows_the_planning_machine_only(name):
    servers = [d for d in directives(name) if d[0] in ("server", "pool")]
    assert [d[1] for d in servers] == ["handover-planning"]
    makestep = next(d for d in directives(name) if d[0] == "makestep")
    assert float(makestep[1]) <= 0.1 and int(makestep[2]) > 0  # no steps once the services run


def test_planning_machine_serves_time_without_upstream():
    d = directives("planning")
    assert any(x[:2] == ["local", "stratum"] for x in d)
    assert any(x[0] == "allow" for x in d)


@pytest.mark.parametrize("name", ["camera", "planning", "realtime"])
def test_chronyd_parses_it(name, tmp_path):
    if shutil.which("chronyd") is None:
        pytest.skip("chronyd is not installed here (apt install chrony)")
    r = subprocess.run(["chronyd", "-p", "-f", str(CHRONY / f"{name}.conf")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
