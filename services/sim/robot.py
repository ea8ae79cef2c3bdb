"""The Franka driver inside the sim: what control talks to instead of libfranka.

Consumes JointCommand (position, velocity and acceleration setpoint of one control tick) and
GripperCommand, drives the position actuators of common/robot/panda.xml, and reports the
measured state that the sim service publishes on robot/state. It behaves the way the real
arm does where that matters to control:

- a command that is non-finite, outside the joint position limits, faster than the velocity
  limits or a jump away from the measured position is rejected and counted (libfranka aborts
  on discontinuities; here the sim keeps running and the arm keeps its last good setpoint);
- when commands stop for `hold_after_s` (50 ms) the arm holds where it is, as Franka's
  reflexes do; the next fresh command takes over again;
- velocity feed-forward: MuJoCo's position servo gives kp (ctrl - q) - kv dq, so commanding
  ctrl = q_cmd + (kv / kp) dq_cmd yields kp (q_cmd - q) + kv (dq_cmd - dq), a PD on the
  tracking error as Franka's joint impedance controller does;
- the gripper's "move" ramps the opening at the commanded speed; "grasp" ramps closed at that
  speed until the fingers stop on something, then squeezes with the commanded force at once
  (the actuator's force range is set to it), as the Franka Hand's grasp switches to force
  control on contact, and reports grasped while closed on something: width above 2 mm, or both
  pads touching.

No zenoh here: the sim service feeds commands in and publishes `state()`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from common import messages as m
from common.robot.limits import PANDA, JointLimits
from services.sim.config import DriverConfig

PANDA_XML = Path(__file__).resolve().parents[2] / "common" / "robot" / "panda.xml"
ARM_JOINTS = tuple(f"joint{i}" for i in range(1, 8))
ARM_ACTUATORS = tuple(f"actuator{i}" for i in range(1, 8))
GRASPED_MIN_WIDTH = 0.002
# The fingers count as stopped on something (the grasp's force applies at once) when the ramped
# setpoint is this far past them and they move slower than this; free fingers lag a 0.2 m/s
# ramp by 2-3 mm and move at its speed.
BLOCKED_GAP_M = 0.004
BLOCKED_SPEED_M_S = 0.02


@dataclass(frozen=True)
class ArmState:
    q: np.ndarray
    dq: np.ndarray
    gripper_width: float
    grasped: bool
    tcp: np.ndarray  # (4, 4) tcp in base


class SimRobot:
    """Driver of the Panda attached under `prefix` in a compiled world model."""

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, cfg: DriverConfig | None = None,
                 prefix: str = "panda/", limits: JointLimits = PANDA):
        self.model, self.data = model, data
        self.cfg = cfg or DriverConfig()
        self.limits = limits

        def jid(name: str) -> int:
            return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, prefix + name)

        def aid(name: str) -> int:
            i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, prefix + name)
            if i < 0:
                raise ValueError(f"the world has no actuator {prefix + name}: is panda.xml attached?")
            return i

        joints = [jid(n) for n in ARM_JOINTS]
        self.qadr = np.array([model.jnt_qposadr[j] for j in joints])
        self.dadr = np.array([model.jnt_dofadr[j] for j in joints])
        self.act = np.array([aid(n) for n in ARM_ACTUATORS])
        self.grip_act = aid("gripper")
        f1, f2 = jid("finger_joint1"), jid("finger_joint2")
        self.finger_qadr = np.array([model.jnt_qposadr[f1], model.jnt_qposadr[f2]])
        self.finger_dadr = np.array([model.jnt_dofadr[f1], model.jnt_dofadr[f2]])
        self.tcp_site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, prefix + "tcp")
        kp = model.actuator_gainprm[self.act, 0]
        kv = -model.actuator_biasprm[self.act, 2]
        self._ff_gain = np.where(kp > 0, kv / np.maximum(kp, 1e-9), 0.0)
        self._ctrl_lo = model.actuator_ctrlrange[self.act, 0].copy()
        self._ctrl_hi = model.actuator_ctrlrange[self.act, 1].copy()
        self._grip_force_default = model.actuator_forcerange[self.grip_act].copy()
        self._grip_kp = float(model.actuator_gainprm[self.grip_act, 0])
        # panda.xml limits the gripper servo to 0..0.08 m; the squeeze aims below 0 (the finger
        # joints' own range still stops the fingers at 0).
        model.actuator_ctrlrange[self.grip_act, 0] = -0.1
        self.rejected: dict[str, int] = {}
        self.accepted = 0
        self.gripper_closings = 0
        self.reset()

    # --- lifecycle ---------------------------------------------------------------------------
    def reset(self) -> None:
        self.q_set = self.data.qpos[self.qadr].copy()
        self.dq_set = np.zeros(7)
        self.last_command_t: float | None = None
        self.holding = True
        self.grip_mode = "move"
        self.grip_goal = float(self.width())
        self.grip_set = self.grip_goal
        self.grip_speed = 0.1
        self._squeeze = 0.0
        self._blocked = False
        self.model.actuator_forcerange[self.grip_act] = self._grip_force_default
        self._apply_arm_ctrl()
        self.data.ctrl[self.grip_act] = self.grip_set

    # --- commands ----------------------------------------------------------------------------
    def _reject(self, reason: str) -> bool:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1
        return False

    def command_joint(self, q: np.ndarray, dq: np.ndarray | None, now_s: float) -> bool:
        """Take one joint setpoint; False (and counted under `rejected`) when it is refused."""
        q = np.asarray(q, dtype=np.float64)
        dq = np.zeros(7) if dq is None else np.asarray(dq, dtype=np.float64)
        if q.shape != (7,) or dq.shape != (7,):
            return self._reject("shape")
        if not (np.isfinite(q).all() and np.isfinite(dq).all()):
            return self._reject("non_finite")
        if not self.limits.within(q):
            return self._reject("position_limit")
        if np.any(np.abs(dq) > self.limits.v_max * self.cfg.velocity_margin):
            return self._reject("velocity_limit")
        if np.max(np.abs(q - self.data.qpos[self.qadr])) > self.cfg.max_tracking_error_rad:
            return self._reject("jump")
        self.q_set = q.copy()
        self.dq_set = dq.copy() if self.cfg.velocity_feedforward else np.zeros(7)
        self.last_command_t = now_s
        self.holding = False
        self.accepted += 1
        return True

    def command(self, cmd: m.JointCommand, now_s: float) -> bool:
        return self.command_joint(cmd.q, cmd.dq, now_s)

    def command_gripper(self, cmd: m.GripperCommand) -> bool:
        if not (np.isfinite(cmd.width) and np.isfinite(cmd.speed) and np.isfinite(cmd.force)):
            return self._reject("gripper_non_finite")
        if not 0.0 <= cmd.width <= self.limits.gripper_width_max:
            return self._reject("gripper_width")
        self.grip_speed = float(cmd.speed)
        self._blocked = False
        if cmd.action == "grasp":
            if self.grip_mode != "grasp":
                self.gripper_closings += 1
            self.grip_mode = "grasp"
            self.grip_goal = float(cmd.width)
            f = max(float(cmd.force), 1.0)
            # Once the ramp reaches the commanded width the servo aims this far beyond it, so a
            # blocked finger squeezes with the force limit instead of the servo's small residual.
            self._squeeze = f / max(self._grip_kp, 1.0) + 0.005
            self.model.actuator_forcerange[self.grip_act] = (-f, f)
        else:
            self.grip_mode = "move"
            self.grip_goal = float(cmd.width)
            self.model.actuator_forcerange[self.grip_act] = self._grip_force_default
        return True

    # --- per control tick --------------------------------------------------------------------
    def update(self, now_s: float, dt: float) -> None:
        """Apply the reflexes and ramps before the physics runs for `dt`."""
        if not self.holding and (self.last_command_t is None or now_s - self.last_command_t > self.cfg.hold_after_s):
            self.hold()
        step = self.grip_speed * dt
        self.grip_set += min(max(self.grip_goal - self.grip_set, -step), step)
        ctrl = self.grip_set
        if self.grip_mode == "grasp":
            # Stopped on something while the ramp goes on (the setpoint well past the fingers,
            # the fingers still): squeeze with the force now, not once the ramp has reached the
            # goal. A ramp at 0.2 m/s built the force at 200 N/s through the servo's 1000 N/m,
            # 20 N of 40 when the giver let go 0.1 s after the pads touched (seen: bottles, a
            # bowl and a banana turned out of half-squeezing pads right after the release).
            w = self.width()
            w_dot = float(self.data.qvel[self.finger_dadr].sum())
            if self.grip_set < w - BLOCKED_GAP_M and abs(w_dot) < BLOCKED_SPEED_M_S:
                self._blocked = True
            if self._blocked or self.grip_set <= self.grip_goal + 1e-9:
                ctrl = self.grip_goal - self._squeeze
        self.data.ctrl[self.grip_act] = ctrl
        self._apply_arm_ctrl()

    def hold(self) -> None:
        """Stop where the arm is now (Franka's reflex when commands stop)."""
        self.q_set = np.clip(self.data.qpos[self.qadr].copy(), self.limits.q_min, self.limits.q_max)
        self.dq_set = np.zeros(7)
        self.holding = True

    def _apply_arm_ctrl(self) -> None:
        ctrl = self.q_set + self._ff_gain * self.dq_set
        self.data.ctrl[self.act] = np.minimum(np.maximum(ctrl, self._ctrl_lo), self._ctrl_hi)

    # --- measurements ------------------------------------------------------------------------
    def width(self) -> float:
        return float(np.clip(self.data.qpos[self.finger_qadr].sum(), 0.0, self.limits.gripper_width_max))

    def tcp_pose(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.data.site_xmat[self.tcp_site].reshape(3, 3)
        T[:3, 3] = self.data.site_xpos[self.tcp_site]
        return T

    def grasped(self, both_pads_touch: bool = False) -> bool:
        if self.grip_mode != "grasp":
            return False
        w = self.width()
        # Blocked: the servo's setpoint has gone past the fingers, something holds them apart.
        blocked = float(self.data.ctrl[self.grip_act]) < w - 0.002
        return bool(blocked and (w > GRASPED_MIN_WIDTH or both_pads_touch))

    def state(self, both_pads_touch: bool = False) -> ArmState:
        return ArmState(
            q=self.data.qpos[self.qadr].copy(),
            dq=self.data.qvel[self.dadr].copy(),
            gripper_width=self.width(),
            grasped=self.grasped(both_pads_touch),
            tcp=self.tcp_pose(),
        )

    def moving(self, threshold: float = 0.05) -> bool:
        return bool(np.abs(self.data.qvel[self.dadr]).max() > threshold)

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())
