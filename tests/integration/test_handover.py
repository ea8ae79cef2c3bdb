"""The whole cell end to end in simulation, then its recording replays (issue 9's CI test).

Every service runs as its own process on the test's private zenoh port: sim, perception,
grasping, planner, control and the recorder, exactly as `handover demo` starts them.

`test_handover_succeeds_end_to_end` runs one short scenario (the banana held at 45 degrees, the
one the whole systematic suite succeeded on in every evaluation run since the fixes of 13 Dec,
in 2.9-7.7 s; a drop or a timeout gets one more try, a hand contact fails at once) and checks
that the robot takes the object without touching the hand, that data
flowed through every stage (clouds, grasps and motion commands carry the camera's source
stamp), and that the recording holds every channel and replays. `test_other_scenario_succeeds`
runs a harder one (the banana flat on the palm, HANDOVER_E2E_SCENARIO to choose another) only
with HANDOVER_E2E_SUCCESS=1: those succeed in some runs only (README, "Not done yet").
"""

from __future__ import annotations

import os
import time

import pytest

from common import messages as m
from common.launch import Stack
from common.recording import inspect, read_messages, replay
from tests.support import wait_for

SCENARIO = "systematic_banana_45"
SIM = ["--rtf", "0.5"]


def _logs(tmp_path) -> str:
    return "\n".join(f"--- {p.name}\n{p.read_text(errors='replace')[-2000:]}" for p in (tmp_path / "logs").glob("*.log"))


def _episode(bus, zenoh_config_file, tmp_path, scenario=SCENARIO, timeout_s=300):
    rec = tmp_path / "run.mcap"
    stack = Stack(bus, tmp_path, str(zenoh_config_file), record=rec, quiet=True, extra={"sim": SIM})
    try:
        res = stack.episode(scenario, seed=0, obj=None, timeout_s=timeout_s)
    finally:
        stack.close()
    return stack, res, rec


@pytest.mark.slow
def test_handover_succeeds_end_to_end(bus, zenoh_config_file, tmp_path):
    stack, res, rec = _episode(bus, zenoh_config_file, tmp_path)
    assert "hand_contact" not in res.flags, f"the robot touched the hand: {res}\n{_logs(tmp_path)}"
    if not res.success:
        # One more try on a drop or a timeout, never on a hand contact: single episodes flip
        # between runs of one seed (six processes share two cores, so timing differs), and this
        # one failed 1 of 7 local runs on 21 Dec (a drop after a 12 s approach).
        first, tmp_path = res, tmp_path / "retry"
        tmp_path.mkdir()
        stack, res, rec = _episode(bus, zenoh_config_file, tmp_path)
        assert "hand_contact" not in res.flags, f"the robot touched the hand: {res}\n{_logs(tmp_path)}"
        assert res.success, f"episode failed twice: {first}, then {res}\n{_logs(tmp_path)}"
    assert res.scenario == SCENARIO and res.object == "banana", _logs(tmp_path)
    assert res.success and not res.flags, f"episode failed: {res}\n{_logs(tmp_path)}"
    assert stack.latency_sim_ms, "no motion command carried a camera source stamp\n" + _logs(tmp_path)

    ins = inspect(rec)
    for suffix in ("clock", "camera/rgbd", "camera/body", "perception/clouds", "grasping/grasps",
                   "planner/command", "planner/status", "robot/state", "robot/command", "sim/episode",
                   "control/status"):
        assert bus.keys.key(suffix) in ins.channels, f"{suffix} missing from the recording\n" + _logs(tmp_path)
    grasps = [r.decode() for r in read_messages(rec, ["grasping/grasps"])]
    assert any(len(g.ids) for g in grasps), "grasping never published a grasp"
    assert all(g.header.source_stamp_ns for g in grasps)
    states = {r.decode().state for r in read_messages(rec, ["planner/status"])}
    assert "wait_home" in states and len(states) > 1, states
    events = [r.decode().event for r in read_messages(rec, ["sim/episode"])]
    assert events[0] == "start" and events[-1] == "end"

    clouds = bus.subscribe("perception/clouds", m.HandObjectClouds, queue=10_000)
    cmds = bus.subscribe("planner/command", m.MotionCommand, queue=10)
    time.sleep(0.3)
    n = replay(rec, bus, rate=8.0, keys=["clock", "perception/clouds"])
    assert n > 0
    assert wait_for(lambda: clouds.received == ins.channels[bus.keys.clouds].count, 15)
    assert cmds.received == 0  # replay never publishes what moves a robot unless told to


@pytest.mark.slow
@pytest.mark.skipif(os.environ.get("HANDOVER_E2E_SUCCESS") != "1",
                    reason="the harder scenarios succeed only in some runs; HANDOVER_E2E_SUCCESS=1 runs one")
def test_other_scenario_succeeds(bus, zenoh_config_file, tmp_path):
    scenario = os.environ.get("HANDOVER_E2E_SCENARIO", "systematic_banana_flat")
    stack, res, rec = _episode(bus, zenoh_config_file, tmp_path, scenario=scenario)
    assert res.success, f"episode failed: {res}\n{_logs(tmp_path)}"
    assert "hand_contact" not in res.flags
