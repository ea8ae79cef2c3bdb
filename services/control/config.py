"""Configuration of the control service: every parameter of RMPflow, ruckig and the safety layer.

One pydantic model per concern, gathered in `ControlConfig` (the service's config, read from TOML
and ``--set rmp.target_gain=40``-style flags). Defaults work with the sim; each field says what it
means and, for RMPflow, where the starting value comes from (RMP2's Franka config, REFERENCES.md).
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from common.service import ServiceConfig


class _Cfg(BaseModel):
    model_config = ConfigDict(extra="forbid")


class RmpConfig(_Cfg):
    """RMPflow leaves. Accelerations in task units/s^2, metrics dimensionless weights."""

    rate_hz: float = Field(default=250.0, gt=0, le=1000, description="RMPflow evaluation rate (the 1 kHz / state-rate interpolation runs beside it)")
    # --- target attractor (tcp position). RMP2 uses 50 d / (|d| + 0.075) - 70 xdot; those gains ask
    # for tcp accelerations of 50 m/s^2, far past what the Panda's joints give (7.5-20 rad/s^2), and
    # a saturated attractor loses its damping and oscillates. Scaled to 10 / 20: terminal tcp speed
    # gain / damping = 0.5 m/s, near the target a spring of 10 / 0.075 = 133 1/s^2, damping ratio 0.87.
    target_gain: float = Field(default=10.0, gt=0, description="attractor acceleration (m/s^2) far from the target")
    target_softness: float = Field(default=0.075, gt=0, description="length (m) below which the attractor turns from constant-acceleration into a spring (RMP2: 0.075)")
    target_damping: float = Field(default=20.0, ge=0, description="attractor velocity damping (1/s); gain/damping is the approach speed")
    target_metric_far: float = Field(default=10.0, gt=0, description="attractor metric weight far from the target")
    target_metric_near: float = Field(default=30.0, ge=0, description="extra attractor weight added near the target (priority over posture when close)")
    target_metric_radius: float = Field(default=0.1, gt=0, description="radius (m) of the Gaussian that adds target_metric_near")
    # --- orientation: two axis attractors (hand z = approach, hand y = finger closing axis).
    # 30 / 20 (terminal axis speed 1.5 /s): a 1.2 rad turn to a handover standoff takes 1.0 s
    # instead of the 2.2 s of 10 / 15, so the hand frame no longer lags the position by seconds
    axis_gain: float = Field(default=30.0, ge=0, description="axis attractor acceleration scale (1/s^2 on unit vectors)")
    axis_softness: float = Field(default=0.1, gt=0, description="axis error (unit-vector distance) below which the axis attractor turns into a spring")
    axis_damping: float = Field(default=20.0, ge=0, description="axis attractor damping (1/s)")
    axis_metric: float = Field(default=8.0, ge=0, description="axis attractor metric weight (each of the two axes)")
    # --- collision avoidance against obstacle points and the table, RMP2: 800 exp(-d/0.01)
    collision_gain: float = Field(default=800.0, ge=0, description="repulsion acceleration (m/s^2) at contact")
    collision_length: float = Field(default=0.01, gt=0, description="decay length (m) of the repulsion")
    collision_damping: float = Field(default=50.0, ge=0, description="damping (1/s) of approach speed toward an obstacle, only while approaching")
    collision_damping_length: float = Field(default=0.05, gt=0, description="distance (m) over which the approach damping fades")
    collision_metric: float = Field(default=1.0, ge=0, description="metric scale: weight w(d) = collision_metric * (1 - d/collision_radius)^2 / max(d, 0.005)")
    collision_radius: float = Field(default=0.15, gt=0, description="distance (m) beyond which an obstacle has no effect (RMP2: 0.5 m; smaller here because the grasp standoff sits 10 cm from the hand)")
    table_height: float = Field(default=0.0, description="table plane z (m) in base; spheres keep clear of it like of an obstacle")
    table_enabled: bool = True
    max_obstacle_points: int = Field(default=1000, ge=1, description="obstacle points used per tick (a random subset when there are more)")
    # --- joint limits, RMP2 buffers 0.01-0.03 rad
    joint_limit_buffer: float = Field(default=0.05, ge=0, description="distance (rad) inside each joint limit where the barrier starts")
    joint_limit_gain: float = Field(default=40.0, ge=0, description="barrier acceleration (rad/s^2) at the buffer edge")
    joint_limit_length: float = Field(default=0.05, gt=0, description="decay length (rad) of the barrier")
    joint_limit_damping: float = Field(default=20.0, ge=0, description="damping (1/s) of motion toward a limit")
    joint_limit_metric: float = Field(default=10.0, ge=0, description="barrier metric weight at the buffer edge (grows toward the limit)")
    # --- joint velocity limit, RMP2 cap 1.7 rad/s
    velocity_cap: float = Field(default=1.7, gt=0, description="joint speed (rad/s) RMPflow keeps under (ruckig then enforces the robot's own limits)")
    velocity_gain: float = Field(default=20.0, ge=0, description="deceleration gain (1/s) on speed above 80% of the cap")
    velocity_metric: float = Field(default=50.0, ge=0, description="metric weight when at the cap (ramps from 0 at 80%)")
    # --- c-space: damping, RMP2 metric (0.005 |qdot| + 0.3) I, and posture toward q_home
    damping_gain: float = Field(default=3.0, ge=0, description="joint damping (1/s)")
    damping_metric: float = Field(default=0.3, ge=0, description="constant part of the damping metric")
    damping_metric_speed: float = Field(default=0.005, ge=0, description="part of the damping metric that grows with |qdot|")
    posture_gain: float = Field(default=4.0, ge=0, description="posture spring (1/s^2) toward the posture configuration (redundancy resolution)")
    posture_damping: float = Field(default=4.0, ge=0, description="posture damping (1/s)")
    posture_metric: float = Field(default=0.05, ge=0, description="posture metric weight (small: only resolves the null space)")
    home_posture_metric: float = Field(default=5.0, ge=0, description="posture metric in `home` mode, where the configuration itself is the goal")
    home_posture_gain: float = Field(default=16.0, ge=0, description="posture spring (1/s^2) in `home` mode")
    home_posture_damping: float = Field(default=8.0, ge=0, description="posture damping (1/s) in `home` mode (critically damped with 16)")
    regularisation: float = Field(default=1e-6, ge=0, description="added to the resolved metric before solving")
    max_joint_acceleration: float = Field(default=30.0, gt=0, description="bound (rad/s^2) on the resolved acceleration; the vector is scaled down uniformly to it and to the planning limits")
    spheres: Literal["coarse", "full"] = Field(default="coarse", description="collision spheres: a coarse subset (fast) or all of SphereModel's")


class InterpConfig(_Cfg):
    """ruckig limits as fractions of the robot's published limits (<= 1, libfranka's margin)."""

    velocity_scale: float = Field(default=0.9, gt=0, le=1.0, description="fraction of the velocity limit ruckig plans with")
    acceleration_scale: float = Field(default=0.9, gt=0, le=1.0, description="fraction of the acceleration limit")
    jerk_scale: float = Field(default=0.9, gt=0, le=1.0, description="fraction of the jerk limit")
    position_margin: float = Field(default=0.01, ge=0, description="distance (rad) kept from each joint limit")
    path_speed_scale: float = Field(default=0.5, gt=0, le=1.0, description="follow_path: nominal joint speed, fraction of the scaled velocity limit")


class SafetyConfig(_Cfg):
    """When control stops the arm, and what it refuses."""

    command_timeout_s: float = Field(default=0.2, gt=0, description="no fresh MotionCommand for this long -> smooth stop (DESIGN: 200 ms)")
    state_timeout_s: float = Field(default=0.02, gt=0, description="robot state older than this -> stop (DESIGN: 20 ms)")
    workspace_min: tuple[float, float, float] = Field(default=(-0.2, -0.85, -0.02), description="tcp workspace box, lower corner (m, base)")
    workspace_max: tuple[float, float, float] = Field(default=(1.0, 0.85, 1.3), description="tcp workspace box, upper corner (m, base)")
    max_tracking_error: float = Field(default=0.15, gt=0, description="measured vs commanded joint error (rad) that stops the arm")
    resync_tolerance: float = Field(default=0.02, gt=0, description="at standstill the commanded state is re-anchored on the measured one when further apart than this (rad)")
    max_path_step: float = Field(default=0.5, gt=0, description="largest joint step (rad) between consecutive follow_path points that is accepted")


class GraspLineConfig(_Cfg):
    """The open-loop grasp: standoff -> grasp along a straight line, close, retreat."""

    step_m: float = Field(default=0.01, gt=0, description="spacing (m) of the IK'd points on the line")
    speed_scale: float = Field(default=0.25, gt=0, le=1.0, description="nominal joint speed on the line, fraction of the scaled velocity limit")
    close_width: float = Field(default=0.0, ge=0, le=0.08, description="grasp target width (m)")
    close_force: float = Field(default=40.0, ge=0, le=140.0, description="grasp force (N); 70 (the Franka Hand's continuous force, and the limit of the grasp physics test) was tried on 23 Dec: household 18 -> 21 of 26 on seed 0, but systematic 23 -> 19 of 30, three cereal-box pinches on the box's end edge squeezed out")
    close_speed: float = Field(default=0.2, gt=0, le=0.2, description="finger speed (m/s); the Franka Hand's fastest, because HandoverSim's giver lets go 0.1 s after the object first touches the robot, closed or not")
    close_early_margin_m: float | None = Field(
        default=None, ge=0, le=0.08,
        description="opt-in, None = off (close once the line has ended, the paper's order): close during the "
                    "line's last stretch, so the fingers are this much wider than the grasp's width "
                    "(MotionCommand.grasp_width) when the line ends (ours: HandoverSim's giver lets go 0.1 s after "
                    "the pads or the palm first touch the object, and closing from open takes 0.3-0.4 s; with 0.01, "
                    "four runs of 24 Dec: household 38 of 52 against 39, systematic seed 0 11 of 15 against 13, a "
                    "finger reaching a banana and a cereal box before the line ended pushed them off the pads, and fingers "
                    "stopped on the mayo bottle while the arm still moved dragged a pad onto the giver's thumb)")
    close_early_max_s: float = Field(default=0.4, ge=0, description="the earliest the fingers start closing before the line ends (s)")
    close_timeout_s: float = Field(default=1.5, gt=0, description="time allowed for the fingers to close before retreating anyway")
    settle_s: float = Field(default=0.3, ge=0, description="finger width must stay still this long to count as closed")
    max_ik_error_m: float = Field(default=0.005, gt=0, description="IK position error (m) above which the line is refused")


class ControlConfig(ServiceConfig):
    """handover-control: MotionCommands in, jerk-limited joint commands out."""

    rate_hz: float = Field(default=250.0, gt=0, description="expected robot state rate (Hz); the loop itself is paced by robot/state")
    backend: Literal["sim", "panda", "fr3"] = Field(default="sim", description="robot backend: the sim over the bus, a Panda via panda-python (libfranka 0.9), an FR3 via pylibfranka")
    robot_ip: str = Field(default="172.16.0.2", description="robot address (real backends)")
    realtime_state_hz: float = Field(default=250.0, gt=0, le=1000, description="robot/state publish rate of a real backend")
    status_hz: float = Field(default=10.0, gt=0, description="control/status rate")
    rmp: RmpConfig = Field(default_factory=RmpConfig)
    interp: InterpConfig = Field(default_factory=InterpConfig)
    safety: SafetyConfig = Field(default_factory=SafetyConfig)
    grasp: GraspLineConfig = Field(default_factory=GraspLineConfig)
