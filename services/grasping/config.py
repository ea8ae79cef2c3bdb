"""Configuration of the grasping service (`handover-grasping --config grasping.toml --set k=v`).

Defaults work out of the box: the analytic sampler and evaluator (see bench/grasping.py for why
the default is what it is), 200 grasps refined per frame, the best 100 published.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from common.service import ServiceConfig


class GraspingConfig(ServiceConfig):
    rate_hz: float = Field(default=60.0, gt=0, description="loop rate; a step only works when a new cloud came in")
    sampler: Literal["analytic", "graspnet"] = Field(
        default="analytic", description="where new grasps come from: analytic antipodal sampler or the GraspNet VAE")
    evaluator: Literal["analytic", "graspnet", "graspnet_full"] = Field(
        default="analytic",
        description="f(g) of the refinement: analytic, graspnet (cloud encoded once per frame + small head), "
                    "graspnet_full (the paper's PointNet++ pass per grasp)")
    checkpoint: str | None = Field(default=None, description="GraspNet checkpoint; None = the shipped one")
    device: str = Field(default="auto", description="torch device for GraspNet: auto | cpu | cuda[:N]")
    torch_threads: int = Field(default=1, ge=1, description="CPU threads torch may use")
    n_grasps: int = Field(default=200, ge=1, le=2000, description="grasps kept and refined per frame")
    publish_best: int = Field(default=100, ge=1, le=2000, description="grasps published, best first")
    perturb_m: float = Field(default=0.02, ge=0, description="half-range of the uniform translation perturbation")
    min_score: float = Field(default=0.05, ge=0, le=1,
                             description="grasps scoring below this on low_frames_to_drop consecutive clouds are dropped")
    low_frames_to_drop: int = Field(
        default=2, ge=1,
        description="consecutive low-scoring clouds before a grasp is dropped (1: at once; one low frame is "
                    "mostly sensor noise, and dropping the best grasp on it made the best grasp jump; 4 keeps "
                    "grasps alive longer on real clouds: services/grasping/README.md, \"Dropping\")")
    hand_frames_to_drop: int = Field(
        default=1, ge=1,
        description="consecutive clouds a grasp may touch the hand before it is dropped (1: at once, the paper); "
                    "above 1 it keeps its id and is refined but not published meanwhile, and no perturbation "
                    "moves it into the hand (3 with low_frames_to_drop 4: grasps live 3x longer on recorded clouds, "
                    "but off by default: services/grasping/README.md, \"Dropping\")")
    resample_below: int = Field(default=50, ge=0, description="resample from the sampler when fewer grasps survive")
    resample_min: int = Field(default=10, ge=0, description="fewer survivors than this: resample on this frame")
    resample_every: int = Field(default=5, ge=1, description="otherwise resample at most every this many frames")
    acceptance_power: float = Field(
        default=4.0, gt=0,
        description="1 = paper eq. 1 exactly; > 1 accepts worse perturbations with (f'/f)^power (tempered MH): "
                    "a still object then gives a still best grasp (bench/grasping.py jitter)")
    keep_best_margin: float = Field(default=0.5, ge=0, le=1,
                                    description="last frame's best stays first while within this fraction of the top")
    hand_margin: float = Field(default=0.01, ge=0, description="clearance (m) of the gripper from hand points")
    object_core_tolerance: int | None = Field(
        default=0, ge=0,
        description="seen object points tolerated inside the open gripper itself (no margin) or its approach "
                    "(0: none; depth-noise strays reach the margin, where two are tolerated, not the palm; "
                    "tolerating two there let the palm close on a thin blade's edge; null = only the margin's)")
    narrow_preference: float = Field(
        default=0.0, ge=0.0, le=1.0,
        description="analytic score times (1 - this x closing width / the 8 cm opening): of two pinches, the "
                    "narrower across the pads (0 = off)")
    draped_min_extent: float = Field(
        default=0.045, ge=0.0,
        description="a wide (second extent over this, m), folded but locally flat seen surface is a draped sheet "
                    "(a towel, a T-shirt): no back guessed, pinched at its edges like a flat sheet (0 = off; "
                    "services/grasping/README.md \"Sheets\")")
    camera_position: tuple[float, float, float] | None = Field(
        default=(0.30, -0.85, 0.50),
        description="camera position in base (the sim's by default): orients normals and mirrors the visible "
                    "surface to guess the object's unseen back; null = no completion")
    # Off by default: the carry uses the palm pose from body tracking, whose noise (~1 cm and
    # tens of degrees frame to frame in the sim) is over any usable deadband; carried by it, 85% of
    # the kept set missed the object on the next frame (resampled on 92% of frames, best id new on
    # 84 of 100 frames on the banana recording). Without it: 20% resampled, 7 changes, 9 ms/frame.
    follow_palm: bool = Field(default=False, description="carry the kept set with the palm's motion before refining (needs a palm pose steadier than body tracking's)")
    follow_palm_deadband_m: float = Field(default=0.004, ge=0, description="palm moves below this are tracker noise")
    follow_palm_deadband_deg: float = Field(default=3.0, ge=0, description="palm turns below this are tracker noise")
    max_object_points: int = Field(default=1024, ge=16, description="object points used (random subset)")
    min_object_points: int = Field(default=30, ge=1, description="fewer object points: cloud rejected")
    max_extent_m: float = Field(default=0.6, gt=0, description="object clouds wider than this are rejected")
    max_range_m: float = Field(default=3.0, gt=0, description="clouds farther than this from the base are rejected")
    deadline_s: float = Field(default=0.3, gt=0, description="clouds older than this are stale and skipped")
    seed: int = Field(default=0, description="random seed of sampling and perturbation")
