"""The supervisor behind `handover up` and `handover demo`: health, restart of a dead process, and
no second stack on a cell in use."""

from __future__ import annotations

import sys

import pytest

from common.bus import Bus
from common.launch import Stack, Supervisor, up_main
from tests.support import wait_for

DAEMON = """
import sys
from common.service import Service, run_service

class Idle(Service):
    name = "idle"

sys.exit(run_service(Idle, sys.argv[1:]))
"""


def test_supervisor_waits_for_health_and_restarts_a_killed_service(bus, zenoh_config_file, tmp_path):
    sup = Supervisor(bus, tmp_path, str(zenoh_config_file), quiet=True)
    try:
        proc = sup.add("idle", [sys.executable, "-c", DAEMON])
        assert sup.wait_healthy(["idle"], timeout=30) == []
        first_pid = proc.proc.pid
        proc.proc.kill()
        proc.proc.wait()
        sup.watch_once()
        assert proc.restarts == 1 and proc.proc.pid != first_pid
        assert any("died" in e and "restarting" in e for e in sup.events)
        assert sup.wait_healthy(["idle"], timeout=30) == []
        assert wait_for(lambda: "idle" in sup.rates_line() and "Hz" in sup.rates_line(), 10)
    finally:
        sup.close()
    assert not proc.alive()


def test_the_live_line_writes_plain_lines_on_change_into_a_log():
    import io

    from common.launch import LiveLine

    out = io.StringIO()  # not a terminal
    line = LiveLine(out)
    for t in range(5):
        line.show(f"t={t} task=approach", key="approach")
    line.show("t=5 task=grasp", key="grasp")
    line.say("[handover] done")
    assert out.getvalue().splitlines() == ["t=0 task=approach", "t=5 task=grasp", "[handover] done"]
    assert "\r" not in out.getvalue() and "\033" not in out.getvalue()


def test_a_second_stack_on_a_cell_in_use_is_refused(bus, zenoh_config_file, cell, tmp_path):
    # another process's planner holds its health token on this cell
    other = Bus.open(zenoh_config_file, cell)
    try:
        other.declare_health("planner")
        assert wait_for(lambda: "planner" in bus.live_services(timeout=0.5), 10)
        with pytest.raises(RuntimeError, match=r"already running on handover/.*planner.*--cell"):
            Stack(bus, tmp_path, str(zenoh_config_file))
    finally:
        other.close()
    # nothing was started
    assert not list(tmp_path.glob("logs/*.log"))


def test_up_refuses_to_start_a_service_already_running_on_the_cell(bus, zenoh_config_file, cell, tmp_path, capsys):
    other = Bus.open(zenoh_config_file, cell)
    try:
        other.declare_health("planner")
        assert wait_for(lambda: "planner" in bus.live_services(timeout=0.5), 10)
        rc = up_main(["--services", "planner", "--log-dir", str(tmp_path / "up"), "--duration", "1",
                      "--zenoh-config", str(zenoh_config_file), "--cell", cell])
    finally:
        other.close()
    assert rc == 1
    assert "already running" in capsys.readouterr().err
    assert not (tmp_path / "up").exists()  # nothing was started
