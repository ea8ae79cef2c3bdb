"""handover-control as a real process over zenoh: a fake 250 Hz robot driver, commands, stops."""

import threading
import time

import numpy as np
import pytest

from common import messages as m
from common.geometry import matrix_to_pose
from common.robot.kinematics import PandaKinematics
from common.robot.limits import PANDA
from services.control import cli
from tests.support import wait_for


class FakeDriver:
    """The sim's robot driver, reduced: publishes robot/state at 250 Hz, tracks commands exactly.

    With ``sim_clock`` it keeps its own time as the sim does: every state is followed by a clock
    message of the same stamp, `new_world()` puts the arm back at home with the time at zero (the
    new world's first state going out before its clock, as the sim's do), and a setpoint more
    than 0.3 rad from the arm is refused as a jump and counted, as the sim's driver does. A
    command computed from a state of the old world and still in flight at the swap is dropped
    (counted in ``in_flight_old``): the sim's new world is a new process that never gets it.
    """

    MAX_JUMP_RAD = 0.3

    def __init__(self, bus, sim_clock: bool = False):
        self.bus = bus
        self.kin = PandaKinematics()
        self.q = np.array(PANDA.q_home)
        self.dq = np.zeros(7)
        self.commands: list[m.JointCommand] = []
        self.jumps: list[m.JointCommand] = []
        self.in_flight_old = 0
        self.sim_clock = sim_clock
        self.t_ns = 1_000_000_000
        self.lock = threading.Lock()
        bus.subscribe("robot/command", m.JointCommand, queue=1, on_message=self._on_cmd)
        self.pub = bus.publisher("robot/state", m.RobotState)
        self.clock_pub = bus.publisher("clock", m.Clock) if sim_clock else None
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _on_cmd(self, cmd):
        with self.lock:
            src = cmd.header.source_stamp_ns
            if self.sim_clock and src is not None and src > self.t_ns:
                # computed from a state of the world before new_world(), in flight at the swap:
                # the sim's new world is a new process, which never receives those
                self.in_flight_old += 1
                return
            self.commands.append(cmd)
            if self.sim_clock and np.max(np.abs(np.asarray(cmd.q) - self.q)) > self.MAX_JUMP_RAD:
                self.jumps.append(cmd)
                return
            self.q = np.array(cmd.q)
            self.dq = np.array(cmd.dq)

    def now_ns(self) -> int:
        with self.lock:
            return self.t_ns if self.sim_clock else time.time_ns()

    def new_world(self) -> None:
        with self.lock:
            self.q = np.array(PANDA.q_home)
            self.dq = np.zeros(7)
            self.t_ns = 4_000_000

    def _run(self):
        seq = 0
        nxt = time.monotonic()
        while not self.stop.is_set():
            with self.lock:
                q, dq = self.q.copy(), self.dq.copy()
                stamp = self.t_ns if self.sim_clock else time.time_ns()
                self.t_ns += 4_000_000
            self.pub.put(m.RobotState(header=m.Header(stamp_ns=stamp, seq=seq), q=q, dq=dq,
                                      gripper_width=0.08, ee_pose=matrix_to_pose(self.kin.fk(q, "tcp"))))
            if self.clock_pub is not None:
                time.sleep(0.001)  # the state goes out first, as the sim's new world's does
                self.clock_pub.put(m.Clock(header=m.Header(stamp_ns=stamp, seq=seq)))
            seq += 1
            nxt += 0.004
            time.sleep(max(0.0, nxt - time.monotonic()))

    def close(self):
        self.stop.set()
        self.thread.join(2)


@pytest.fixture
def driver(bus):
    d = FakeDriver(bus)
    yield d
    d.close()


def test_service_moves_on_commands_and_stops_when_they_stop(bus, driver, start_service):
    statuses = bus.subscribe("control/status", m.ControlStatus, queue=64)
    cmd_pub = bus.publisher("planner/command", m.MotionCommand)
    estop_pub = bus.publisher("control/estop", m.Estop)
    proc = start_service("services.control.service")
    assert wait_for(lambda: statuses.latest() is not None, 30), proc.log()
    T = driver.kin.fk(PANDA.q_home, "hand")
    T[:3, 3] += [0.1, 0.2, -0.1]
    pose = matrix_to_pose(T)

    def send(seconds):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            now = time.time_ns()
            cmd_pub.put(m.MotionCommand(header=m.Header(stamp_ns=now), mode="track_pose", target=pose,
                                        deadline_ns=now + 200_000_000))
            time.sleep(0.1)

    send(1.5)
    with driver.lock:
        n_moving = len(driver.commands)
        q_moved = driver.q.copy()
    assert n_moving > 100, proc.log()  # about one JointCommand per state
    assert np.max(np.abs(q_moved - PANDA.q_home)) > 0.05
    assert wait_for(lambda: any(s.state == "moving" for s in statuses.drain()), 15)
    # commands stop: the watchdog brakes the arm to standstill and says why
    # (on a loaded machine the fake driver's states can lag past 20 ms too: then it says state_stale)
    assert wait_for(lambda: (s := statuses.latest()) and s.state == "stopped"
                    and ("command_timeout" in s.reason or "state_stale" in s.reason), 15), proc.log()
    with driver.lock:
        assert np.allclose(driver.dq, 0.0)
    # the stream the driver got stayed within the limits (every command, at its own period)
    with driver.lock:
        qs = np.array([c.q for c in driver.commands])
    steps = np.abs(np.diff(qs, axis=0))
    assert np.all(steps <= PANDA.v_max * 0.004 * 3 + 1e-9)  # no jump beyond three periods at full speed
    # estop: engaged, it is reported, and commands do not move the arm
    estop_pub.put(m.Estop(header=m.Header(stamp_ns=time.time_ns()), engage=True, reason="test"))
    assert wait_for(lambda: (s := statuses.latest()) and s.state == "estop", 15), proc.log()
    with driver.lock:
        q_before = driver.q.copy()
    send(0.5)
    with driver.lock:
        assert np.allclose(driver.q, q_before)
    # bad commands are refused and counted
    now = time.time_ns()
    cmd_pub.put(m.MotionCommand(header=m.Header(stamp_ns=now), mode="track_pose",
                                target=m.Pose(position=(3.0, 0.0, 0.5)), deadline_ns=now + 200_000_000))
    assert wait_for(lambda: (s := statuses.latest()) and s.rejected >= 1, 15), proc.log()
    assert proc.alive()


def test_estop_cli_sends_an_estop(bus, zenoh_config_file, cell):
    sub = bus.subscribe("control/estop", m.Estop, queue=16)
    assert cli.estop_main(["--cell", cell, "--zenoh-config", str(zenoh_config_file), "--reason", "cli test"]) == 0
    got = wait_for(lambda: sub.drain(), 3)
    assert got and got[0].engage and got[0].reason == "cli test"
    assert cli.main(["estop", "--release", "--cell", cell, "--zenoh-config", str(zenoh_config_file)]) == 0
    got = wait_for(lambda: sub.drain(), 3)
    assert got and not got[0].engage


FAKE_PLANNER = """
import sys, time
from common.bus import Bus
bus = Bus.open(sys.argv[1], sys.argv[2])
bus.declare_health("planner")
while True:
    time.sleep(1)
"""


def test_a_dead_planner_brakes_the_arm_before_the_command_watchdog(bus, driver, zenoh_config_file, cell, start_service):
    """With a 30 s command watchdog only the planner's vanished health token can stop the arm."""
    import subprocess
    import sys

    statuses = bus.subscribe("control/status", m.ControlStatus, queue=64)
    cmd_pub = bus.publisher("planner/command", m.MotionCommand)
    planner = subprocess.Popen([sys.executable, "-c", FAKE_PLANNER, str(zenoh_config_file), cell])
    try:
        assert wait_for(lambda: "planner" in bus.live_services(), 15)
        proc = start_service("services.control.service", "--set", "safety.command_timeout_s=30")
        assert wait_for(lambda: statuses.latest() is not None, 30), proc.log()
        T = driver.kin.fk(PANDA.q_home, "hand")
        T[:3, 3] += [0.15, 0.25, -0.15]
        now = time.time_ns()
        cmd_pub.put(m.MotionCommand(header=m.Header(stamp_ns=now), mode="track_pose", target=matrix_to_pose(T),
                                    deadline_ns=now + 200_000_000))
        assert wait_for(lambda: any(s.state == "moving" for s in statuses.drain()), 15), proc.log()
        planner.kill()
        planner.wait()
        assert wait_for(lambda: (s := statuses.latest()) and s.state == "stopped" and "planner" in s.reason, 15), \
            proc.log()
    finally:
        planner.kill()
        planner.wait()


def test_a_new_sim_world_gets_no_setpoint_from_the_old_one(bus, start_service):
    """The sim resets the arm to home with its time at zero and sends that state before its
    clock: control must start over from it, never step the old world's trajectory into it."""
    driver = FakeDriver(bus, sim_clock=True)
    try:
        statuses = bus.subscribe("control/status", m.ControlStatus, queue=64)
        cmd_pub = bus.publisher("planner/command", m.MotionCommand)
        proc = start_service("services.control.service", "--sim-time")
        assert wait_for(lambda: statuses.latest() is not None, 30), proc.log()
        T = driver.kin.fk(PANDA.q_home, "hand")
        T[:3, 3] += [0.15, 0.25, -0.15]
        end = time.monotonic() + 2.0
        while time.monotonic() < end:
            now = driver.now_ns()
            cmd_pub.put(m.MotionCommand(header=m.Header(stamp_ns=now), mode="track_pose", target=matrix_to_pose(T),
                                        deadline_ns=now + 200_000_000))
            time.sleep(0.05)
        with driver.lock:
            moved = float(np.max(np.abs(driver.q - PANDA.q_home)))
        assert moved > 0.3, proc.log()  # far enough that the old trajectory's setpoint is a jump
        driver.new_world()
        n_at_reset = len(driver.commands)
        assert wait_for(lambda: len(driver.commands) > n_at_reset + 100, 15), proc.log()
        with driver.lock:
            after = driver.commands[n_at_reset:]
            jumps = list(driver.jumps)
            q_now = driver.q.copy()
        assert not jumps, f"{len(jumps)} setpoint(s) of the old world refused as jumps"
        assert max(float(np.max(np.abs(np.asarray(c.q) - PANDA.q_home))) for c in after) < 0.05
        assert np.allclose(q_now, PANDA.q_home, atol=0.05)
        assert proc.alive()
    finally:
        driver.close()


def test_an_engaged_estop_outlives_a_new_sim_world(bus, start_service):
    """Control restarts its controller on a new sim world; an e-stop engaged before it must
    still hold the new world's arm until it is released."""
    driver = FakeDriver(bus, sim_clock=True)
    try:
        statuses = bus.subscribe("control/status", m.ControlStatus, queue=64)
        cmd_pub = bus.publisher("planner/command", m.MotionCommand)
        estop_pub = bus.publisher("control/estop", m.Estop)
        proc = start_service("services.control.service", "--sim-time")
        assert wait_for(lambda: statuses.latest() is not None, 30), proc.log()
        T = driver.kin.fk(PANDA.q_home, "hand")
        T[:3, 3] += [0.15, 0.25, -0.15]

        def send(seconds):
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                now = driver.now_ns()
                cmd_pub.put(m.MotionCommand(header=m.Header(stamp_ns=now), mode="track_pose",
                                            target=matrix_to_pose(T), deadline_ns=now + 200_000_000))
                time.sleep(0.05)

        estop_pub.put(m.Estop(header=m.Header(stamp_ns=driver.now_ns()), engage=True, reason="test"))
        assert wait_for(lambda: (s := statuses.latest()) and s.state == "estop", 15), proc.log()
        driver.new_world()
        send(1.5)
        with driver.lock:
            still = float(np.max(np.abs(driver.q - PANDA.q_home)))
        assert still < 1e-3, proc.log()  # fresh commands in the new world did not move it
        assert wait_for(lambda: (s := statuses.latest()) and s.state == "estop", 15), proc.log()
        estop_pub.put(m.Estop(header=m.Header(stamp_ns=driver.now_ns()), engage=False, reason="test"))
        send(1.5)
        with driver.lock:
            moved = float(np.max(np.abs(driver.q - PANDA.q_home)))
        assert moved > 0.05, proc.log()  # released: a fresh command moves it again
        assert proc.alive()
    finally:
        driver.close()
