"""Real-arm backends against fake libfranka modules: the 1 kHz command stream within limits.

The fakes stand in for panda_py.libfranka (Panda, libfranka 0.9) and pylibfranka (FR3): they run
the backend's own callback / read-write loop at a simulated 1 kHz, track perfectly (q = last
command) and record every command. Between ticks they run the update side (RMPflow, safety) at
250 Hz the way the service thread would.
"""

import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest

from common import messages as m
from common.clock import Clock
from common.geometry import matrix_to_pose
from common.robot.limits import FR3, PANDA
from services.control.backends import BackendUnavailable, Fr3Backend, PandaBackend, backend_limits, make_backend
from services.control.controller import Controller
from services.control.trajectory import check_stream


ROOT = Path(__file__).resolve().parents[2]


class TickClock(Clock):
    def __init__(self):
        self.t = 10**9

    def now_ns(self):
        return self.t

    def sleep_until(self, t_ns, stop=None):
        self.t = max(self.t, t_ns)
        return True


class FakeArm:
    """What both fakes share: state, the recorded stream, the update side between ticks."""

    def __init__(self, q0, clock, script):
        self.q = np.array(q0, dtype=np.float64)
        self.dq = np.zeros(7)
        self.clock = clock
        self.script = script  # script(tick) runs between ticks (commands, update, stop)
        self.sent = [self.q.copy()]
        self.ticks = 0

    def state(self):
        return types.SimpleNamespace(q=self.q.tolist(), dq=self.dq.tolist(), q_d=self.q.tolist())

    def apply(self, q_cmd):
        q_cmd = np.asarray(q_cmd, dtype=np.float64)
        self.dq = (q_cmd - self.q) / 0.001
        self.q = q_cmd
        self.sent.append(q_cmd.copy())
        self.ticks += 1
        self.clock.t += 1_000_000
        self.script(self.ticks)


class _Duration:
    def __init__(self, s):
        self.s = s

    def to_sec(self):
        return self.s


class _JointPositions:
    def __init__(self, q):
        self.q = list(q)
        self.motion_finished = False


class _Gripper:
    def __init__(self, ip):
        self.width = 0.08

    def grasp(self, width, speed, force, eps_in, eps_out):
        self.width = max(width, 0.02)
        return True

    def move(self, width, speed):
        self.width = width
        return True

    def read_once(self):
        return types.SimpleNamespace(width=self.width, is_grasped=self.width < 0.07)


def fake_panda_module(arm_box):
    mod = types.ModuleType("panda_py.libfranka")

    class Robot:
        def __init__(self, ip, realtime_config=None):
            self.arm = arm_box["arm"]

        def automatic_error_recovery(self):
            pass

        def control_joint_position(self, callback, mode, limit_rate=True, cutoff=100.0):
            dt = 0.0  # libfranka's first call has a zero period
            for _ in range(200_000):
                cmd = callback(self.arm.state(), _Duration(dt))
                self.arm.apply(cmd.q)
                dt = 0.001
                if cmd.motion_finished:
                    return

        def stop(self):
            pass

    mod.Robot = Robot
    mod.Gripper = _Gripper
    mod.JointPositions = _JointPositions
    mod.ControllerMode = types.SimpleNamespace(kJointImpedance=0)
    mod.RealtimeConfig = types.SimpleNamespace(kEnforce=0, kIgnore=1)
    pkg = types.ModuleType("panda_py")
    pkg.libfranka = mod
    return pkg, mod


def fake_pylibfranka(arm_box):
    mod = types.ModuleType("pylibfranka")

    class Active:
        def __init__(self, arm):
            self.arm = arm
            self.first = True

        def readOnce(self):
            dt = 0.0 if self.first else 0.001
            self.first = False
            return self.arm.state(), _Duration(dt)

        def writeOnce(self, cmd):
            self.arm.apply(cmd.q)

    class Robot:
        def __init__(self, ip, realtime_config=None):
            self.arm = arm_box["arm"]

        def automatic_error_recovery(self):
            pass

        def start_joint_position_control(self, mode):
            return Active(self.arm)

        def stop(self):
            pass

    mod.Robot = Robot
    mod.Gripper = _Gripper
    mod.JointPositions = _JointPositions
    mod.ControllerMode = types.SimpleNamespace(JointImpedance=0, CartesianImpedance=1)
    return mod


def _drive(backend, limits, clock, arm_box, seconds_cmd=0.8, seconds_total=2.0):
    c = Controller(limits=limits, allow_resync=False)
    T = c.kin.fk(limits.q_home, "hand")
    T[:3, 3] += [0.15, 0.25, -0.1]
    pose = matrix_to_pose(T)

    def script(tick):
        now = clock.now_ns()
        if tick % 4 == 0:  # the 250 Hz update side
            if tick * 1e-3 < seconds_cmd and tick % 40 == 0:
                c.on_command(m.MotionCommand(header=m.Header(stamp_ns=now), mode="track_pose", target=pose,
                                             deadline_ns=now + 200_000_000), now)
            c.update(now)
        if tick * 1e-3 >= seconds_total:
            backend._stop.set()

    arm_box["arm"] = FakeArm(limits.q_home, clock, script)
    backend.start(c)
    backend._threads[0].join(timeout=60)
    assert not backend._threads[0].is_alive() and backend.error is None, backend.error
    state = backend.wait_state(1.0)
    backend.close()
    return arm_box["arm"], c, state


@pytest.mark.parametrize("name", ["panda", "fr3"])
def test_realtime_loop_command_stream_respects_the_robot_limits(monkeypatch, name):
    box = {}
    clock = TickClock()
    if name == "panda":
        pkg, mod = fake_panda_module(box)
        monkeypatch.setitem(sys.modules, "panda_py", pkg)
        monkeypatch.setitem(sys.modules, "panda_py.libfranka", mod)
        backend = PandaBackend("fake", clock)
        robot = PANDA
    else:
        monkeypatch.setitem(sys.modules, "pylibfranka", fake_pylibfranka(box))
        backend = Fr3Backend("fake", clock)
        robot = FR3
    switch = sys.getswitchinterval()
    try:
        arm, c, state = _drive(backend, backend.limits, clock, box)
    finally:
        sys.setswitchinterval(switch)
    sent = np.array(arm.sent)
    rep = check_stream(sent, 0.001, robot)  # every 1 ms command, against the robot's own limits
    assert rep.ok, rep
    assert np.max(np.abs(sent[-1] - sent[0])) > 0.1  # it moved
    assert np.allclose(sent[-1], sent[-2])  # and ended at rest (the watchdog stopped it)
    assert "command_timeout" in c.status_fields()["reason"]
    assert isinstance(state, m.RobotState) and state.q.shape == (7,)


def test_fr3_plans_with_its_own_limits():
    lim = backend_limits("fr3")
    assert np.allclose(lim.q_min, FR3.q_min) and np.all(lim.v_max < FR3.v_max)
    assert backend_limits("panda") is PANDA and backend_limits("sim") is PANDA


def test_missing_driver_says_what_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "panda_py", None)
    monkeypatch.setitem(sys.modules, "panda_py.libfranka", None)
    with pytest.raises(BackendUnavailable, match="panda-python"):
        make_backend("panda", bus=None, clock=TickClock())
    monkeypatch.setitem(sys.modules, "pylibfranka", None)
    with pytest.raises(BackendUnavailable, match="pylibfranka"):
        make_backend("fr3", bus=None, clock=TickClock())
    with pytest.raises(BackendUnavailable, match="choose sim, panda or fr3"):
        make_backend("ur5", bus=None, clock=TickClock())


def test_real_drivers_are_imported_only_when_chosen():
    out = subprocess.run([sys.executable, "-c", "import sys, services.control.service, services.control.backends; "
                          "print('panda_py' in sys.modules, 'pylibfranka' in sys.modules)"],
                         capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert out.stdout.split() == ["False", "False"], out.stderr
