"""Configuration of the perception service (`handover-perception`): one pydantic model.

Read from TOML (``--config perception.toml``) and overridden by ``--set key=value``; every
default works on the simulated cell out of the box. `ServiceConfig` (common/service.py) adds the
fields every daemon shares (cell, zenoh_config, rate_hz, sim_time, log_level).
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from common.service import ServiceConfig


DEFAULT_MODEL = Path(__file__).with_name("models") / "hand_light.pt"


class CropConfig(BaseModel):
    """The paper's crop around the tracked palm and the clean-up of the cropped points."""

    model_config = ConfigDict(extra="forbid")
    radius_m: float = Field(default=0.20, gt=0.0, le=1.0, description="crop sphere radius around the palm")
    min_depth_m: float = Field(default=0.15, ge=0.0, description="nearer depth readings are invalid")
    max_depth_m: float = Field(default=4.0, gt=0.0)
    flying_filter: bool = True
    flying_jump_m: float = Field(default=0.02, ge=0.0, description="absolute depth jump that marks a flying pixel")
    flying_rel: float = Field(default=0.02, ge=0.0, description="relative depth jump (fraction of depth) for flying pixels")
    hole_fill: bool = Field(
        default=True,
        description="fill missing depth on sparsely seen surfaces (dark ones keep only scattered readings) from the "
                    "mean of their valid neighbours where those agree (cloud.fill_holes); false = the paper's raw depth")
    hole_fill_window: int = Field(default=7, ge=2, le=31, description="hole filling's window, in ROI cells")
    hole_fill_min_valid: int = Field(default=4, ge=1, description="valid readings the window needs to fill a hole")
    hole_fill_max_std_m: float = Field(
        default=0.004, ge=0.0, description="their largest standard deviation: above it the window spans two surfaces")
    voxel_m: float = Field(default=0.004, ge=0.0, description="voxel size of the published clouds; 0 keeps every point")
    min_depth_points: int = Field(default=50, ge=1, description="fewer valid points in the crop: reason no_depth")
    min_object_points: int = Field(default=30, ge=1, description="fewer object points: reason no_object_points")
    max_roi_side: int = Field(
        default=400, ge=16, le=8192,
        description="read the ROI every k-th pixel so that neither side exceeds this many (bounds the cost at 720p and above)",
    )
    palm_min_confidence: float = Field(default=0.3, ge=0.0, le=1.0)
    fragment_min_voxels: int = Field(
        default=20, ge=0,
        description="object-labelled points in a connected piece of fewer than this many occupied voxels "
                    "(fragment_voxel_m, 26-connected) other than the largest piece become hand: the hand's points "
                    "the segmenter misses lie in small islands, the object in one large piece (0 = off)")
    fragment_voxel_m: float = Field(default=0.006, gt=0.0, le=0.05, description="voxel size of fragment_min_voxels")
    fragment_max_share: float = Field(
        default=0.5, gt=0.0, le=1.0,
        description="...and fewer voxels than this share of the largest piece's (an object seen in pieces of similar size keeps them)")
    fragment_min_largest: int = Field(
        default=30, ge=0,
        description="...and only when the largest piece has at least this many voxels: an object seen edge-on or "
                    "between fingers comes in small pieces only (without it the systematic suite fell from 28 to 22 "
                    "of 30: the banana and the mayo bottle at 90 degrees lost their clouds)")
    fingertip_radius_m: float = Field(
        default=0.025, ge=0.0,
        description="the tracked thumb and hand tips join the hand cloud as spheres of points of this radius: a "
                    "fingertip behind the object is unseen by the camera, yet the fingers close on it (0 = off; 2.5 cm "
                    "since 23 Dec: a pad met the middle phalanx of a finger wrapped round the mayo bottle 3.3 cm from "
                    "the tracked tip, past the 1.5 cm sphere)")
    fingertip_smoothing: float = Field(
        default=0.3, ge=0.0, le=1.0,
        description="weight of a new frame in the running average of the tips' offset from the palm (the tracker's "
                    "noisiest keypoints; 1 or 0 = no smoothing)")
    fingertip_reset_m: float = Field(
        default=0.06, gt=0.0,
        description="a tip or the palm this far from its average is left out; 3 such frames in a row start it over (the grip or the hand moved)")
    min_z_base_m: float | None = Field(
        default=0.02,
        description="drop points below this height in base: the table the robot stands on (base z = 0 at its top); None keeps all",
    )


class SelfFilterConfig(BaseModel):
    """Removal of the robot's own points (the gripper enters the crop during the approach)."""

    model_config = ConfigDict(extra="forbid")
    enabled: bool = True
    margin_m: float = Field(default=0.02, ge=0.0, description="points nearer than this to a robot sphere are dropped")
    state_max_age_ms: float = Field(default=100.0, gt=0.0, description="older robot state is not trusted")
    remember_hidden_hand: bool = Field(
        default=False,
        description="keep the hand points of earlier frames that the arm now hides from the camera, so the planner's "
                    "clearances and grasping's hand filter still see fingers behind the arm "
                    "(services/perception/memory.py; ours, off by default until measured over whole suites; "
                    "false = the paper's per-frame clouds)")
    remember_hidden_object: bool = Field(
        default=False,
        description="... and the object points (off by default: the kept near part of an object stops the planner's "
                    "push, and the shallower pinches slid out)")
    hidden_max_age_s: float = Field(default=2.0, gt=0.0, description="... a hidden point goes this long after it was last seen")
    hidden_palm_still_m: float = Field(
        default=0.08, ge=0.0, description="... all go once the giver's palm has moved this far since (its keypoint jitters by 2-4 cm)")
    hidden_moved_share: float = Field(
        default=0.3, gt=0.0, le=1.0,
        description="... all go once the camera sees past this share of the remembered points it can check (the object moved)")
    hidden_margin_m: float = Field(
        default=0.02, ge=0.0,
        description="... a point is hidden when the robot's surface at its pixel is nearer than it by this (and seen past when farther)")
    require_state: bool = Field(
        default=False,
        description="true: publish nothing without fresh robot state; false: publish unfiltered and count no_robot_state",
    )


class NetConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    checkpoint: Path = Field(default=DEFAULT_MODEL, description="trained model (handover perception train)")
    device: str = Field(default="auto", pattern=r"^(auto|cpu|cuda(:\d+)?)$")
    threshold: float = Field(default=0.5, gt=0.0, lt=1.0)
    threads: int = Field(default=1, ge=1, le=64, description="torch CPU threads")
    union_skeleton: bool = Field(
        default=True,
        description="hand = net mask OR near the tracked skeleton (the radii below): fewer hand points called object",
    )
    union_finger_radius_m: float = Field(
        default=0.02, gt=0.0,
        description="skeleton radius of the union (tighter than the fallback's); 0.015 until the fourth-round net, "
                    "which calls more of the hand object and less of the object hand: with 0.02 it is better than "
                    "the third round at 0.015 on every held-out figure (services/perception/models/README.md)")
    union_palm_radius_m: float = Field(
        default=0.04, gt=0.0,
        description="palm sphere of the union (0.035 until the surface rule; 0.045 left 2 more of 80 held-out frames "
                    "with no object cloud: an object in the fist is inside the sphere)")
    gate_radius_m: float = Field(
        default=0.07, ge=0.0,
        description="the net's hand pixels count only within this of the skeleton (0 = no gate): it calls skin-coloured objects hand")
    gate_arm_margin_m: float = Field(default=0.01, ge=0.0, description="the gate's forearm cone is this much wider than depth_seg's")
    surface_tol_m: float = Field(
        default=0.003, ge=0.0,
        description="a point that only the skeleton calls hand goes back to the object when it lies within this of "
                    "the plane of the object points around it (segment.on_object_surface): the capsules and the "
                    "forearm cone also take the surface under and beside a finger or the sleeve (a book's face under "
                    "the thumb, a cereal box's side along the forearm); 0 = off (24 Dec, held-out set: hand IoU "
                    "0.776 -> 0.830, object points kept 78 -> 84 %, hand points called object 1.60 -> 1.64 %, "
                    "with union_palm_radius_m 0.035 -> 0.04)")
    dilate_cells: int = Field(
        default=0, ge=0, le=8,
        description="opt-in, 0 = off: the union's hand mask grown by this many ROI cells, the grown cells candidates "
                    "of the surface rule (89 % of the hand points still called object lie within 2 cells of the hand "
                    "mask, on the held-out set)")
    dilate_min_kept: float = Field(
        default=0.7, ge=0.0, le=1.0,
        description="... and only where the grown mask leaves this share of the object points in the crop: an "
                    "object seen only between the fingers is all boundary (without it 19 more of 80 held-out frames "
                    "had no object cloud)")
    hand_colours: int = Field(
        default=0, ge=0, le=8,
        description="opt-in, 0 = off (3 when on): the gated net's hand cells beyond the skeleton's capsules go to the "
                    "object when their colour is none of this many colours of the hand in this frame (k-means of the "
                    "cells both call hand; segment.off_colour): the net calls a cream bottle in a dark fist hand. "
                    "Held-out set: hand IoU 0.83 -> 0.88, object kept 84 -> 88.5 %, hand points called object 1.64 -> "
                    "1.19 %; but systematic seed 1 went 14 -> 10 of 15 (cereal-box drops; at margin 0: finger contacts)")
    hand_colour_min_share: float = Field(default=0.1, ge=0.0, lt=1.0,
                                         description="... a colour holding less of the hand's cells is not the hand's")
    hand_colour_light_weight: float = Field(default=0.5, ge=0.0, le=1.0,
                                            description="... CIELAB lightness weighted by this (shading changes it most)")
    hand_colour_spread: float = Field(default=3.0, gt=0.0,
                                      description="... off beyond this many times the hand cells' median distance to their colour")
    hand_colour_min_dist: float = Field(default=20.0, ge=0.0, description="... and beyond this distance (8-bit CIELAB units)")
    hand_colour_min_reference: int = Field(default=50, ge=1, description="... and only with this many hand cells to learn from")
    hand_colour_margin_m: float = Field(
        default=0.015, ge=0.0,
        description="... and only this far beyond the union's capsules: the object's surface next to the fingers "
                    "stays hand, as the planner's clearances were set with it")
    surface_radius_m: float = Field(default=0.02, gt=0.0, description="... the object points within this")
    surface_k: int = Field(default=20, ge=3, description="... this many of them (12: IoU 0.817 against 0.830)")
    surface_max_rms_m: float = Field(default=0.002, gt=0.0, description="... lying this flat (RMS from their plane)")
    surface_passes: int = Field(default=3, ge=1, description="... grown this many times (about surface_radius_m each; 1: IoU 0.794)")
    surface_max_candidates: int = Field(
        default=1500, ge=0,
        description="... and past this many candidate points it runs on every k-th row and column, each answering for its "
                    "block (0 = never): a frame where the net misses most of the hand took 35 ms with 5,800 candidates")


class ColorConfig(BaseModel):
    """Skin-colour thresholds in YCrCb (OpenCV's 8-bit ranges) for the colour fallback."""

    model_config = ConfigDict(extra="forbid")
    cr_min: int = 135
    cr_max: int = 180
    cb_min: int = 85
    cb_max: int = 135
    y_min: int = 40


class DepthSegConfig(BaseModel):
    """Keypoint-capsule fallback: points within this radius of the tracked hand skeleton are hand."""

    model_config = ConfigDict(extra="forbid")
    finger_radius_m: float = Field(default=0.045, gt=0.0, description="half a hand's width")
    palm_radius_m: float = Field(default=0.06, gt=0.0)
    forearm_m: float = Field(default=0.25, ge=0.0, description="extend the wrist-palm axis this far back (the forearm)")
    forearm_wrist_radius_m: float = Field(
        default=0.05, gt=0.0, description="the forearm cone's radius at the wrist (the sim's sleeved forearm: 4 cm)")
    forearm_radius_m: float = Field(
        default=0.12, gt=0.0, description="its radius forearm_m back: the extrapolated axis wobbles with tracker noise")
    forearm_elbow_radius_m: float = Field(
        default=0.06, ge=0.0, description="where the tracker gives the elbow, the cone runs along wrist-to-elbow and widens only to this (0 = ignore the elbow; held-out set, 23 Dec: 0.05-0.09 all better than the extrapolated cone, 0.06 gives the fewest hand points called object)")


class MatchConfig(BaseModel):
    """Body frames arrive late (the Kinect tracker: ~0.2 s); they are matched to RGBD by stamp.

    Default: no waiting. Each new RGBD frame is paired with the nearest body frame already
    received (within max_dt_ms), which is usually the one ~0.2 s older. Waiting for the exactly
    matching body frame would add the tracker's whole latency to every cloud and push clouds past
    the 0.3 s deadline (DESIGN) before grasping and planning even start. The price is a crop
    centred where the palm was 0.2 s ago: the planner only approaches once the palm is under
    2 cm/s, i.e. a few millimetres of offset inside a 20 cm crop. Set wait_ms = 300 and
    max_dt_ms = 40 for exact pairing.
    """

    model_config = ConfigDict(extra="forbid")
    max_dt_ms: float = Field(default=350.0, gt=0.0, description="body and rgbd stamps further apart do not match")
    wait_ms: float = Field(default=0.0, ge=0.0, description="how long an rgbd frame waits for its body frame")
    history: int = Field(default=32, ge=1, le=1024)


class SourceConfig(BaseModel):
    """Where frames come from: the bus (sim or another driver process), a recording, or hardware."""

    model_config = ConfigDict(extra="forbid")
    camera: Literal["bus", "replay", "realsense", "k4a"] = "bus"
    body: Literal["bus", "replay", "none"] = "bus"
    replay_path: Path | None = None
    replay_loop: bool = False
    camera_pose_file: Path | None = Field(default=None, description="camera pose in base (handover calibrate writes it)")
    width: int = 1280
    height: int = 720
    fps: int = 30
    publish_camera: bool = Field(default=True, description="publish driver frames on camera/rgbd and camera/body")


class PerceptionConfig(ServiceConfig):
    rate_hz: float = Field(default=100.0, gt=0, description="loop polls for frames this often; output follows the camera")
    segmenter: Literal["auto", "net", "color", "depth"] = Field(
        default="auto", description="auto: the net when its checkpoint exists, else the depth fallback"
    )
    crop: CropConfig = Field(default_factory=CropConfig)
    self_filter: SelfFilterConfig = Field(default_factory=SelfFilterConfig)
    net: NetConfig = Field(default_factory=NetConfig)
    color: ColorConfig = Field(default_factory=ColorConfig)
    depth_seg: DepthSegConfig = Field(default_factory=DepthSegConfig)
    match: MatchConfig = Field(default_factory=MatchConfig)
    source: SourceConfig = Field(default_factory=SourceConfig)
    net_input: int = Field(default=160, ge=32, le=1024, description="side of the square network input")
