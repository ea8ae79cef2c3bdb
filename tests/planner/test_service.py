"""handover-planner as a real process: inputs published over zenoh, commands and status back."""

from __future__ import annotations

import threading
import time

import numpy as np

from common import messages as m
from common.robot.kinematics import PandaKinematics
from tests.planner import scene
from tests.support import wait_for


class Feeder:
    """Publishes fresh robot state (200 Hz) and clouds + grasps (15 Hz) until stopped."""

    def __init__(self, bus, future_ns: int = 0):
        self.vision = threading.Event()  # cleared: state only, no more clouds and grasps
        self.vision.set()
        self.kin = PandaKinematics()
        self.q = np.asarray(self.kin.limits.q_home, float)
        self.pub_state = bus.publisher("robot/state", m.RobotState)
        self.pub_clouds = bus.publisher("perception/clouds", m.HandObjectClouds)
        self.pub_grasps = bus.publisher("grasping/grasps", m.GraspSet)
        self.future_ns = future_ns
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        k = 0
        while not self.stop.is_set():
            now = time.time_ns()
            self.pub_state.put(scene.robot_state(now, self.q, self.kin))
            if k % 13 == 0 and self.vision.is_set():
                self.pub_clouds.put(scene.clouds(now + self.future_ns))
                self.pub_grasps.put(scene.grasp_set(now + self.future_ns))
            k += 1
            time.sleep(0.005)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.thread.join(2)


def test_service_approaches_on_fresh_inputs(bus, start_service):
    commands = bus.subscribe("planner/command", m.MotionCommand, queue=500)
    status = bus.subscribe("planner/status", m.TaskStatus, queue=50)
    proc = start_service("services.planner.service", "--set", "rate_hz=15")
    with Feeder(bus):
        got = wait_for(lambda: [c for c in commands.drain() if c.mode == "track_pose"] or None, timeout=40)
        assert proc.alive(), proc.log()
        assert got, f"no approach command; log:\n{proc.log()}"
        cmd = got[-1]
        assert cmd.target is not None and cmd.obstacles is not None and len(cmd.obstacles) <= 500 + 200 + 200  # hand, object, forearm
        assert cmd.deadline_ns - cmd.header.stamp_ns == 200_000_000
        # commands keep coming every tick (the rate itself is measured in bench/planner.py)
        commands.drain()
        time.sleep(1.0)
        assert len(commands.drain()) >= 3
    states = [s.state for s in status.drain()]
    assert "approach" in states, states


def test_service_refuses_future_stamped_inputs(bus, start_service):
    commands = bus.subscribe("planner/command", m.MotionCommand, queue=500)
    metrics = bus.subscribe("metrics/planner", m.ServiceMetrics, queue=10)
    proc = start_service("services.planner.service")
    with Feeder(bus, future_ns=200_000_000):
        assert wait_for(lambda: len(commands.drain()) > 0 or None, timeout=40), proc.log()
        time.sleep(2.0)
        cmds = commands.drain()
        assert cmds and all(c.mode != "track_pose" for c in cmds)
        met = wait_for(lambda: metrics.latest() if metrics.latest() and metrics.latest().counters.get("future_clouds") else None,
                       timeout=5)
        assert met is not None, proc.log()
        assert met.future_stamp_max_ms >= 150


PRODUCERS = """
import sys, time
from common.bus import Bus
bus = Bus.open(sys.argv[1], sys.argv[2])
bus.declare_health("perception")
bus.declare_health("grasping")
while True:
    time.sleep(1)
"""


def test_a_dead_producer_stops_the_approach_before_its_inputs_age_out(bus, zenoh_config_file, cell, start_service):
    """Clouds and grasps from a process that died are stale at once: with a 30 s vision deadline,
    only the vanished health token of "perception" / "grasping" can stop this approach."""
    import subprocess
    import sys

    # The task state, not the command mode, tells why the arm holds: a busy machine can starve
    # the 200 Hz state feed past the 20 ms robot deadline ("hold_stale"), which is not this test.
    status = bus.subscribe("planner/status", m.TaskStatus, queue=200)
    producers = subprocess.Popen([sys.executable, "-c", PRODUCERS, str(zenoh_config_file), cell])
    try:
        assert wait_for(lambda: {"perception", "grasping"} <= set(bus.live_services()), 15)
        proc = start_service("services.planner.service", "--set", "rate_hz=15", "--set", "vision_deadline_s=30")
        with Feeder(bus) as feed:
            assert wait_for(lambda: [s for s in status.drain() if s.state == "approach"] or None, timeout=40), proc.log()
            feed.vision.clear()  # the producers fall silent...
            time.sleep(1.5)
            states = [s.state for s in status.drain()]
            assert "pause" not in states, states  # ...and their last inputs still count
            producers.kill()  # ...until they are seen to die
            producers.wait()
            paused = wait_for(lambda: [s for s in status.drain() if s.state == "pause"] or None, timeout=10)
            assert paused, proc.log()
            assert "gone" in proc.log()
    finally:
        producers.kill()
        producers.wait()
