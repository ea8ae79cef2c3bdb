"""Real zenoh sessions between real processes on loopback (issue 2, items 3, 4 and 8)."""

from __future__ import annotations

import json
import subprocess
import sys
import time

from common import messages as m
from common.clock import Rate, SimClock
from common.service import ServiceConfig, load_service_config
from tests.support import wait_for

PUBLISHER = """
import sys, time, numpy as np
from common.bus import Bus
from common import messages as m
bus = Bus.open(sys.argv[1], sys.argv[2])
bus.declare_health("talker")
pub = bus.publisher("robot/state", m.RobotState)
bad = bus.publisher("robot/command", m.JointCommand)
i = 0
while True:
    pub.put(m.RobotState(header=m.Header(stamp_ns=i, seq=i), q=np.full(7, i * 0.001), dq=np.zeros(7),
                         gripper_width=0.08, ee_pose=m.Pose(position=(0.3, 0, 0.5))))
    bad.put_bytes(b"not a message")
    i += 1
    time.sleep(0.01)
"""


def test_two_processes_exchange_messages_and_count_bad_ones(bus, zenoh_config_file, cell):
    sub = bus.subscribe("robot/state", m.RobotState, queue=1000)
    cmd = bus.subscribe("robot/command", m.JointCommand)
    proc = subprocess.Popen([sys.executable, "-c", PUBLISHER, str(zenoh_config_file), cell])
    try:
        assert wait_for(lambda: sub.received >= 20, 15), "no RobotState crossed between processes"
        msgs = sub.drain()
        seqs = [x.header.seq for x in msgs]
        assert seqs == sorted(seqs)
        assert msgs[-1].q[0] == msgs[-1].header.seq * 0.001
        assert wait_for(lambda: cmd.decode_errors >= 5, 5)
        assert cmd.latest() is None  # nothing bad got through
    finally:
        proc.kill()
        proc.wait()


def test_killed_service_leaves_health_within_two_seconds(bus, zenoh_config_file, cell):
    proc = subprocess.Popen([sys.executable, "-c", PUBLISHER, str(zenoh_config_file), cell])
    try:
        assert wait_for(lambda: "talker" in bus.live_services(), 15)
        proc.kill()
        t0 = time.monotonic()
        gone = wait_for(lambda: "talker" not in bus.live_services(timeout=0.3), 5, interval=0.1)
        assert gone and time.monotonic() - t0 < 2.0
    finally:
        proc.kill()
        proc.wait()


def test_health_cli_lists_live_services(bus, zenoh_config_file, cell):
    bus.declare_health("planner")
    out = subprocess.run([sys.executable, "-m", "common.cli", "health", "--json", "--cell", cell,
                          "--zenoh-config", str(zenoh_config_file), "--wait", "1.0"],
                         capture_output=True, text=True, timeout=30)
    assert "planner" in json.loads(out.stdout)


def test_sim_clock_follows_clock_messages():
    clock = SimClock()
    assert clock.now_ns() == 0 and not clock.started
    clock.feed(m.Clock(header=m.Header(stamp_ns=5_000_000), rtf=0.5))
    assert clock.now_ns() == 5_000_000 and clock.rtf == 0.5
    rate = Rate(clock, 100.0)  # next tick at 15 ms sim time

    import threading

    def advance():
        for t in range(6, 30):
            time.sleep(0.002)
            clock.feed(m.Clock(header=m.Header(stamp_ns=t * 1_000_000)))

    threading.Thread(target=advance).start()
    assert rate.sleep()
    assert clock.now_ns() >= 15_000_000


def test_a_clock_going_back_wakes_sleepers_and_restarts_the_rate():
    import threading

    clock = SimClock()
    clock.feed(m.Clock(header=m.Header(stamp_ns=60_000_000_000)))  # the end of a long episode
    rate = Rate(clock, 10.0)  # next tick at 60.1 s in the old timeline
    assert clock.epoch == 0

    def new_world():
        time.sleep(0.05)
        clock.feed(m.Clock(header=m.Header(stamp_ns=4_000_000)))  # a new world starts at 0

    threading.Thread(target=new_world).start()
    t0 = time.monotonic()
    assert rate.sleep()
    # woken by the jump back (not after the new timeline reaches 60 s), counted as a new epoch,
    # and the next tick is one period into the new timeline
    assert time.monotonic() - t0 < 5.0 and clock.epoch == 1
    assert rate._next == 4_000_000 + rate.period_ns


def test_service_config_precedence(tmp_path):
    f = tmp_path / "svc.toml"
    f.write_text('rate_hz = 5.0\ncell = "a"\n')
    cfg = load_service_config(ServiceConfig, f, ["rate_hz=7", "log_level=DEBUG"])
    assert cfg.rate_hz == 7 and cfg.cell == "a" and cfg.log_level == "DEBUG"
    import pytest
    from common.errors import ConfigError

    with pytest.raises(ConfigError, match="rate_hz"):
        load_service_config(ServiceConfig, None, ["rate_hz=-1"])
    with pytest.raises(ConfigError, match="unknown_key"):
        load_service_config(ServiceConfig, None, ["unknown_key=1"])
