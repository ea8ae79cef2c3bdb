"""The safety layer of control: which commands are accepted, and when the arm must stop.

DESIGN.md's invariants 1 and 2 live here, as pure code with explicit times (no clock, no bus):

- `validate_command` refuses MotionCommands with NaN/inf anywhere, missing fields for their mode,
  path points outside the joint limits or with jumps, and targets outside the tcp workspace box.
  The service counts every refusal (ControlStatus.rejected) and never acts on a refused command.
- `SafetyMonitor` decides, each tick, whether the arm may move: it stops it when no fresh command
  arrived for `command_timeout_s` (the 200 ms watchdog), on estop, when the robot state is older
  than `state_timeout_s`, when the measured tcp leaves the workspace box or the measured joints
  lag the commanded ones by more than `max_tracking_error`. A stop is latched: motion resumes
  only on a command stamped after the stop (and, after an estop, after its release).

How to stop is not decided here: the controller brakes through ruckig (jerk-limited to zero
velocity) whatever the reason.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common import messages as m
from common.robot.limits import JointLimits
from services.control.config import SafetyConfig

__all__ = ["Rejection", "validate_command", "in_workspace", "StopReason", "SafetyMonitor"]

FUTURE_TOLERANCE_NS = 5_000_000  # DESIGN: inputs stamped > 5 ms in the future are not trusted


@dataclass(frozen=True)
class Rejection:
    """Why a command was refused: a short code for counters and a sentence for the status."""

    code: str
    detail: str


def in_workspace(p: np.ndarray, cfg: SafetyConfig) -> bool:
    p = np.asarray(p, dtype=np.float64)
    return bool(np.all(p >= np.asarray(cfg.workspace_min)) and np.all(p <= np.asarray(cfg.workspace_max)))


def _finite(*arrays) -> bool:
    return all(a is None or bool(np.all(np.isfinite(np.asarray(a, dtype=np.float64)))) for a in arrays)


def validate_command(cmd: m.MotionCommand, limits: JointLimits, cfg: SafetyConfig,
                     now_ns: int | None = None) -> Rejection | None:
    """None when control may act on `cmd`, else the reason it must not.

    The bus decoder already refuses NaN, but commands built in-process (model_construct, tools)
    skip pydantic, so every number is checked again here.
    """
    poses = [p for p in (cmd.target, cmd.retreat) if p is not None]
    if not _finite(*[np.asarray(p.position) for p in poses], *[np.asarray(p.quaternion) for p in poses],
                   cmd.path, cmd.obstacles):
        return Rejection("nan", "command holds NaN or inf")
    for p in poses:
        n = float(np.linalg.norm(p.quaternion))
        if not 0.99 < n < 1.01:
            return Rejection("bad_quaternion", f"quaternion norm {n:.3f} is not 1")
    if now_ns is not None:
        if cmd.header.stamp_ns > now_ns + FUTURE_TOLERANCE_NS:
            return Rejection("future", f"command stamped {(cmd.header.stamp_ns - now_ns) / 1e6:.1f} ms in the future")
        if cmd.deadline_ns < now_ns:
            return Rejection("stale", f"command deadline passed {(now_ns - cmd.deadline_ns) / 1e6:.1f} ms ago")
    mode = cmd.mode
    if mode in ("track_pose", "grasp_line") and cmd.target is None:
        return Rejection("missing_target", f"{mode} needs a target pose")
    if mode == "grasp_line" and cmd.retreat is None:
        return Rejection("missing_retreat", "grasp_line needs a retreat pose")
    if mode == "follow_path":
        if cmd.path is None or len(cmd.path) == 0:
            return Rejection("missing_path", "follow_path needs a non-empty K x 7 path")
        path = np.asarray(cmd.path, dtype=np.float64)
        if not np.all(limits.within(path)):
            k = int(np.argmin(limits.within(path)))
            return Rejection("path_limits", f"path point {k} is outside the joint limits")
        if len(path) > 1:
            step = float(np.max(np.abs(np.diff(path, axis=0))))
            if step > cfg.max_path_step:
                return Rejection("path_jump", f"path jumps {step:.3f} rad between points (max {cfg.max_path_step})")
    for name, p in (("target", cmd.target), ("retreat", cmd.retreat)):
        if p is not None and mode in ("track_pose", "grasp_line") and not in_workspace(p.position, cfg):
            return Rejection("workspace", f"{name} {tuple(round(v, 3) for v in p.position)} is outside the workspace box")
    return None


@dataclass(frozen=True)
class StopReason:
    code: str  # estop | no_command | command_timeout | state_stale | workspace | tracking_error | fault
    detail: str
    since_ns: int


class SafetyMonitor:
    """Latching stop logic; feed it commands, states and estops, ask `check(now)` every tick."""

    def __init__(self, cfg: SafetyConfig):
        self.cfg = cfg
        self.last_command_ns: int | None = None  # stamp of the last accepted command
        self.last_state_ns: int | None = None
        self.estop_engaged = False
        self.stop: StopReason | None = StopReason("no_command", "waiting for a first command", 0)
        self.stops = 0
        self._tcp_inside = True

    # ---------------------------------------------------------------- inputs
    def command(self, stamp_ns: int) -> None:
        """An accepted command: clears a latched stop if it is newer than the stop."""
        self.last_command_ns = stamp_ns if self.last_command_ns is None else max(self.last_command_ns, stamp_ns)
        if self.stop is not None and not self.estop_engaged and stamp_ns > self.stop.since_ns:
            self.stop = None

    def state(self, stamp_ns: int) -> None:
        self.last_state_ns = stamp_ns if self.last_state_ns is None else max(self.last_state_ns, stamp_ns)

    def estop(self, engage: bool, now_ns: int, reason: str = "operator") -> None:
        if engage:
            self.estop_engaged = True
            self.trigger("estop", f"estop: {reason}", now_ns)
        else:
            # Released: still stopped until a command stamped after the release arrives.
            self.estop_engaged = False
            if self.stop is not None:
                self.stop = StopReason(self.stop.code, self.stop.detail + " (released; waiting for a fresh command)", now_ns)

    def trigger(self, code: str, detail: str, now_ns: int) -> None:
        if self.stop is None or (code == "estop" and self.stop.code != "estop"):
            self.stop = StopReason(code, detail, now_ns)
            self.stops += 1

    # ---------------------------------------------------------------- the check
    def check(self, now_ns: int, tcp: np.ndarray | None = None, tracking_error: float = 0.0) -> StopReason | None:
        """The active stop (latched), after checking the watchdogs at `now_ns`."""
        cfg = self.cfg
        if self.stop is None:
            if self.last_command_ns is None or now_ns - self.last_command_ns > cfg.command_timeout_s * 1e9:
                age = float("inf") if self.last_command_ns is None else (now_ns - self.last_command_ns) / 1e6
                self.trigger("command_timeout", f"no fresh motion command for {age:.0f} ms", now_ns)
            elif self.last_state_ns is None or now_ns - self.last_state_ns > cfg.state_timeout_s * 1e9:
                age = float("inf") if self.last_state_ns is None else (now_ns - self.last_state_ns) / 1e6
                self.trigger("state_stale", f"robot state is {age:.0f} ms old", now_ns)
            elif tcp is not None and self._leaves_workspace(tcp):
                self.trigger("workspace", f"tcp {tuple(round(float(v), 3) for v in tcp)} left the workspace box", now_ns)
            elif tracking_error > cfg.max_tracking_error:
                self.trigger("tracking_error", f"measured joints lag the command by {tracking_error:.3f} rad", now_ns)
        return self.stop

    def _leaves_workspace(self, tcp: np.ndarray) -> bool:
        # Edge-triggered: stop when the tcp crosses out of the box. A fresh command may then move
        # it back in (targets are validated to lie inside), which a level check would forbid.
        inside = in_workspace(tcp, self.cfg)
        left = self._tcp_inside and not inside
        self._tcp_inside = inside
        return left

    @property
    def watchdog_ok(self) -> bool:
        return self.stop is None or self.stop.code not in ("command_timeout", "no_command")
