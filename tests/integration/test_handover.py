"""One short scenario end to end in simulation, then its recording replays (issue 9's CI test).

Every service runs as its own process on the test's private zenoh port: sim, perception,
grasping, planner, control and the recorder, exactly as `handover demo` starts them.
"""

from __future__ import annotations

import time

import pytest

from common import messages as m
from common.launch import Stack
from common.recording import inspect, replay
from tests.support import wait_for

SCENARIO = "systematic_banana_flat"


@pytest.mark.slow
def test_one_handover_end_to_end_then_replay(bus, zenoh_config_file, tmp_path):
    rec = tmp_path / "run.mcap"
    stack = Stack(bus, tmp_path, str(zenoh_config_file), record=rec, quiet=True)
    try:
        res = stack.episode(SCENARIO, seed=0, obj=None, timeout_s=400)
    finally:
        stack.close()
    logs = {p.name: p.read_text(errors="replace")[-3000:] for p in (tmp_path / "logs").glob("*.log")}
    assert res.success, f"episode failed: {res}\n" + "\n".join(f"--- {k}\n{v}" for k, v in logs.items())
    assert res.time_s is not None and res.time_s > 0
    assert stack.latency_sim_ms, "no motion command carried a camera source stamp"

    ins = inspect(rec)
    for suffix in ("clock", "camera/rgbd", "camera/body", "perception/clouds", "grasping/grasps",
                   "planner/command", "planner/status", "robot/state", "robot/command", "sim/episode"):
        assert bus.keys.key(suffix) in ins.channels, f"{suffix} missing from the recording"

    clouds = bus.subscribe("perception/clouds", m.HandObjectClouds, queue=10_000)
    cmds = bus.subscribe("planner/command", m.MotionCommand, queue=10)
    time.sleep(0.3)
    n = replay(rec, bus, rate=4.0, keys=["clock", "perception/clouds"])
    assert n > 0
    assert wait_for(lambda: clouds.received == ins.channels[bus.keys.clouds].count, 10)
    assert cmds.received == 0  # replay never publishes what moves a robot unless told to
