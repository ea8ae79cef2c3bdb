"""One planner tick, without the bus: messages in, a MotionCommand (and maybe a TaskStatus) out.

Where it sits: `services/planner/service.py` reads the latest grasping/grasps,
perception/clouds, robot/state and sim/episode messages and calls `Planner.tick` at the loop
rate; it publishes what comes back. Everything between is here, so that tests and
`bench/planner.py` can drive the planner with hand-built messages and a fake clock:

1. freshness (DESIGN deadlines on the clock in use: clouds and grasps 0.3 s, robot state 20 ms;
   anything stamped more than 5 ms in the future is refused and counted);
2. grasp selection (`select.select_grasp` with the Panda checks of `checks.RobotChecker`) while
   the robot is not executing a grasp, biased to the previous choice;
3. the task model (`task.TaskModel`) on an `Observation` of it all (at the standoff, whether
   the grasp line can be walked from the arm's own configuration: `line_reachable`);
4. the command of the chosen action, with the hand points (downsampled) and the giver's forearm
   as obstacles for control's collision policy (on the way to a standoff or the clear pose the
   object too, `with_object_obstacles`) and a 200 ms deadline. The approach is RMPflow's
   (`track_pose`) unless the straight joint line is blocked (a detour or an RRT), or RMPflow
   has stalled or reached the standoff on the wrong IK branch (`progress.py`): then control
   follows the checked joint path (`follow_path`).

The grasp the robot commits to is frozen when the grasp starts (control's grasp_line is open
loop): its pushed-in pose is the grasp_line target and its standoff the retreat pose, also the
pose `Recover` backs off to when the gripper closed on nothing.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from typing import NamedTuple

import numpy as np

from common import messages as m
from common.geometry import matrix_to_pose, pose_to_matrix
from common.robot.gripper import HAND_TCP_OFFSET
from common.robot.paths import densify
from services.planner.config import PlannerConfig
from services.planner.giver_motion import hand_cloud_axis
from services.planner.checks import RobotChecker
from services.planner.obstacles import (
    check_points,
    elbow_direction,
    forearm_frame,
    giver_arm_points,
    limit_push,
    limit_push_at_fingers,
    limit_push_at_palm,
    subsample,
    with_object_obstacles,
)
from services.planner.progress import ApproachProgress
from services.planner.select import Selection, SelectionWeights, clear_pose, pose_error, select_grasp
from services.planner.task import Decision, Observation, TaskModel

log = logging.getLogger(__name__)

# joint step of the paths handed to control (its safety layer refuses jumps over 0.5 rad)
FOLLOW_PATH_STEP_RAD = 0.25
HELD = "held"  # Selection.path_kind of a choice kept from an earlier tick, not checked on this one


class _Track(NamedTuple):
    """One grasp id as selection last saw it (`Planner._smoothed_set`)."""

    pose: np.ndarray    # (4, 4), position low-passed
    score: float        # low-passed
    seen_ns: int
    palm: np.ndarray    # the palm keypoint then
    width: float        # the published closing width then (0: nothing between the pads)


class _Counts:
    """Stand-in for `Service.metrics` when the planner runs outside a service (tests, bench)."""

    def __init__(self) -> None:
        self.counters: dict[str, int] = {}
        self.future_stamp_max_ms = 0.0

    def count(self, name: str, n: int = 1) -> None:
        self.counters[name] = self.counters.get(name, 0) + n

    def future_stamp(self, ahead_ms: float) -> None:
        self.future_stamp_max_ms = max(self.future_stamp_max_ms, ahead_ms)

    def latency_ms(self, value: float) -> None:
        """Latencies are the service's to report; offline ticks (bench, tests) drop them."""


@dataclass(frozen=True)
class Latched:
    grasp_id: int
    flipped: bool
    score: float
    pushed: np.ndarray
    standoff: np.ndarray
    grasp: np.ndarray  # (4, 4) the hand pose at closing, before the push
    width: float | None = None  # what grasping last measured between the pads (control closes early to it)


@dataclass(frozen=True)
class TickResult:
    command: m.MotionCommand
    status: m.TaskStatus | None
    decision: Decision
    selection: Selection | None
    fresh: dict[str, bool]


class Planner:
    """The planner's state across ticks: task model, previous choice, latched grasp, IK seeds."""

    def __init__(self, config: PlannerConfig | None = None, checker: RobotChecker | None = None,
                 metrics=None):
        self.config = config or PlannerConfig()
        self.metrics = metrics or _Counts()
        self.weights = self.config.weights()
        self._weights_unfloored = replace(self.weights, min_score=0.0)
        self.checker = checker or RobotChecker(self.config.check_params())
        self.kin = self.checker.kin
        q_home = np.asarray(self.kin.limits.q_home, dtype=np.float64)
        self.q_home = q_home
        self.home_hand = self.kin.fk(q_home, "hand")
        tcp_home = self.kin.fk(q_home, "tcp")
        self.drop_pose = tcp_home.copy()
        if self.config.drop_position is not None:
            self.drop_pose[:3, 3] = self.config.drop_position
        self.task = TaskModel(self.config.task_params())
        self.reset()

    def reset(self) -> None:
        """A new episode: forget the task, the previous choice, the latched grasp and every
        grasp id's memory (the grasping service numbers a new episode's grasps from 0 again)."""
        self.task.reset()
        self.checker.forget()
        self.prev_standoff: np.ndarray | None = None
        self.prev_key: tuple[int, bool] | None = None
        self._tracks: dict[int, _Track] = {}
        self.selection: Selection | None = None
        self.latched: Latched | None = None
        self._last_status: tuple | None = None
        self._hand_axis: np.ndarray | None = None  # the hand cloud's last principal axis (its sign)
        self._presented_ns: int | None = None  # when the task model first judged the object presented
        # the joint path control follows while the straight line is blocked (a detour or an RRT),
        # or while RMPflow's approach has stalled (`progress.py`): (key, path)
        self._follow: tuple[tuple[int, bool], np.ndarray] | None = None
        self._progress = ApproachProgress(self.config.approach_stall_s, self.config.approach_stall_progress_m)
        self._stalled: tuple[int, bool] | None = None  # the grasp whose approach follows its straight path
        self._found: tuple[Selection, int] | None = None  # the last feasible choice and when
        # grasps that closed on nothing: (grasp pose (4, 4) in base, giver's palm then, stamp)
        self._failed: list[tuple[np.ndarray, np.ndarray, int]] = []
        # the giver's palm poses of the last forearm_history_s: (source stamp, pose (4, 4))
        self._palms: list[tuple[int, np.ndarray]] = []
        self.held = False  # this tick approaches the last feasible choice, not a freshly checked one
        self._seq = 0

    # -- freshness --

    def _fresh(self, msg: m.Message | None, deadline_s: float, name: str, now_ns: int) -> bool:
        if msg is None:
            return False
        age_s = (now_ns - msg.header.stamp_ns) * 1e-9
        if age_s < -self.config.future_tolerance_s:
            self.metrics.future_stamp(-age_s * 1e3)
            self.metrics.count(f"future_{name}")
            return False
        if age_s > deadline_s:
            self.metrics.count(f"stale_{name}")
            return False
        return True

    # -- the tick --

    def _recent_palms(self, clouds: m.HandObjectClouds) -> list[np.ndarray]:
        """The palm poses of the frames before this one within ``forearm_history_s`` (oldest
        first), and this frame's pose remembered for the next ticks."""
        stamp = clouds.header.stamp_ns
        horizon = stamp - int(self.config.forearm_history_s * 1e9)
        earlier = [T for s, T in self._palms if horizon <= s < stamp]
        if not self._palms or self._palms[-1][0] != stamp:
            self._palms.append((stamp, forearm_frame(clouds)))
        self._palms = [(s, T) for s, T in self._palms if s >= horizon]
        return earlier

    def tick(self, now_ns: int, grasps: m.GraspSet | None, clouds: m.HandObjectClouds | None,
             state: m.RobotState | None, episode: list[m.EpisodeEvent] | tuple = ()) -> TickResult:
        cfg = self.config
        for ev in episode:
            if ev.event == "start":
                log.info("episode %s (%s) started: task reset", ev.scenario, ev.object)
                self.reset()

        fresh = {
            "robot": self._fresh(state, cfg.robot_deadline_s, "robot_state", now_ns),
            "clouds": self._fresh(clouds, cfg.vision_deadline_s, "clouds", now_ns),
            "grasps": self._fresh(grasps, cfg.vision_deadline_s, "grasps", now_ns),
        }
        vision_fresh = fresh["clouds"] and fresh["grasps"]
        hand = np.zeros((0, 3), np.float32) if clouds is None else np.asarray(clouds.hand_points)
        hand_visible = clouds is not None and len(hand) >= cfg.min_hand_points
        arm = giver_arm_points(clouds, cfg, self._recent_palms(clouds)) if hand_visible else np.zeros((0, 3), np.float32)
        obstacles = np.concatenate([subsample(hand, cfg.max_obstacle_points).astype(np.float32, copy=False), arm])

        q = None if state is None else np.asarray(state.q, dtype=np.float64)
        T_hand = None if q is None else self.kin.fk(q, "hand")
        busy = self.task.mem.grasp_active or (state is not None and state.grasped)

        # grasp selection: only on fresh inputs, and not while a grasp is being executed. An
        # empty grasp set goes through it too: the chosen grasp stays a candidate while it is
        # missing (`_smoothed_set`) and a failed tick holds the choice (`_hold_choice`), as for a
        # set that left the choice out (seen: on the mayo bottle held flat the refined set was
        # empty one frame in three, and each empty set dropped the approach to tracking)
        sel: Selection | None = None
        # the score floor's clock (`_weights_now`): the task model's judgement of the last tick
        if not self.task.mem.presented:
            self._presented_ns = None
        elif self._presented_ns is None:
            self._presented_ns = now_ns
        if fresh["robot"] and vision_fresh and hand_visible and not busy:
            self.checker.update(q, check_points(clouds, cfg, arm))
            poses, scores, ids = self._smoothed_set(now_ns, grasps, clouds)
            keep = ~self._near_failed(now_ns, poses, np.asarray(clouds.palm.position, dtype=np.float64))
            if not keep.all():
                self.metrics.count("skipped_failed_grasp", int((~keep).sum()))
                poses, scores, ids = poses[keep], scores[keep], ids[keep]
            sel = select_grasp(poses, scores, self.prev_standoff, self.home_hand, self._weights_now(now_ns), ids=ids,
                               prev_key=self.prev_key, checker=self.checker)
            if not sel.found:
                for reason, n in sel.rejected.items():
                    self.metrics.count(f"rejected_{reason}", n)
            if not sel.found or sel.key != self.prev_key:
                # the previous choice failed its checks this tick: hold it briefly rather than
                # drop to tracking or switch to another grasp (see _hold_choice)
                held = self._hold_choice(now_ns, sel)
                if held is not sel and sel.found:
                    self.metrics.count("switch_deferred")
                sel = held
            if sel.found and sel.path_kind != HELD:
                self.prev_standoff, self.prev_key = sel.standoff, sel.key
                self._found = (sel, now_ns)
        self.held = sel is not None and sel.found and sel.path_kind == HELD
        self.selection = sel

        obs = self._observation(now_ns, fresh, vision_fresh, hand_visible, clouds, sel, state, T_hand, q)
        decision = self.task.tick(obs)
        self._watch_progress(now_ns, decision, sel, obs, q)
        if decision.changed and decision.action == "recover" and self.latched is not None and clouds is not None:
            self._failed.append((self.latched.grasp, np.asarray(clouds.palm.position, dtype=np.float64), now_ns))
            # nor is it held or favoured as the previous choice (`_hold_choice`, switch_margin)
            self.prev_key, self._found = None, None
        if decision.latch_grasp and sel is not None and sel.found and not self.held:
            pushed = sel.pushed
            if clouds is not None and sel.grasp is not None:
                pushed = limit_push(sel.grasp, sel.pushed, np.asarray(clouds.object_points), cfg.push_palm_margin_m,
                                    cfg.push_backoff_max_m)
                if cfg.push_finger_margin_m is not None:
                    pushed = limit_push_at_fingers(sel.grasp, pushed, np.asarray(clouds.object_points),
                                                   cfg.push_finger_margin_m)
                pushed = limit_push_at_palm(sel.grasp, pushed, np.asarray(clouds.palm.position),
                                            cfg.push_giver_palm_clearance_m)
            track = self._tracks.get(sel.grasp_id)
            width = min(track.width, 0.08) if track is not None and track.width > 0.0 else None
            self.latched = Latched(sel.grasp_id, sel.flipped, sel.score, pushed, sel.standoff, sel.grasp, width)

        command = self._command(now_ns, decision, sel, clouds, obstacles, np.concatenate([hand, arm]), T_hand)
        status = self._status(now_ns, decision, sel)
        return TickResult(command, status, decision, sel, fresh)

    def _watch_progress(self, now_ns: int, decision: Decision, sel: Selection | None, obs: Observation,
                        q: np.ndarray | None) -> None:
        """Latch a stalled approach onto its checked straight joint path (`progress.py`), and
        release it once the arm is at the path's end (RMPflow takes the last centimetres), the
        choice changes, or what is left of the path is no longer clear of the hand.

        While latched, a tick whose checks do not pass the choice (it is only held: a tick's hand
        noise, a new IK solution of the standoff from here) keeps the path as long as the rest of
        it keeps the path clearance from this tick's hand points; so does a pause or a stale
        robot state (the arm holds still; body tracking loses the hand for a few frames now and
        then). Seen: the path given up 0.2 s after it started, every time, and RMPflow back in
        the same joint-limit trap 7 cm short of the standoff until the episode timed out.
        """
        if decision.action in ("pause", "hold_stale"):
            return  # the arm holds where it is, on the path: take it up again afterwards
        if decision.action != "approach":
            self._progress.reset()
            self._stalled = None
            return
        if self._stalled is not None:
            following = (sel is not None and sel.found and sel.key == self._stalled
                         and sel.path_kind in ("straight", HELD)
                         and self._follow is not None and self._follow[0] == self._stalled)
            at_end = following and q is not None and float(np.max(np.abs(q - self._follow[1][-1]))) < 0.02
            if following and not at_end and (
                    sel.path_kind == "straight"  # this tick's checks passed the line from here
                    or self.checker.rest_of_path_free(self._follow[1], self.checker.p.clearance_hysteresis_m)):
                if sel.path_kind == HELD:
                    self.metrics.count("follow_path_kept")
                return
            # at the end of the path, another choice, or the hand moved into what is left of it:
            # back to RMPflow, which avoids the hand points as it goes (a joint path does not),
            # or to the detour or RRT logic
            self._stalled, self._follow = None, None
            self._progress.reset()
            return
        if sel is None or not sel.found or obs.standoff_pos_err_m is None:
            return  # (a held choice has no standoff error)
        err = obs.standoff_pos_err_m + 0.1 * (obs.standoff_rot_err_rad or 0.0)
        far = obs.standoff_pos_err_m > self.task.params.at_standoff_pos_m
        stalled = self._progress.update(now_ns * 1e-9, sel.key, err) and far
        if (stalled or not obs.line_reachable) and sel.path_kind == "straight" and sel.path is not None:
            self._stalled = sel.key
            self.metrics.count("approach_stalled")
            log.info("approach %s %.0f cm from the standoff: following the checked joint path",
                     "stalled" if stalled else "on an IK branch the grasp line cannot be walked from,",
                     100 * obs.standoff_pos_err_m)

    def _hold_choice(self, now_ns: int, other: Selection) -> Selection:
        """The previous choice failed its checks this tick: keep approaching it, briefly.

        The checks fail transiently while the arm moves in (a joint-space line that grazes the
        hand's clearance by a millimetre of depth noise, an RRT out of time, the tick's budget
        spent before the chosen grasp was reached, the grasp missing from one message). Dropping
        to the tracking pose for that tick, or switching to the next grasp in cost order (often
        the same grasp flipped, a half turn of the wrist away), throws the arm 10-20 cm and a
        radian back and restarts the approach, which then never converges (measured: the choice
        changed every 0.3-0.5 s and the arm never came within 2 cm of a standoff). So for
        ``keep_choice_s`` after it last passed, the last feasible choice is kept where it was (not
        carried with the palm: its pose from body tracking is far noisier than half a second of
        hand motion); ``other`` (a different feasible grasp, or the failed selection) is taken
        only after that. Safety is unchanged: control still avoids the hand points, and no grasp
        starts from a held choice (its standoff error is not reported; see `_observation`).

        Opt-in, ``switch_score_gap`` > 0: a feasible ``other`` scoring that much more than the
        held choice is taken at once, one way only (seen: a dish bowl approached for 2 s on a
        kept grasp scored 0.01 while rim grasps at 0.4-0.5 passed one tick in five, then
        dropped). Off by default: at 0.2 the household runs scored 86 % against 83 %, but three
        of five systematic runs had a hand contact under the turning cereal box (README).
        """
        if (self._found is None or now_ns - self._found[1] > self.config.keep_choice_s * 1e9
                or self._found[0].key != self.prev_key):
            return other
        old = self._found[0]
        gap = self.config.switch_score_gap
        if (gap > 0 and other.found and other.score is not None and old.score is not None
                and other.score >= old.score + gap):
            self.metrics.count("switch_to_better")
            return other
        self.metrics.count("held_choice")
        return replace(old, path=None, path_kind=HELD, rejected=dict(other.rejected))

    def _near_failed(self, now_ns: int, poses: np.ndarray, palm: np.ndarray) -> np.ndarray:
        """(N,) True for the grasps next to one that closed on nothing, which the next attempt skips.

        The paper retries after a grasp closes on nothing; retrying the same grasp on a held
        object that has not moved closes on nothing again (seen: one banana grasp tried 15
        times in 30 s, its pads closing 6 cm short of the object every time). A failed grasp
        is remembered for ``failed_grasp_memory_s`` while the giver's palm stays within
        ``keep_missing_palm_m`` of where it was (past that the object has moved and the place
        may be good again); a grasp whose position is within ``failed_grasp_radius_m`` of it and
        whose approach axis is within ``failed_grasp_angle_deg`` is skipped, either way round
        about its z (a flip closes the same fingers on the same place).
        """
        cfg = self.config
        horizon = cfg.failed_grasp_memory_s * 1e9
        self._failed = [f for f in self._failed if now_ns - f[2] <= horizon
                        and float(np.linalg.norm(palm - f[1])) <= cfg.keep_missing_palm_m]
        near = np.zeros(len(poses), dtype=bool)
        if not self._failed or not len(poses):
            return near
        cos_max = np.cos(np.radians(cfg.failed_grasp_angle_deg))
        for grasp, _, _ in self._failed:
            close = np.linalg.norm(poses[:, :3, 3] - grasp[:3, 3], axis=1) <= cfg.failed_grasp_radius_m
            aligned = poses[:, :3, 2] @ grasp[:3, 2] >= cos_max
            near |= close & aligned
        return near

    def _weights_now(self, now_ns: int) -> SelectionWeights:
        """The selection's weights for this tick: with the score floor (``min_score``) until
        ``min_score_patience_s`` after the object was presented, without it after that.

        Early in a presentation the set often holds a near-zero grasp that is feasible and near
        while the better ones are blocked by the hand for a moment; taken, those failed half the
        time (ours: of 299 recorded attempts, the 31 on grasps scored under 0.05 started 2-6 s
        after the presentation succeeded 45 %, the rest 88 %). Waiting a little for the set to
        change costs less than a drop. A floor for the whole episode waited on objects that have
        nothing better (the mayo bottle at 90 degrees: `min_score_share`'s timeouts), hence the
        patience. Opt-in (``selection.min_score``, 0 by default): four runs with it at 0.05 did
        not score above the code without it (config.py)."""
        w = self.weights
        if w.min_score <= 0 or self._presented_ns is None:
            return w
        if now_ns - self._presented_ns < w.min_score_patience_s * 1e9:
            return w
        return self._weights_unfloored

    def _smoothed_set(self, now_ns: int, grasps: m.GraspSet, clouds: m.HandObjectClouds):
        """The grasp set as selection sees it: smoothed per grasp id, plus the remembered choice.

        - Positions are low-passed per id in the base frame (``pose_memory``): the refinement
          moves each grasp by up to 2 cm a frame to explore, which would shake the standoff the
          robot tracks and the cost (by ~0.04 on the home term). Rotations are taken as they come
          (the refinement does not perturb them). Not in the palm frame: the palm pose from body
          tracking jumps by ~2 cm and ~20 degrees from frame to frame (measured in the sim), and a
          filter in its frame would carry those jumps into grasps that are steady in base (the
          grasping service refines in base, as the paper does).
        - Scores are low-passed per id (``score_memory``).
        - The grasping service publishes its best 100 of a larger refined set, so the chosen
          grasp can drop out of one message and come back in the next: it stays a candidate
          for ``keep_missing_s`` after it was last seen, where it was, re-checked like any other;
          and past that for as long as the giver's palm stays within ``keep_missing_palm_m`` of
          where it was when the grasp was last seen: the hand, and so the object, has not moved
          (ours: the refinement replaces grasp ids within 0.7 s on the banana held upright, and
          each loss of the chosen id switched the robot to another grasp, 4-16 cm and 20-120
          degrees away, while the hand was still; the palm keypoint jitters by up to 3 cm about
          a still hand, and the task model's stillness test, a 1 s velocity fit, flickers too
          often to gate this). Not a choice whose last published width was 0: the latest cloud
          put nothing between its pads, and the refinement dropped it for that (ours: such kept
          choices were executed 0.3-6 s later in 15 of 178 recorded attempts, and 12 of those
          failed, 6 of them drops; `dropped_empty_choice` in metrics/planner). With
          ``keep_missing_min_points`` > 0 (opt-in; off by default: the runs with it on did not
          score above the code without it, README "Runs of 24 Dec"), nor one whose place holds
          fewer than ``keep_missing_min_points`` of this cloud's object points between
          its pads, or with more than two inside the open gripper: the object turned or slid
          while the palm keypoint stayed within ``keep_missing_palm_m`` (ours: over 689 recorded
          attempts, the 132 that started with no object point between the pads succeeded 25 % of
          the time, the rest 68 %; in the drops looked at, a fork and two pairs of scissors, the
          palm met the object's end and the giver let go before the fingers closed; a container,
          a bowl and the T-shirt were grasped from a kept pose the latest cloud put inside them).
        """
        w, cfg = self.weights, self.config
        poses = np.array(grasps.poses, dtype=np.float64).reshape(-1, 4, 4)
        raw = np.asarray(grasps.scores, dtype=np.float64).reshape(-1)
        ids = np.asarray(grasps.ids, dtype=np.int64).reshape(-1)
        widths = np.asarray(grasps.widths, dtype=np.float64).reshape(-1)
        scores = raw.copy()
        palm = np.asarray(clouds.palm.position, dtype=np.float64)
        tracks = {}
        for r, gid in enumerate(ids.tolist()):
            old = self._tracks.get(gid)
            if old is not None:
                poses[r, :3, 3] = cfg.pose_memory * old.pose[:3, 3] + (1.0 - cfg.pose_memory) * poses[r, :3, 3]
                scores[r] = w.score_memory * old.score + (1.0 - w.score_memory) * raw[r]
            tracks[gid] = _Track(poses[r], float(scores[r]), now_ns, palm, float(widths[r]))
        chosen = None if self.prev_key is None else self.prev_key[0]
        if chosen is not None and chosen not in tracks and chosen in self._tracks:
            last = self._tracks[chosen]
            still_there = cfg.keep_missing_palm_m > 0 and float(np.linalg.norm(palm - last.palm)) <= cfg.keep_missing_palm_m
            if last.width <= 0.0:
                # its last evaluation found nothing between the pads (the refinement keeps such a
                # grasp a few clouds on its smoothed score, then drops it): it left the set for
                # that, not because it fell out of the best 100
                self.metrics.count("dropped_empty_choice")
            elif not self._holds_object(last.pose, clouds):
                # where it was, this cloud puts no object point between its pads, or puts the
                # object inside the gripper: the object has turned or shifted under a palm
                # keypoint that stayed put
                self.metrics.count("dropped_off_object_choice")
            elif now_ns - last.seen_ns <= cfg.keep_missing_s * 1e9 or still_there:
                tracks[chosen] = last
                poses = np.concatenate([poses, last.pose[None]])
                scores = np.concatenate([scores, [last.score]])
                ids = np.concatenate([ids, [chosen]])
                self.metrics.count("kept_missing_grasp")
        self._tracks = tracks  # only this set's ids (and a missing choice): bounded
        return poses, scores, ids

    def _holds_object(self, grasp: np.ndarray, clouds: m.HandObjectClouds) -> bool:
        """What grasping asks of every grasp it publishes, on this cloud: at least
        ``keep_missing_min_points`` of the object points between the pads of ``grasp`` (the open
        gripper's closing region), and none inside the open gripper itself past two strays
        (its palm and finger boxes; grasping's ``object_core_tolerance`` is 0)."""
        from common.robot import gripper as gr

        need = self.config.keep_missing_min_points
        if need <= 0:
            return True
        obj = np.asarray(clouds.object_points, dtype=np.float64).reshape(-1, 3)
        if len(obj) < need or int(gr.points_in_closing_region(grasp, obj).sum()) < need:
            return False
        return int(gr.points_in_gripper(grasp, obj).sum()) <= gr.PINCH_STRAY_POINTS

    def _observation(self, now_ns, fresh, vision_fresh, hand_visible, clouds, sel, state, T_hand, q):
        standoff = None
        if self.task.mem.grasp_active and self.latched is not None:
            standoff = self.latched.standoff
        elif sel is not None and sel.found and not self.held:
            standoff = sel.standoff  # a held choice has no standoff error: no grasp starts from it
        s_err = r_err = retreat_err = drop_err = home_err = None
        if T_hand is not None:
            if standoff is not None:
                s_err, r_err = pose_error(T_hand, standoff)
            if self.latched is not None:
                retreat_err = pose_error(T_hand, self.latched.standoff)[0]
            drop_err = float(np.linalg.norm(pose_to_matrix(state.ee_pose)[:3, 3] - self.drop_pose[:3, 3]))
            home_err = float(np.max(np.abs(q - self.q_home)))
        line_reachable = True
        if (standoff is not None and not self.task.mem.grasp_active and s_err is not None and q is not None
                and s_err <= self.task.params.at_standoff_pos_m and r_err <= self.task.params.at_standoff_rot_rad):
            # at the standoff: is the line walkable from here? (control walks it from the arm's
            # configuration; the checks walked it from their IK solution of the standoff)
            line_reachable = self.checker.grasp_line(sel.standoff, sel.grasp, sel.pushed, q) is not None
            if not line_reachable:
                self.metrics.count("line_unreachable_here")
        palm = None if clouds is None else clouds.palm.position
        elbow = None if clouds is None else elbow_direction(clouds)
        hand_axis = None
        if clouds is not None and self.config.task.turn_cloud_angle_deg > 0:
            hand_axis = hand_cloud_axis(np.asarray(clouds.hand_points), self._hand_axis)
            self._hand_axis = hand_axis
        return Observation(
            line_reachable=line_reachable,
            now_ns=now_ns, robot_fresh=fresh["robot"], vision_fresh=vision_fresh, hand_visible=hand_visible,
            palm_position=palm, palm_stamp_ns=None if clouds is None else clouds.header.stamp_ns,
            palm_axis=None if clouds is None else tuple(pose_to_matrix(clouds.palm)[:3, 0]),
            elbow_axis=None if elbow is None else tuple(elbow),
            hand_axis=None if hand_axis is None else tuple(hand_axis),
            has_grasp=sel is not None and sel.found,
            standoff_pos_err_m=s_err, standoff_rot_err_rad=r_err, retreat_err_m=retreat_err,
            drop_err_m=drop_err, home_err_rad=home_err,
            gripper_width_m=0.0 if state is None else float(state.gripper_width),
            grasped=False if state is None else bool(state.grasped),
        )

    def _command(self, now_ns, decision: Decision, sel, clouds, obstacles, keep_clear, T_hand) -> m.MotionCommand:
        """keep_clear: every hand point and the forearm (the clear pose keeps away from them)."""
        cfg, intent = self.config, decision.intent
        mode, target, retreat, path, grasp_id, width = intent.mode, None, None, None, None, None
        if intent.target == "standoff" and sel is not None and sel.found:
            target, grasp_id = sel.standoff, sel.grasp_id
            if sel.path_kind == HELD and self._follow is not None and self._follow[0] == sel.key:
                mode, path = "follow_path", self._follow[1]  # keep following the checked path
            elif sel.path_kind in ("via", "rrt") or (self._stalled == sel.key and sel.path is not None):
                # the straight line is blocked (or RMPflow's approach stalled): follow the checked
                # path, the same one every tick while it lasts, so control is not handed a new
                # (random) path each time
                if self._follow is None or self._follow[0] != sel.key:
                    # a straight path or a detour is its corners only: control takes no jumps
                    # over 0.5 rad
                    self._follow = (sel.key, densify(sel.path, FOLLOW_PATH_STEP_RAD))
                mode, path = "follow_path", self._follow[1]
            else:
                self._follow = None
        elif intent.target == "grasp" and self.latched is not None:
            target, retreat, grasp_id = self.latched.pushed, self.latched.standoff, self.latched.grasp_id
            width = self.latched.width
        elif intent.target == "retreat" and self.latched is not None:
            target, grasp_id = self.latched.standoff, self.latched.grasp_id
        elif intent.target == "clear" and clouds is not None:
            target = clear_pose(np.asarray(clouds.object_points), keep_clear,
                                toward=np.array([0.0, 0.0, 0.0]), distance_m=cfg.track_distance_m,
                                clearance_m=cfg.checks.standoff_clearance_m + 0.05,
                                object_clearance_m=cfg.track_object_clearance_m)
        elif intent.target == "drop" and cfg.drop_position is not None and T_hand is not None:
            mode = "track_pose"
            # keep the current orientation; put the tcp (not the hand frame) on the drop position
            target = T_hand.copy()
            target[:3, 3] = self.drop_pose[:3, 3] - HAND_TCP_OFFSET * T_hand[:3, 2]
        if mode in ("track_pose", "grasp_line") and target is None:
            mode = "hold"  # nothing to go to this tick: stop rather than guess
        if intent.target in ("standoff", "clear") and target is not None and clouds is not None:
            obstacles = with_object_obstacles(obstacles, np.asarray(clouds.object_points), target, T_hand,
                                              cfg.object_obstacle_points, cfg.object_obstacle_until_m)
        self._seq += 1
        return m.MotionCommand(
            # the camera frame this command was computed from: latency is traced from it
            header=m.Header(stamp_ns=now_ns, seq=self._seq, frame_id="base",
                            source_stamp_ns=None if clouds is None else
                            (clouds.header.source_stamp_ns or clouds.header.stamp_ns)),
            mode=mode,
            target=None if target is None else matrix_to_pose(target),
            retreat=None if retreat is None else matrix_to_pose(retreat),
            path=None if path is None else np.ascontiguousarray(path, dtype=np.float64),
            gripper=intent.gripper,
            obstacles=obstacles if len(obstacles) else None,
            deadline_ns=now_ns + int(cfg.command_deadline_s * 1e9),
            grasp_id=grasp_id,
            grasp_width=width if mode == "grasp_line" else None,
        )

    def _status(self, now_ns, decision: Decision, sel) -> m.TaskStatus | None:
        if self.latched is not None and decision.action in ("grasp", "retreat", "recover", "drop", "release"):
            gid, score = self.latched.grasp_id, self.latched.score
        elif sel is not None and sel.found:
            gid, score = sel.grasp_id, sel.score
        else:
            gid, score = None, None
        reason = decision.reason
        if sel is not None and not sel.found and sel.rejected:
            reason += " (" + ", ".join(f"{k} {v}" for k, v in sorted(sel.rejected.items())) + ")"
        key = (decision.action, gid, decision.attempts)
        if key == self._last_status:
            return None
        self._last_status = key
        return m.TaskStatus(
            header=m.Header(stamp_ns=now_ns, frame_id="base"), state=decision.action, grasp_id=gid,
            grasp_score=score, attempts=decision.attempts, reason=reason[:256],
        )
