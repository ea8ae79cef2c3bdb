"""Configuration of the planner service (`handover-planner`): one pydantic model, TOML-readable.

Every weight, clearance, rate and threshold of the task model and the grasp selection lives here;
`task_params()`, `weights()` and `check_params()` hand the pure cores their plain dataclasses.
Defaults are the paper's where it gives a value (weights, 10 cm standoff, 5 cm push, ~10 Hz),
DESIGN.md's for deadlines, and ours elsewhere (said so in each description).

    handover-planner --set selection.w_home=3 --set checks.ik_mode=paper --sim-time
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from common.service import ServiceConfig
from services.planner.checks import CheckParams
from services.planner.select import SelectionWeights
from services.planner.task import TaskParams


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid")


class SelectionConfig(_Section):
    w_s: float = Field(1.0, ge=0, description="weight of the score-below-s_min penalty (paper: 1)")
    w_q: float = Field(0.1, ge=0, description="orientation weight inside d(x1, x2) (paper: 0.1)")
    w_home: float = Field(5.0, ge=0, description="bias toward the home pose (paper: 5)")
    w_prev: float = Field(5.0, ge=0, description="bias toward the previous choice (paper: 5)")
    s_min: float = Field(0.5, ge=0, le=1, description="minimum acceptable grasp score (ours)")
    standoff_m: float = Field(0.10, gt=0, le=0.3, description="standoff distance back along the grasp z (paper: 10 cm)")
    push_m: float = Field(0.05, ge=0, le=0.1, description="push into the object along z before closing (paper: 5 cm; 2 cm measured on 24 Dec: household 23 + 19 of 52 against 20 + 19, systematic 14 + 12 of 30 against 14 + 14, three cereal-box grasps nearer the fingertips squeezed out; README short table)")
    flip: bool = Field(True, description="also try every grasp turned 180 degrees about its z")
    score_memory: float = Field(0.7, ge=0, lt=1, description="per-grasp-id score smoothing: s = m * s_prev + (1 - m) * s_new (ours; 0 = raw scores)")
    switch_margin: float = Field(0.03, ge=0, description="hysteresis: the previous choice ranks as if this much cheaper (ours; 0 = the paper)")
    min_score_share: float = Field(0.0, ge=0, le=1, description="opt-in, 0 = off: candidates scoring under this share of the set's best are not taken (ours: over 300 recorded attempts of 24 Dec, those under a quarter of the best succeeded 54 % of the time, those within three quarters of it 84 %; at 0.25, three runs of 24 Dec 10:31-10:48: systematic 13 and 12 of 15 against 12 and 15, household seed 0 20 of 26 against 23, no cereal-box drop on seed 0 but the mayo bottle at 90, a pen, a towel timing out while the robot waited for a better grasp, median time 7.7 s on seed 0 against 5.2; README short table)")
    min_score: float = Field(0.0, ge=0, le=1, description="opt-in, 0 = off: no candidate scoring under this is taken until min_score_patience_s after the object was presented (ours: of 299 grasp attempts in 13 recorded runs of 24 Dec, those on grasps scored under 0.05 and started 2-6 s after the presentation succeeded 45 % of the time, the rest 88 %; at 0.05 / 3 s, 24 Dec 13:19-13:4x: systematic 13, 12 and 12 of 15 against 15, 14 and 12 without it, two hand contacts (pads on the giver's palm and little finger as the cereal box turned) and two mayo-bottle timeouts, household seed 0 22 of 26 against 20 and 23: off; README short table)")
    min_score_patience_s: float = Field(3.0, ge=0, description="how long after the object was presented min_score holds; after that any feasible grasp may be taken (the mayo bottle at 90 degrees has nothing better for 10-20 s; a floor without an end timed it out: min_score_share)")


class ChecksConfig(_Section):
    standoff_clearance_m: float = Field(0.05, ge=0, description="arm-to-hand clearance at the standoff and on the joint path")
    line_clearance_m: float = Field(0.015, ge=0, description="arm-to-hand clearance on the grasp line")
    closing_clearance_m: float = Field(0.01, ge=0, description="no hand point within this of the volume the pads sweep when they close, at the grasp and at the end of the push (ours: closing would pinch a thumb beside the object); a new choice needs clearance_hysteresis_m more")
    line_step_m: float = Field(0.015, gt=0, description="spacing of the IK'd points on the grasp line")
    ik_mode: Literal["batched", "paper"] = Field("batched", description="batched: one IK call for all candidates; paper: one at a time with a time limit (Trac-IK style)")
    paper_ik_time_s: float = Field(0.005, gt=0, description="time limit of one IK in paper mode (Trac-IK's default 5 ms)")
    path_clearance_m: float = Field(0.03, ge=0, description="arm-to-hand clearance on the joint path to the standoff (ours: the path only has to be collision-free with a margin; control's collision policy keeps its own distance on the way)")
    path_step_rad: float = Field(0.04, gt=0, description="joint step of the straight-line path check")
    rrt_time_s: float = Field(0.1, gt=0, description="RRT-Connect time limit in a tick where no candidate has a straight joint path (ours: on the bench scene that needs one our RRT finds its path in about 60% of tries in 50 ms, 80% in 100 ms)")
    max_rrt_per_tick: int = Field(1, ge=0, description="RRT-Connect calls allowed per tick (each at the end of the tick, for the cheapest candidates whose straight line and detour were blocked)")
    via_waypoints: int = Field(64, ge=0, description="random waypoints (and home) tried for a two-segment detour when the straight line is blocked, all in one batched check (ours; 0 = straight line or RRT only)")
    max_via_per_tick: int = Field(0, ge=0, description="candidates per tick that get the detour search (0 = off, the default: on the sim scenes 4 takes feasible_found from 0.97 to 1.0, but in the evaluation a detour took the arm through a 2-rad sweep toward a far standoff while the giver's hand turned, and it touched the sleeve; on until the giver's body is in the path checks at your own risk)")
    rrt_backoff_ticks: int = Field(5, ge=1, description="a candidate whose RRT failed gets only the straight-line check for this many ticks (ours: otherwise the cheapest candidate's failing RRT takes every tick's budget)")
    max_checked: int = Field(64, ge=1, description="candidates checked per tick (after IK) before giving up")
    ik_pos_tol_m: float = Field(1e-3, gt=0, description="IK position tolerance (planning needs mm, not microns)")
    ik_rot_tol_rad: float = Field(1e-2, gt=0, description="IK rotation tolerance")
    ik_iters: int = Field(20, ge=1, description="damped-least-squares iterations per tick (anytime: unconverged targets go on from there next tick)")
    ik_restarts: int = Field(0, ge=0, description="IK rounds from perturbed seeds for the failures, within the tick")
    ik_fail_reseed: int = Field(3, ge=1, description="ticks a grasp may fail IK before it restarts from a perturbed seed")
    ik_chunk: int = Field(16, ge=0, description="first batched IK call: this many cheapest candidates; then 4x bigger batches only while none passed (0 = all in one call)")
    clearance_hysteresis_m: float = Field(0.005, ge=0, description="the grasp chosen last tick may keep each clearance minus this (a new one must keep it whole); for the closing region, a new choice needs this more instead")
    use_table: bool = Field(True, description="reject configurations whose spheres come near the table")
    table: tuple[float, float, float, float, float] = Field((-0.30, 1.00, -0.70, 0.70, 0.0), description="table top x_min, x_max, y_min, y_max, z in base (the sim's cell)")
    table_clearance_m: float = Field(0.02, ge=0, description="arm-to-table clearance")
    tick_budget_s: float = Field(0.04, gt=0, description="candidate checks per tick stop after this (at least one is checked; past it only the cheapest candidate waiting for an RRT gets one, at most rrt_time_s): the loop keeps its 15 Hz but in ticks where no candidate has a straight path")
    precheck_margin_m: float = Field(0.003, ge=0, description="the checks that need no IK (the gripper's spheres at the standoff and along the grasp line, from the poses alone) reject only what misses its clearance by more than this (ours: covers the IK and line-walk tolerances; the exact checks decide the rest)")
    ik_first_iters: int = Field(8, ge=1, description="IK iterations every batched target gets first; the unconverged get the rest of ik_iters only when the checks reach one of them (ours: converging standoffs need at most 7 on the sim scenes)")


class TaskConfig(_Section):
    still_speed_mps: float = Field(0.02, gt=0, description="palm slower than this counts as still")
    still_time_s: float = Field(0.5, ge=0, description="for this long before the approach starts")
    still_window_s: float = Field(1.0, gt=0, description="window of the least-squares palm velocity (ours: 1 s keeps the fit's noise under 1 cm/s with ~1 cm body-tracking jitter at 15 Hz)")
    turn_angle_deg: float = Field(30.0, ge=0, description="the giver's forearm direction (the palm frame's x) averaged over turn_recent_s this far from its average over the turn_reference_s before: the object is being turned, and the approach holds off at the clear pose (ours: a forearm swung up into the gripper at its standoff; 0 = off)")
    turn_recent_s: float = Field(0.25, gt=0, description="... the recent average (the direction swings 15-20 degrees per frame on a still hand)")
    turn_reference_s: float = Field(1.0, gt=0, description="... the reference average before it")
    turn_hold_s: float = Field(0.5, ge=0, description="... and the approach resumes this long after the last turning frame")
    turn_elbow_angle_deg: float = Field(12.0, ge=0, description="the same test on the direction from the tracked elbow to the palm, where the body tracker gives the elbow (a 31 cm baseline against the wrist's 8 cm: 2-3 degrees of noise per frame in the sim against 15-20; ours: the wrist test fired 0.8 s into a 1 s turn, 20 ms before the sleeve met the gripper; 0 = off)")
    turn_elbow_recent_s: float = Field(0.2, gt=0, description="... its recent average (3 frames at 15 Hz)")
    turn_cloud_angle_deg: float = Field(0.0, ge=0, description="opt-in, 0 = off: the same test on the principal axis of the hand cloud, from the RGBD frames (about a third of the body tracker's latency, 2-3 degrees of noise on a still hand in the sim; ours: on the mayo bottle turned to 90 degrees it passed 15 degrees 0.2 s into the turn, while the elbow test fired late or not before the grasp started; at 12, 24 Dec: the reactivity rows 15 of 18 against 12, no contact against 1, but the systematic suite 9 and 11 of 15 on seeds 0 and 1 against 13 and 14-15, with hold-offs on rows held still: the cloud's shape changes with what the approaching gripper hides, not only with the forearm, README)")
    turn_cloud_recent_s: float = Field(0.2, gt=0, description="... its recent average (3 ticks at 15 Hz)")
    hand_lost_s: float = Field(0.5, ge=0, description="hand unseen this long: the task goes back to waiting")
    vision_lost_home_s: float = Field(3.0, ge=0, description="vision (clouds or grasps) stale this long while no object is held: go home instead of holding (ours: the arm stopped in front of the camera, perception's crop held no depth, and the robot held there for 26 s; 0 = hold for as long as vision is stale)")
    present_reach_m: float = Field(0.9, gt=0, description="a still palm farther than this from the robot's base is not presenting (ours: the giver's hand at rest before the reach is still too)")
    at_standoff_pos_m: float = Field(0.02, gt=0, description="standoff reached within this distance ...")
    at_standoff_rot_rad: float = Field(0.15, gt=0, description="... and this angle: start the grasp")
    retreat_tol_m: float = Field(0.03, gt=0, description="back at the retreat pose within this distance")
    drop_tol_m: float = Field(0.05, gt=0, description="tcp within this distance of the drop pose counts as there")
    home_tol_rad: float = Field(0.05, gt=0)
    drop_dwell_s: float = Field(0.5, ge=0, description="hold at the drop pose this long before releasing")
    release_at_drop: bool = Field(True, description="open the gripper at the drop pose (False: carry and hold)")
    grasp_timeout_s: float = Field(6.0, gt=0, description="a grasp not done after this counts as failed")
    grasp_resume_s: float = Field(0.3, ge=0, description="a grasp held by stale inputs (pause, hold_stale) no longer than this resumes; longer counts as a failed try (ours; 0 = every interruption fails)")
    recover_timeout_s: float = Field(4.0, gt=0)
    empty_width_m: float = Field(0.002, ge=0, description="closed this far with no grasp flag: closed on nothing")
    open_width_m: float = Field(0.07, gt=0, le=0.08, description="opened at least this far counts as open")


class PlannerConfig(ServiceConfig):
    rate_hz: float = Field(15.0, gt=0, description="planner loop and command rate (paper: about 10 Hz)")
    vision_deadline_s: float = Field(0.3, gt=0, description="clouds and grasps older than this are stale (DESIGN)")
    robot_deadline_s: float = Field(0.02, gt=0, description="robot state older than this is stale (DESIGN)")
    command_deadline_s: float = Field(0.2, gt=0, description="deadline_ns = now + this on every command (DESIGN)")
    future_tolerance_s: float = Field(0.005, ge=0, description="inputs stamped further in the future are refused (DESIGN)")
    min_hand_points: int = Field(20, ge=1, description="fewer hand points than this: no hand")
    max_obstacle_points: int = Field(500, ge=1, description="hand points sent to control as obstacles (downsampled)")
    object_obstacle_points: int = Field(200, ge=0, description="object points added to control's obstacles on the way to a standoff or the clear pose (ours: the palm swept into a held cereal box's corner on the way and the giver let go; 0 = off)")
    object_obstacle_until_m: float = Field(0.08, ge=0, description="... until the tcp is this near the standoff, where the grasp's approach corridor is known free of the object (their repulsion would hold the gripper off the standoff)")
    max_check_points: int = Field(400, ge=1, description="hand points used in the collision checks (downsampled)")
    palm_radius_m: float = Field(0.05, ge=0, description="the giver's palm, mostly hidden behind the object it holds, joins the hand points as a sphere of this radius about the palm keypoint (ours: a pad met the palm on the cereal box's far face; the sim's palm is 9.4 x 8 x 2.8 cm; 4 cm until 23 Dec, when pads met the palm's rim 4.9-5.9 cm from the keypoint under a T-shirt and a mayo bottle lying on it; 0 = off)")
    forearm_radius_m: float = Field(0.04, ge=0, description="the giver's forearm, unseen by the camera crop, joins the hand points as a cylinder of this radius along the palm frame's -x (ours; 0 = off)")
    forearm_from_m: float = Field(0.06, ge=0, description="the forearm cylinder starts this far behind the palm keypoint")
    forearm_to_m: float = Field(0.34, ge=0, description="and ends this far behind it (a 26 cm forearm and the sleeve)")
    forearm_history_s: float = Field(0.3, ge=0, description="the forearm is every cylinder of the frames this recent (ours: its direction comes from the wrist and palm keypoints and swings by 20 degrees from frame to frame, 10 cm at the elbow; seen: the palm met a sleeve the current frame had put elsewhere; 0 = this frame's only)")
    forearm_history_deg: float = Field(8.0, ge=0, description="... each at least this far in direction from the ones kept (nearer ones add points, not cover)")
    pose_memory: float = Field(0.7, ge=0, lt=1, description="per-grasp-id position smoothing in the base frame (ours; 0 = raw poses)")
    keep_choice_s: float = Field(0.5, ge=0, description="when the previous choice fails its checks, keep approaching it (where it was) for this long after it last passed, rather than switch to another grasp or drop to tracking (ours; 0 = the paper: re-choose every tick); no grasp starts from a held choice")
    switch_score_gap: float = Field(0.0, ge=0, description="opt-in, 0 = off (always hold): ... but a different feasible grasp scoring this much more than the held choice is taken at once (ours: a dish bowl was approached for 2 s on a kept grasp scored 0.01 while rim grasps at 0.4-0.5 passed now and then, each deferred by the hold, and it dropped; at 0.2, 24 Dec 14:53-16:50: household 89 of 104 in four runs against 83 % in the seven before, the book no longer timing out, systematic 41 of 45 as before, but a hand contact in three of its five systematic runs (none in the three before it), pads on the giver's palm and little finger under the turning cereal box from grasps switched to, two of them then kept while missing with nothing between their pads; off until that is understood; README)")
    keep_missing_s: float = Field(1.0, ge=0, description="keep the chosen grasp as a candidate this long after the grasp set dropped it (where it was last seen)")
    keep_missing_palm_m: float = Field(0.05, ge=0, description="... and past that while the giver's palm stays within this distance of where it was when the grasp was last seen: the object has not moved (ours; the palm keypoint jitters by up to 3 cm about a still hand; 0 = only keep_missing_s)")
    keep_missing_min_points: int = Field(0, ge=0, description="opt-in, 0 = off: ... and only while this many of the cloud's object points lie between its open pads where it was last seen, and no more than two inside the open gripper (ours: kept choices with none between the pads were executed and failed 3 times in 4, the palm meeting the object that had turned or slid under a still palm keypoint; 0 = neither test; on, with push_finger_margin_m 0.005, eight runs of 24 Dec did not score above the code without them, README, Runs of 24 Dec)")
    failed_grasp_memory_s: float = Field(10.0, ge=0, description="a grasp that closed on nothing is skipped (with its neighbours) by the next attempts for this long, while the giver's palm stays within keep_missing_palm_m of where it was (ours: the paper retries, and the same grasp on an unmoved object misses again; 0 = retry anything)")
    failed_grasp_radius_m: float = Field(0.02, ge=0, description="grasps this near a failed one count as the same grasp")
    failed_grasp_angle_deg: float = Field(20.0, ge=0, le=180, description="... with their approach axes this close")
    push_palm_margin_m: float = Field(0.025, ge=0, description="the push stops this short of the object points in front of the palm reaching it (ours: the unseen near part of an object: measured 11-18 mm of a letter, a towel, a book nearer the palm than their clouds; 15 mm still let the palm touch)")
    push_backoff_max_m: float = Field(0.017, ge=0, description="where the palm is nearer the object than push_palm_margin_m even at the grasp pose, the grasp backs off along its z by up to this, keeping 15 mm of fingertip on the object's near end (ours: the giver lets go on 0.1 s of palm contact, before the fingers close; 17 mm keeps grasping's contact centre, the pads' middle, 10 mm inside the fingertips; 0 = never behind the grasp)")
    push_finger_margin_m: float | None = Field(None, ge=0, description="opt-in, None = off: the push stops this short of object points in front of the open fingertips (ours: pushed fingertips met a plate's face, a bowl's wall, cloth on the palm, and the giver let go with the fingers open; 0.005 tried, README)")
    push_giver_palm_clearance_m: float = Field(0.04, ge=0, description="the push stops before the fingertips come this close to the giver's palm keypoint (ours: the palm under an object is hidden from the camera; 0 = off)")
    approach_stall_s: float = Field(1.0, ge=0, description="an approach whose standoff error has not fallen by approach_stall_progress_m for this long follows the checked straight joint path to the standoff's IK solution (control's follow_path) instead of RMPflow's pull, until the arm is at its end (ours: RMPflow settled 5-32 cm short beside a joint limit on a newspaper, a letter and a pillow; 0 = off)")
    approach_stall_progress_m: float = Field(0.01, gt=0, description="... progress (m, the position error plus 0.1 m per radian of orientation error) that counts")
    track_distance_m: float = Field(0.25, gt=0, description="distance of the clear tracking pose from the object")
    track_object_clearance_m: float = Field(0.05, ge=0, description="the clear tracking pose backs off until the open gripper (hand frame to fingertips) keeps this from every object point (ours: set back from the centroid alone, the fingers reached into a large object's near part, and the giver let go on the palm's touch)")
    drop_position: tuple[float, float, float] | None = Field(None, description="drop position of the tcp in base; None = the tcp at home (control's home mode)")
    selection: SelectionConfig = Field(default_factory=SelectionConfig)
    checks: ChecksConfig = Field(default_factory=ChecksConfig)
    task: TaskConfig = Field(default_factory=TaskConfig)

    def weights(self) -> SelectionWeights:
        return SelectionWeights(**self.selection.model_dump())

    def check_params(self) -> CheckParams:
        return CheckParams(**self.checks.model_dump())

    def task_params(self) -> TaskParams:
        return TaskParams(**self.task.model_dump())
