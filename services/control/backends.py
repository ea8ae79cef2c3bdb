"""Robot backends of control: who owns the arm, behind one small abstract class.

- `SimBusBackend`: the arm is the sim's (services/sim) robot driver on the bus. Control reads
  m.RobotState on robot/state, paces itself on it (one state -> one tick -> one m.JointCommand on
  robot/command) and sends m.GripperCommand on robot/gripper. The sim holds the arm when commands
  stop for 50 ms, so a dead control process cannot leave it moving.
- `PandaBackend` (Franka Emika Panda / FER, through PyPI ``panda-python``) and `Fr3Backend`
  (Franka Research 3, through PyPI ``pylibfranka``): the arm is driven from this process. libfranka
  runs its 1 kHz loop and calls back here; the callback does only interpolation (`Controller.step`,
  one ruckig step toward the latest RMPflow reference) and hands the measured state to the service,
  which publishes robot/state and runs RMPflow at its own rate on its own thread.

libfranka versions: the Panda (FER) speaks libfranka <= 0.9.x; the FR3 needs >= 0.10. The
``panda-python`` 1.1.1 wheel on PyPI bundles libfranka 0.9.2 (its wheel carries
``libfranka.so.0.9.2``; its README lists 0.9.2 for FER system >= 4.2.1, 0.8.0 for >= 4.0.0 and
0.7.1 for >= 3.0.0, as separate downloads), which is right for the Panda; ``pylibfranka`` 0.21.3
is libfranka 0.21.3 for the FR3. Each backend plans with its own robot's limits
(common/robot/limits.py PANDA / FR3). The FR3 additionally lowers its velocity limits near the
joint limits; `backend_limits('fr3')` scales velocity to 0.8 of the published figure to stay clear of that.

Real drivers are imported only when chosen; a missing one raises `BackendUnavailable` saying what
to install. What runs on hardware only is kept to the connection and the translation of libfranka's
types; the callback (`RealtimeLoop.tick`) is the same code the tests drive with a fake 1 kHz arm.

Threads: libfranka calls back on its own thread while RMPflow runs on the service's, both in
Python. The interpreter's default 5 ms GIL switch interval would let the RMPflow thread hold up a
1 ms callback, so real backends lower it (`sys.setswitchinterval`) before starting the loop.
"""

from __future__ import annotations

import dataclasses
import importlib
import logging
import queue
import sys
import threading
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Callable

import numpy as np

from common import messages as m
from common.bus import Bus
from common.clock import Clock
from common.errors import HandoverError
from common.geometry import matrix_to_pose
from common.robot.kinematics import PandaKinematics
from common.robot.limits import FR3, PANDA, JointLimits
from services.control.controller import Controller, GripperRequest
from services.control.trajectory import Setpoint

log = logging.getLogger(__name__)

__all__ = ["BackendUnavailable", "RobotBackend", "SimBusBackend", "RawState", "RealtimeLoop", "to_message", "FrankaBackend",
           "PandaBackend", "Fr3Backend", "make_backend", "backend_limits"]


FR3_VELOCITY_SCALE = 0.8


class BackendUnavailable(HandoverError):
    """The chosen robot backend cannot be used here (driver not installed, robot unreachable)."""


def backend_limits(name: str) -> JointLimits:
    """The joint limits a backend plans with."""
    if name in ("sim", "panda"):
        return PANDA
    if name == "fr3":
        # Margin for the FR3's position-dependent velocity limits (libfranka >= 0.10 lowers the
        # limit near the joint range ends; 0.8 of the published figure stays under it).
        return dataclasses.replace(FR3, v_max=FR3.v_max * FR3_VELOCITY_SCALE)
    raise BackendUnavailable(f"unknown robot backend {name!r}; choose sim, panda or fr3")


class RobotBackend(ABC):
    """One robot arm with its gripper, as control sees it."""

    name: str = "robot"
    realtime: bool = False  # True: the backend runs the interpolation loop itself (1 kHz)

    def __init__(self, limits: JointLimits):
        self.limits = limits

    @abstractmethod
    def start(self, controller: Controller) -> None:
        """Connect; realtime backends start their control loop driving `controller.step`."""

    @abstractmethod
    def wait_state(self, timeout: float) -> m.RobotState | None:
        """The next new robot state, or None after `timeout` seconds without one."""

    def send(self, sp: Setpoint, source_stamp_ns: int | None = None) -> None:
        """Send one joint setpoint (non-realtime backends; realtime ones send from their loop)."""

    @abstractmethod
    def gripper(self, req: GripperRequest) -> None:
        """Start a gripper motion; never blocks the caller."""

    @abstractmethod
    def close(self) -> None:
        """Stop the loop and disconnect."""


# ------------------------------------------------------------------------------------- sim

class SimBusBackend(RobotBackend):
    """The sim's robot driver over the bus."""

    name = "sim"
    realtime = False

    def __init__(self, bus: Bus, clock: Clock, limits: JointLimits = PANDA):
        super().__init__(limits)
        self.bus = bus
        self.clock = clock
        self._seq = 0
        self._gseq = 0

    def start(self, controller: Controller) -> None:
        self._state = self.bus.subscribe("robot/state", m.RobotState, queue=1)
        self._cmd = self.bus.publisher("robot/command", m.JointCommand)
        self._grip = self.bus.publisher("robot/gripper", m.GripperCommand)

    def wait_state(self, timeout: float) -> m.RobotState | None:
        return self._state.wait(timeout)

    def send(self, sp: Setpoint, source_stamp_ns: int | None = None) -> None:
        hdr = m.Header(stamp_ns=self.clock.now_ns(), seq=self._seq, source_stamp_ns=source_stamp_ns)
        self._seq += 1
        self._cmd.put(m.JointCommand(header=hdr, q=np.asarray(sp.q, dtype=np.float64),
                                     dq=np.asarray(sp.dq, dtype=np.float64),
                                     ddq=np.asarray(sp.ddq, dtype=np.float64)))

    def gripper(self, req: GripperRequest) -> None:
        hdr = m.Header(stamp_ns=self.clock.now_ns(), seq=self._gseq)
        self._gseq += 1
        self._grip.put(m.GripperCommand(header=hdr, action=req.action, width=min(req.width, 0.08),
                                        speed=req.speed, force=req.force))

    def close(self) -> None:
        """Nothing to release: the bus belongs to the service, which closes it."""


# ------------------------------------------------------------------------------------- real arms

@dataclass(frozen=True)
class RawState:
    """A measured state as the 1 kHz thread hands it over (the RobotState is built elsewhere)."""

    q: np.ndarray
    dq: np.ndarray
    stamp_ns: int
    seq: int
    gripper_width: float
    grasped: bool


class RealtimeLoop:
    """The body of a real arm's 1 kHz callback: measured state in, commanded positions out.

    Only interpolation runs here (`Controller.step`); the measured state goes to the controller
    (the update side reads it) and, every `publish_every` ticks, to `on_sample` as a `RawState`:
    building and validating an m.RobotState (with its FK) costs more than the whole ruckig step,
    so that happens on the service thread (`to_message`). `tick` is what libfranka's callback
    calls; tests call it from a fake 1 kHz arm.
    """

    def __init__(self, controller: Controller, clock: Clock, publish_every: int = 4,
                 on_sample: Callable[[RawState], None] | None = None):
        self.controller = controller
        self.clock = clock
        self.publish_every = max(1, publish_every)
        self.on_sample = on_sample
        self.ticks = 0
        self.gripper_width = 0.08
        self.grasped = False
        self.last_setpoint: Setpoint | None = None

    def anchor(self, q_d: np.ndarray) -> None:
        """At the start of a libfranka motion: commands must begin at the robot's own q_d."""
        self.controller.anchor(q_d)

    def tick(self, q: np.ndarray, dq: np.ndarray, dt: float) -> np.ndarray:
        now = self.clock.now_ns()
        c = self.controller
        c.on_state(q, dq, now, self.gripper_width, self.grasped)
        sp = c.step(dt)
        self.last_setpoint = sp
        self.ticks += 1
        if self.on_sample is not None and self.ticks % self.publish_every == 0:
            self.on_sample(RawState(np.array(q, dtype=np.float64), np.array(dq, dtype=np.float64), now,
                                    self.ticks, self.gripper_width, self.grasped))
        return sp.q


def to_message(raw: RawState, kin: PandaKinematics) -> m.RobotState:
    """The robot/state message of a measured state (tcp pose by forward kinematics)."""
    return m.RobotState(header=m.Header(stamp_ns=raw.stamp_ns, seq=raw.seq), q=raw.q, dq=raw.dq,
                        gripper_width=min(max(raw.gripper_width, 0.0), 0.1), grasped=raw.grasped,
                        ee_pose=matrix_to_pose(kin.fk(raw.q, "tcp")))


class FrankaBackend(RobotBackend):
    """Common part of the Panda and FR3 backends: state hand-off, gripper worker, the loop thread."""

    realtime = True
    module = ""
    install_hint = ""

    def __init__(self, robot_ip: str, clock: Clock, limits: JointLimits, publish_hz: float = 250.0,
                 on_state: Callable[[m.RobotState], None] | None = None):
        super().__init__(limits)
        self.robot_ip = robot_ip
        self.clock = clock
        self.publish_every = max(1, int(round(1000.0 / publish_hz)))
        self._on_state_extra = on_state
        self._states: queue.Queue[RawState] = queue.Queue(maxsize=1)
        self._kin = PandaKinematics(limits=limits)  # for robot/state's tcp pose, service thread
        self._grip_q: queue.Queue[GripperRequest | None] = queue.Queue()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.loop: RealtimeLoop | None = None
        self.error: BaseException | None = None
        self.lib = self._import()

    def _import(self):
        try:
            return importlib.import_module(self.module)
        except ImportError as exc:
            raise BackendUnavailable(f"the {self.name} backend needs the Python package '{self.module}' "
                                     f"({exc}); {self.install_hint}") from None

    def _publish(self, raw: RawState) -> None:
        # Runs on the realtime thread: never block it; the service takes the newest state.
        try:
            self._states.get_nowait()
        except queue.Empty:
            pass
        try:
            self._states.put_nowait(raw)
        except queue.Full:
            pass

    def wait_state(self, timeout: float) -> m.RobotState | None:
        try:
            raw = self._states.get(timeout=timeout) if timeout > 0 else self._states.get_nowait()
        except queue.Empty:
            return None
        msg = to_message(raw, self._kin)
        if self._on_state_extra is not None:
            self._on_state_extra(msg)
        return msg

    def start(self, controller: Controller) -> None:
        self.loop = RealtimeLoop(controller, self.clock, self.publish_every, self._publish)
        sys.setswitchinterval(0.0002)  # see the module docstring: keep the 1 kHz callback on time
        self._connect()
        for target, name in ((self._run_loop, f"{self.name}-1khz"), (self._gripper_worker, f"{self.name}-gripper")):
            th = threading.Thread(target=target, name=name, daemon=True)
            th.start()
            self._threads.append(th)

    def _run_loop(self) -> None:
        try:
            self._control()
        except BaseException as exc:  # libfranka reflexes and network errors end the motion
            self.error = exc
            log.error("%s control loop ended: %s", self.name, exc)

    def gripper(self, req: GripperRequest) -> None:
        self._grip_q.put(req)

    def _gripper_worker(self) -> None:
        while not self._stop.is_set():
            try:
                req = self._grip_q.get(timeout=0.1)
            except queue.Empty:
                req = None
            try:
                if req is not None:
                    if req.action == "grasp":
                        self._gripper.grasp(req.width, req.speed, req.force, 0.08, 0.08)
                    else:
                        self._gripper.move(req.width, req.speed)
                gs = self._gripper.read_once()
                if self.loop is not None:
                    self.loop.gripper_width = float(gs.width)
                    self.loop.grasped = bool(gs.is_grasped)
            except Exception as exc:  # a failed grasp is reported through the width; keep going
                log.warning("%s gripper: %s", self.name, exc)

    def close(self) -> None:
        self._stop.set()
        self._disconnect()
        for th in self._threads:
            th.join(timeout=2.0)

    # hardware-only parts, kept small
    def _connect(self) -> None: ...
    def _control(self) -> None: ...
    def _disconnect(self) -> None: ...


class PandaBackend(FrankaBackend):
    """Franka Emika Panda (FER) through panda-python's libfranka 0.9.2 bindings."""

    name = "panda"
    module = "panda_py.libfranka"
    install_hint = ("pip install panda-python (its PyPI wheel bundles libfranka 0.9.2, for Panda system "
                    "versions >= 4.2.1; older systems need the libfranka 0.8.0 / 0.7.1 wheels from its releases)")

    def __init__(self, robot_ip: str, clock: Clock, publish_hz: float = 250.0, on_state=None):
        super().__init__(robot_ip, clock, PANDA, publish_hz, on_state)

    def _connect(self) -> None:
        lf = self.lib
        try:
            self._robot = lf.Robot(self.robot_ip, lf.RealtimeConfig.kEnforce)
            self._gripper = lf.Gripper(self.robot_ip)
        except Exception as exc:
            raise BackendUnavailable(f"cannot connect to the Panda at {self.robot_ip}: {exc}; check the "
                                     "address, that FCI is enabled in Desk and the brakes are open") from None
        self._robot.automatic_error_recovery()

    def _control(self) -> None:
        lf = self.lib
        loop = self.loop
        first = [True]

        def callback(state, duration):
            if first[0]:
                loop.anchor(state.q_d)
                first[0] = False
            q = loop.tick(np.asarray(state.q), np.asarray(state.dq), duration.to_sec())
            cmd = lf.JointPositions(q.tolist())
            if self._stop.is_set() and loop.controller.interp.at_rest():
                cmd.motion_finished = True
            return cmd

        # libfranka's own rate limiter stays on as a second line; our stream is within limits.
        self._robot.control_joint_position(callback, lf.ControllerMode.kJointImpedance, True)

    def _disconnect(self) -> None:
        robot = getattr(self, "_robot", None)
        if robot is not None:
            try:
                robot.stop()
            except Exception:
                pass


class Fr3Backend(FrankaBackend):
    """Franka Research 3 through pylibfranka (libfranka >= 0.10)."""

    name = "fr3"
    module = "pylibfranka"
    install_hint = "pip install pylibfranka (libfranka >= 0.10, for the FR3; a Panda needs panda-python)"

    def __init__(self, robot_ip: str, clock: Clock, publish_hz: float = 250.0, on_state=None):
        super().__init__(robot_ip, clock, backend_limits("fr3"), publish_hz, on_state)

    def _connect(self) -> None:
        lf = self.lib
        try:
            self._robot = lf.Robot(self.robot_ip)
            self._gripper = lf.Gripper(self.robot_ip)
        except Exception as exc:
            raise BackendUnavailable(f"cannot connect to the FR3 at {self.robot_ip}: {exc}; check the "
                                     "address, that FCI is enabled in Desk and the joints are unlocked") from None
        self._robot.automatic_error_recovery()

    def _control(self) -> None:
        lf = self.lib
        loop = self.loop
        active = self._robot.start_joint_position_control(lf.ControllerMode.JointImpedance)
        state, duration = active.readOnce()
        loop.anchor(state.q_d)
        while True:
            state, duration = active.readOnce()
            q = loop.tick(np.asarray(state.q), np.asarray(state.dq), duration.to_sec())
            cmd = lf.JointPositions(q.tolist())
            done = self._stop.is_set() and loop.controller.interp.at_rest()
            if done:
                cmd.motion_finished = True
            active.writeOnce(cmd)
            if done:
                return

    def _disconnect(self) -> None:
        robot = getattr(self, "_robot", None)
        if robot is not None:
            try:
                robot.stop()
            except Exception:
                pass


def make_backend(name: str, bus: Bus, clock: Clock, robot_ip: str = "172.16.0.2",
                 publish_hz: float = 250.0, on_state=None) -> RobotBackend:
    """The backend called `name`; real drivers are imported only here, only when chosen."""
    if name == "sim":
        return SimBusBackend(bus, clock)
    if name == "panda":
        return PandaBackend(robot_ip, clock, publish_hz, on_state)
    if name == "fr3":
        return Fr3Backend(robot_ip, clock, publish_hz, on_state)
    raise BackendUnavailable(f"unknown robot backend {name!r}; choose sim, panda or fr3")

