"""A perfect-tracking arm around a Controller, for the control tests: measured = commanded."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from common import messages as m
from common.geometry import matrix_to_pose
from services.control.controller import Controller

DT = 0.004  # 250 Hz, the sim's state rate
T0_NS = 10**9


@dataclass
class Run:
    t: list[float] = field(default_factory=list)
    q: list[np.ndarray] = field(default_factory=list)
    dq: list[np.ndarray] = field(default_factory=list)
    ddq: list[np.ndarray] = field(default_factory=list)
    status: list[dict] = field(default_factory=list)

    def arrays(self):
        return np.array(self.q), np.array(self.dq), np.array(self.ddq)


def command(mode: str, now_ns: int, **kw) -> m.MotionCommand:
    return m.MotionCommand(header=m.Header(stamp_ns=now_ns), mode=mode, deadline_ns=now_ns + int(0.2e9), **kw)


def track(c: Controller, T_hand: np.ndarray, now_ns: int, obstacles=None) -> m.MotionCommand:
    obs = None if obstacles is None else np.asarray(obstacles, dtype=np.float32)
    return command("track_pose", now_ns, target=matrix_to_pose(T_hand), obstacles=obs)


class Arm:
    """Drives a Controller like the sim does: one state per DT, one step per state."""

    def __init__(self, controller: Controller, q0=None, gripper_width: float = 0.08):
        self.c = controller
        self.q = np.array(controller.limits.q_home if q0 is None else q0, dtype=np.float64)
        self.dq = np.zeros(7)
        self.width = gripper_width
        self.i = 0
        self.run = Run()
        self.state_fresh = True

    @property
    def now(self) -> int:
        return T0_NS + int(round(self.i * DT * 1e9))

    def tick(self, commander=None) -> None:
        now = self.now
        if commander is not None:
            cmd = commander(self, now)
            if cmd is not None:
                self.c.on_command(cmd, now)
        if self.state_fresh:
            self.c.on_state(self.q, self.dq, now, self.width, False)
        self.c.update(now)
        sp = self.c.step(DT)
        self.q, self.dq = sp.q.copy(), sp.dq.copy()
        self.run.t.append(self.i * DT)
        self.run.q.append(sp.q.copy())
        self.run.dq.append(sp.dq.copy())
        self.run.ddq.append(sp.ddq.copy())
        self.run.status.append(self.c.status_fields())
        self.i += 1

    def run_for(self, seconds: float, commander=None) -> None:
        for _ in range(int(round(seconds / DT))):
            self.tick(commander)

    def tcp(self) -> np.ndarray:
        return self.c.kin.fk(self.q, "tcp")


def every(period_s: float, make, until_s: float | None = None):
    """A commander that sends make(arm, now) every period_s seconds (until until_s)."""

    def commander(arm: Arm, now: int):
        t = arm.i * DT
        if until_s is not None and t >= until_s:
            return None
        k = int(round(period_s / DT))
        return make(arm, now) if arm.i % k == 0 else None

    return commander
