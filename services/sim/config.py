"""Configuration of the simulated cell (`handover-sim`): one pydantic model, TOML-readable.

`SimConfig` is what `--config sim.toml` and `--set key=value` fill in; the dedicated flags
(`--scenario`, `--seed`, `--rtf`, `--truth`, `--resolution`, `--fps`, ...) override it. The
sub-models group the knobs of each part of the world (camera, depth noise, body tracking,
robot driver, judge) and are handed to the pure cores as they are, so a test or a tool can build
a `World` without the service.

Defaults are the paper's setup where it says one (Azure Kinect beside the robot, 15 FPS,
body tracking at 15 Hz with ~0.2 s latency) and HandoverSim's rules for the judge.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from common.service import ServiceConfig


class _Sub(BaseModel):
    model_config = ConfigDict(extra="forbid")


RESOLUTIONS: dict[str, tuple[int, int]] = {"360p": (640, 360), "720p": (1280, 720)}


class CameraConfig(_Sub):
    """The external RGB-D camera (the paper's Azure Kinect), in the robot base frame."""

    enabled: bool = Field(default=True, description="false: no rendering and no camera/rgbd (tests and benches "
                          "of control or planning that need no images); body tracking still runs")
    resolution: Literal["360p", "720p"] = Field(default="360p", description="640x360 or 1280x720 (the paper's)")
    fps: float = Field(default=15.0, gt=0, le=30, description="frame rate (Kinect WFOV unbinned: 15)")
    # Azure Kinect colour camera, 16:9 modes: 90 x 59 degrees field of view.
    fovy_deg: float = Field(default=59.0, gt=10, lt=120)
    position: tuple[float, float, float] = (0.30, -0.85, 0.50)
    look_at: tuple[float, float, float] = (0.62, 0.0, 0.30)
    min_depth_m: float = Field(default=0.25, description="closer returns are invalid (WFOV minimum)")
    max_depth_m: float = Field(default=2.21, description="farther returns are invalid (WFOV unbinned maximum)")

    @property
    def size(self) -> tuple[int, int]:
        return RESOLUTIONS[self.resolution]


class DepthNoiseConfig(_Sub):
    """Azure Kinect-like depth errors (REFERENCES.md: random std <= 17 mm, systematic < 11 mm + 0.1%)."""

    enabled: bool = True
    random_std_m: float = Field(default=0.0015, ge=0, description="random error std at 1 m")
    random_std_growth: float = Field(default=1.0, ge=0, description="std grows as std * (1 + growth * (z - 1))")
    systematic_max_m: float = Field(default=0.004, ge=0, le=0.011, description="per-episode offset bound")
    systematic_scale: float = Field(default=0.001, ge=0, le=0.001, description="range-proportional error bound")
    flying_pixel_prob: float = Field(default=0.5, ge=0, le=1, description="chance an edge pixel flies")
    edge_jump_m: float = Field(default=0.03, gt=0, description="depth step that makes an edge")
    dark_luminance: float = Field(
        default=0.0, ge=0, le=1,
        description="0 = off; else pixels darker than this (rendered luminance) lose depth too. Off by default: "
        "visible darkness is a poor proxy for IR albedo (it would blank dark skin, which time-of-flight sees well); "
        "the object table's dark/shiny flags drive the losses")
    dark_dropout: float = Field(default=0.85, ge=0, le=1, description="loss rate on surfaces flagged dark")
    shiny_dropout: float = Field(default=0.6, ge=0, le=1, description="loss rate on shiny surfaces")
    random_dropout: float = Field(default=0.002, ge=0, le=1, description="isolated missing pixels anywhere")


class BodyTrackingConfig(_Sub):
    """Kinect body tracking of the giver's hand: wrist, palm, hand tip, thumb (camera frame)."""

    rate_hz: float = Field(default=15.0, gt=0, le=30)
    latency_s: float = Field(default=0.2, ge=0, le=1.0, description="users report 0.2-0.25 s")
    noise_m: float = Field(default=0.008, ge=0, description="per-keypoint position noise std")
    tip_noise_m: float = Field(default=0.015, ge=0, description="hand tip and thumb are noisier")
    elbow_noise_m: float = Field(default=0.012, ge=0, description="the elbow, under a sleeve, is noisier than the wrist")
    dropout_start: float = Field(default=0.02, ge=0, le=1, description="chance per frame to lose the hand")
    dropout_end: float = Field(default=0.35, ge=0, le=1, description="chance per frame to find it again")


class DriverConfig(_Sub):
    """The simulated Franka driver: command checks and reflexes."""

    state_hz: float = Field(default=250.0, ge=250, le=1000, description="robot/state publish rate (control ticks once per state)")
    hold_after_s: float = Field(default=0.05, gt=0, description="no command for this long -> hold the arm")
    max_tracking_error_rad: float = Field(
        default=0.3, gt=0, description="a setpoint this far from the measured joint is a jump: rejected"
    )
    velocity_margin: float = Field(default=1.05, ge=1.0, description="accept |dq| up to V_MAX times this")
    velocity_feedforward: bool = True


class JudgeConfig(_Sub):
    """HandoverSim's episode rules (REFERENCES.md)."""

    release_contact_s: float = Field(default=0.1, gt=0, description="both pads on the object this long -> release")
    release_on_robot_contact: bool = Field(
        default=True, description="HandoverSim also releases when the robot touches the object elsewhere for 0.1 s"
    )
    success_hold_s: float = Field(default=0.1, gt=0)
    goal_radius_m: float = Field(default=0.15, gt=0)
    goal: tuple[float, float, float] | None = Field(
        default=None, description="drop-region centre in base; None = the tcp at the home configuration"
    )
    timeout_s: float | None = Field(
        default=None, gt=0, description="seconds after the hand is presented; None = the scenario's (30 s)"
    )
    end_on_failure: bool = Field(default=True, description="end the episode at the first failure, as HandoverSim")


class SimConfig(ServiceConfig):
    """`handover-sim`: the MuJoCo cell (camera, person, Franka) on the bus."""

    rate_hz: float = Field(
        default=250.0, gt=0, le=1000,
        description="control ticks per sim second (driver, giver, judge; physics steps in between). 250 Hz matches "
        "robot/state (control ticks once per state); 500 costs ~0.03 core more")
    scenario: str = Field(default="systematic_banana_flat", description="scenario name (--list) or TOML path")
    seed: int = Field(default=0, ge=0)
    object: str | None = Field(default=None, description="object name or mesh path overriding the scenario's")
    object_mass: float = Field(default=0.2, gt=0, description="mass (kg) for --object PATH meshes")
    episodes: int = Field(default=0, ge=0, description="run this many episodes (seeds seed, seed+1, ...), then exit; 0 = forever")
    episode_gap_s: float = Field(default=1.0, ge=0, description="sim seconds between an episode's end and the next reset")
    wait_for: list[str] = Field(
        default_factory=list,
        description="services whose health tokens must be visible before the first episode starts, e.g. "
        "[\"planner\",\"control\"]: a sim started beside running services needs a moment to link to each peer, and "
        "an episode start sent before that is lost for it (the planner would never reset its task)")
    wait_for_s: float = Field(default=15.0, gt=0, description="give up waiting for wait_for after this many seconds (and say so)")
    rtf: float = Field(default=1.0, gt=0, le=1.0, description="requested real-time factor (never faster than 1)")
    timestep: float = Field(default=0.001, ge=0.0005, le=0.002, description="physics step (s)")
    clock_hz: float = Field(default=250.0, ge=250, le=1000, description="clock publish rate (sim time)")
    truth: bool = Field(default=False, description="publish sim/truth (evaluation only; costs a segmentation render)")
    camera: CameraConfig = Field(default_factory=CameraConfig)
    depth_noise: DepthNoiseConfig = Field(default_factory=DepthNoiseConfig)
    body: BodyTrackingConfig = Field(default_factory=BodyTrackingConfig)
    driver: DriverConfig = Field(default_factory=DriverConfig)
    judge: JudgeConfig = Field(default_factory=JudgeConfig)

    @model_validator(mode="after")
    def _rates_fit_the_tick(self) -> "SimConfig":
        for name, hz in (("clock_hz", self.clock_hz), ("driver.state_hz", self.driver.state_hz)):
            if hz > self.rate_hz + 1e-9:
                raise ValueError(f"{name} = {hz} is above rate_hz = {self.rate_hz}: messages go out once per "
                                 "control tick at most; raise rate_hz too")
        return self
