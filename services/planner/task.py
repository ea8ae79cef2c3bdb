"""The handover task model: STRIPS-style actions checked in reverse order every planner tick.

Where it sits: the planner service (`services/planner/service.py`) turns the latest grasps,
clouds and robot state into an `Observation` (numbers and flags only) every tick;
`TaskModel.tick` turns that into a `Decision`: which action runs now and what it wants from
control (an `Intent`: a MotionCommand mode, a symbolic target such as ``"standoff"``, and a
gripper action). The service fills in the poses and publishes planner/command. Nothing here
knows about Zenoh, poses or the robot model. Whether the palm is still and whether the forearm
turns is measured in `giver_motion.py`.

After Robust Logical Dynamical Systems (Paxton et al. 2019), as the paper uses it: a small typed
world state of boolean predicates (`World`); actions with preconditions and effects over it; at
run time the actions are checked in *reverse* order of the task (the paper's four stages: wait at
home, approach, grasp, drop) and the first one whose preconditions hold runs. The paper's rule
("if the robot has an object in hand, it will put it down; if it has chosen a grasp and reached
its standoff, it will take the object; it approaches if the human's hand is there; else it
goes home and waits") is exactly that order. Adding an action is adding one `Action` subclass
to `ACTIONS` at its place in the task.

Choices written down here (the paper is silent on them):
- The approach starts only once the object is presented: the palm has moved slower than
  ``still_speed_mps`` (2 cm/s) for ``still_time_s`` (0.5 s), within ``present_reach_m``
  (0.9 m, the Panda's reach) of the robot's base. Once presented, the robot keeps
  following the hand reactively even when it moves again, until the hand is lost for
  ``hand_lost_s``.
- While the giver turns the object (the forearm's direction, the palm frame's x, averaged over
  the last ``turn_recent_s``, is ``turn_angle_deg`` from its average over the second before),
  the robot keeps clear
  (`HoldOff`, the clear pose) and approaches again ``turn_hold_s`` after it stops: the grasp
  chosen before is stale, and the forearm sweeps the space around the object. The palm's
  position says nothing here: it stays put while the arm turns about it. Where the tracker
  gives the elbow, the same test runs on the elbow-to-palm line too, at ``turn_elbow_angle_deg``
  over ``turn_elbow_recent_s`` (its baseline is four times the wrist's), and either detector
  holds the approach off (opt-in, ``turn_cloud_angle_deg``: also the hand cloud's principal
  axis, from the RGBD frames). A grasp does not start while turning either, even with the arm at
  its standoff; one already started runs on (open loop, as the paper's).
- Stale or future-stamped vision inputs (clouds, grasps) never start or continue an approach or
  a grasp: the robot holds where it is (`Pause`) while vision is stale (a dead camera or
  perception process says nothing about where the hand is), and goes home once fresh vision
  shows no hand for ``hand_lost_s``. Vision stale for ``vision_lost_home_s`` (3 s) while the
  robot holds no object sends it home (`VisionLost`): the arm itself may be what hides the
  hand from the camera (seen: the arm stopped in front of the camera on its way to a cereal
  box at 45 degrees, perception published nothing since its crop held no depth, and the
  robot paused there for the last 26 s of the episode); home is back towards the robot's base,
  away from where the hand was. A stale robot state holds the arm (`HoldStale`) whatever else
  is true.
- A grasp that closes on nothing (gripper width under ``empty_width_m`` and no grasp flag)
  opens, backs off to the standoff it came from (`Recover`) and then tries again; each grasp
  started counts one attempt (the paper reports 1.0 to 2.0 per object).
- Once held, the object is pulled back to the standoff (control's grasp_line retreat, or
  `Retreat`), carried to the drop pose near home (`Drop`; the sim's judge counts a success when
  the object is held by both fingers in its drop region), released after ``drop_dwell_s``
  (`Release`) if ``release_at_drop``, and the task ends (`Done`) until the next episode.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from typing import ClassVar, Literal

import numpy as np

from services.planner.giver_motion import StillnessDetector, TurnDetector

Mode = Literal["home", "track_pose", "follow_path", "grasp_line", "hold"]
Gripper = Literal["open", "close", "keep"]
Target = Literal["standoff", "grasp", "retreat", "clear", "drop"]


# --- parameters --------------------------------------------------------------------------------


@dataclass(frozen=True)
class TaskParams:
    """Thresholds of the task model (the service's config carries the same names)."""

    still_speed_mps: float = 0.02
    still_time_s: float = 0.5
    still_window_s: float = 1.0
    turn_angle_deg: float = 30.0
    turn_recent_s: float = 0.25
    turn_reference_s: float = 1.0
    turn_hold_s: float = 0.5
    turn_elbow_angle_deg: float = 12.0
    turn_elbow_recent_s: float = 0.2
    turn_cloud_angle_deg: float = 0.0
    turn_cloud_recent_s: float = 0.2
    hand_lost_s: float = 0.5
    vision_lost_home_s: float = 3.0
    present_reach_m: float = 0.9
    at_standoff_pos_m: float = 0.02
    at_standoff_rot_rad: float = 0.15
    retreat_tol_m: float = 0.03
    drop_tol_m: float = 0.05
    home_tol_rad: float = 0.05
    drop_dwell_s: float = 0.5
    release_at_drop: bool = True
    grasp_timeout_s: float = 6.0
    grasp_resume_s: float = 0.3
    recover_timeout_s: float = 4.0
    empty_width_m: float = 0.002
    open_width_m: float = 0.07


# --- observation and world state ---------------------------------------------------------------


@dataclass(frozen=True)
class Observation:
    """What the service measured this tick. Errors are None when the pose they refer to is unknown."""

    now_ns: int
    robot_fresh: bool
    vision_fresh: bool
    hand_visible: bool
    palm_position: tuple[float, float, float] | None = None
    palm_stamp_ns: int | None = None
    palm_axis: tuple[float, float, float] | None = None  # the palm frame's x: wrist to palm, along the forearm
    elbow_axis: tuple[float, float, float] | None = None  # elbow to palm, where the tracker gave the elbow
    hand_axis: tuple[float, float, float] | None = None  # the hand cloud's principal axis (`giver_motion.hand_cloud_axis`)
    has_grasp: bool = False
    standoff_pos_err_m: float | None = None
    standoff_rot_err_rad: float | None = None
    retreat_err_m: float | None = None
    drop_err_m: float | None = None
    home_err_rad: float | None = None
    gripper_width_m: float = 0.08
    grasped: bool = False
    # the grasp line can be walked from the arm's own configuration, not only from the
    # standoff's IK solution the checks used (the arm may have come to the standoff on another
    # IK branch, from which the line meets a joint limit: control refuses it)
    line_reachable: bool = True


@dataclass(frozen=True)
class World:
    """The symbolic state the actions' preconditions and effects are written over."""

    robot_fresh: bool = False
    vision_fresh: bool = False
    vision_lost: bool = False  # stale for vision_lost_home_s
    hand_present: bool = False
    presented: bool = False
    turning: bool = False
    has_grasp: bool = False
    at_standoff: bool = False
    gripper_open: bool = True
    holding: bool = False
    grasp_active: bool = False
    grasp_failed: bool = False
    retreated: bool = False
    at_drop: bool = False
    dwell_done: bool = False
    delivered: bool = False
    at_home: bool = False

    def satisfies(self, conditions: Mapping[str, bool]) -> bool:
        return all(getattr(self, k) == v for k, v in conditions.items())

    def apply(self, effects: Mapping[str, bool]) -> World:
        return replace(self, **dict(effects))


PREDICATES = tuple(f.name for f in fields(World))


@dataclass(frozen=True)
class Intent:
    """What an action wants from control; the service turns the symbolic target into a pose."""

    mode: Mode
    target: Target | None = None
    gripper: Gripper = "keep"


# --- actions -----------------------------------------------------------------------------------


class Action:
    """One STRIPS-style action: preconditions (any one clause), effects, and what it commands.

    ``pre`` is a disjunction of conjunctive clauses over `World` predicates; ``eff`` the
    predicates the action is expected to make true when it completes (used by `plan`).
    ``enter``/``step`` let an action change the task memory (attempt count, latches).
    """

    name: ClassVar[str]
    pre: ClassVar[tuple[Mapping[str, bool], ...]] = ({},)
    eff: ClassVar[Mapping[str, bool]] = {}
    intent: ClassVar[Intent]
    reason: ClassVar[str] = ""

    def applicable(self, w: World) -> bool:
        return any(w.satisfies(clause) for clause in self.pre)

    def enter(self, mem: Memory, w: World, obs: Observation) -> None:
        """Called on the tick this action takes over from another one."""

    def __init_subclass__(cls, **kw) -> None:
        super().__init_subclass__(**kw)
        for clause in (*cls.pre, cls.eff):
            unknown = set(clause) - set(PREDICATES)
            if unknown:
                raise TypeError(f"action {cls.__name__} names unknown predicates {sorted(unknown)}")


class WaitHome(Action):
    name = "wait_home"
    pre = ({},)
    eff = {"at_home": True}
    intent = Intent("home", None, "open")
    reason = "waiting at home for a presented object"


class Pause(Action):
    name = "pause"
    pre = ({"hand_present": True, "vision_fresh": False, "holding": False},)
    eff = {}
    intent = Intent("hold", None, "keep")
    reason = "vision inputs stale or stamped in the future: not approaching"


class VisionLost(Action):
    name = "vision_lost"
    pre = ({"vision_fresh": False, "vision_lost": True, "holding": False},)
    eff = {"at_home": True}
    intent = Intent("home", None, "open")
    reason = "vision stale for vision_lost_home_s: going home (the arm may hide the hand from the camera)"


class TrackObject(Action):
    name = "track_object"
    pre = (
        {"hand_present": True, "vision_fresh": True, "presented": True, "has_grasp": False,
         "holding": False, "grasp_failed": False},
    )
    eff = {}
    intent = Intent("track_pose", "clear", "open")
    reason = "no feasible grasp: tracking the object from a clear pose"


class HoldOff(Action):
    """The giver is turning the object (its forearm swings): keep clear until it stops. The
    grasp chosen before the turn is stale, and the forearm sweeps through the space around the
    object on its way (seen: a forearm swung up from horizontal into the gripper waiting above
    the cereal box at its standoff)."""

    name = "hold_off"
    pre = (
        {"hand_present": True, "vision_fresh": True, "presented": True, "turning": True,
         "holding": False, "grasp_active": False, "grasp_failed": False},
    )
    eff = {"turning": False}
    intent = Intent("track_pose", "clear", "open")
    reason = "the giver is turning the object: keeping clear until it stops"


class Approach(Action):
    name = "approach"
    pre = (
        {"hand_present": True, "vision_fresh": True, "presented": True, "has_grasp": True,
         "holding": False, "grasp_failed": False},
    )
    eff = {"at_standoff": True}
    intent = Intent("track_pose", "standoff", "open")
    reason = "approaching the standoff of the chosen grasp"


class Recover(Action):
    """The gripper closed on nothing: open, back off to the standoff, then try again."""

    name = "recover"
    pre = ({"grasp_failed": True, "holding": False},)
    eff = {"grasp_failed": False, "gripper_open": True, "at_standoff": True}
    intent = Intent("track_pose", "retreat", "open")
    reason = "grasp closed on nothing: opening and backing off to the standoff"


class Grasp(Action):
    """Open loop: straight to the grasp pose pushed forward, close, retreat (control's grasp_line)."""

    name = "grasp"
    pre = (
        {"grasp_active": True, "vision_fresh": True, "robot_fresh": True},
        # once the object is held, stale vision no longer matters: finish the retreat
        {"grasp_active": True, "holding": True, "robot_fresh": True},
        # the start: never while the giver turns the object (HoldOff keeps clear then; seen:
        # the arm reached its standoff 0.06 s after the hold-off fired, went in and met the
        # sleeve swinging up with the mayo bottle, twice in one run)
        {"at_standoff": True, "has_grasp": True, "hand_present": True, "presented": True,
         "vision_fresh": True, "turning": False,
         "robot_fresh": True, "gripper_open": True, "holding": False, "grasp_failed": False},
    )
    eff = {"holding": True, "retreated": True}
    intent = Intent("grasp_line", "grasp", "keep")
    reason = "grasping: straight line in, close, retreat"

    def enter(self, mem: Memory, w: World, obs: Observation) -> None:
        if not w.grasp_active:
            mem.attempts += 1
            mem.grasp_active = True
            mem.grasp_started_ns = obs.now_ns
            mem.latch_grasp = True


class Retreat(Action):
    name = "retreat"
    pre = ({"holding": True, "retreated": False, "grasp_active": False},)
    eff = {"retreated": True}
    intent = Intent("track_pose", "retreat", "keep")
    reason = "object in hand: pulling back to the standoff"


class Drop(Action):
    name = "drop"
    pre = ({"holding": True, "retreated": True, "grasp_active": False, "dwell_done": False},)
    eff = {"at_drop": True, "dwell_done": True}
    intent = Intent("home", "drop", "keep")
    reason = "carrying the object to the drop pose"


class Release(Action):
    name = "release"
    pre = ({"holding": True, "dwell_done": True, "grasp_active": False},)
    eff = {"holding": False, "delivered": True}
    intent = Intent("hold", None, "open")
    reason = "at the drop pose: releasing the object"

    def enter(self, mem: Memory, w: World, obs: Observation) -> None:
        # opening is the end of the task: from here on the gripper empties, and nothing must
        # read that as a failed grasp
        mem.delivered = True


class Done(Action):
    name = "done"
    pre = ({"delivered": True},)
    eff = {}
    intent = Intent("home", None, "open")
    reason = "handover complete"


class HoldStale(Action):
    name = "hold_stale"
    pre = ({"robot_fresh": False},)
    eff = {}
    intent = Intent("hold", None, "keep")
    reason = "robot state stale: holding"


# In the order of the task (the paper's figure: wait, approach, grasp, drop); `TaskModel` checks
# them from the end. HoldStale is last so that it wins whenever the robot state is stale.
ACTIONS: tuple[type[Action], ...] = (
    WaitHome, Pause, VisionLost, TrackObject, Approach, HoldOff, Recover, Grasp, Retreat, Drop, Release, Done, HoldStale,
)


# --- memory, stillness -------------------------------------------------------------------------


@dataclass
class Memory:
    """What the task model remembers between ticks (latches and the attempt count)."""

    attempts: int = 0
    grasp_active: bool = False
    grasp_started_ns: int = 0
    grasp_paused_ns: int | None = None  # a grasp held by Pause/HoldStale since then (may resume)
    grasp_failed: bool = False
    recover_started_ns: int = 0
    latch_grasp: bool = False  # set when a grasp starts: the service freezes the grasp poses
    presented: bool = False
    hand_last_seen_ns: int | None = None
    hand_present: bool = False  # as last judged on fresh vision
    vision_stale_since_ns: int | None = None
    drop_arrived_ns: int | None = None
    delivered: bool = False
    # Once back at the retreat pose with the object, it stays "retreated" while the object is
    # held: the drop carries it away from there, and a live test flipped Drop back to Retreat
    # every few ticks (seen: 25 s of drop/retreat chatter, then the timeout, object in hand).
    retreated_holding: bool = False
    action: str | None = None


@dataclass(frozen=True)
class Decision:
    action: str
    intent: Intent
    world: World
    attempts: int
    reason: str
    changed: bool
    latch_grasp: bool = False
    plan: tuple[str, ...] = field(default=())


# --- the model ---------------------------------------------------------------------------------


class TaskModel:
    """Reverse-order checking of `ACTIONS` over a `World` built from each tick's `Observation`."""

    def __init__(self, params: TaskParams | None = None, actions: tuple[type[Action], ...] = ACTIONS):
        self.params = params or TaskParams()
        self.actions = tuple(a() for a in actions)
        self.mem = Memory()
        self.still = StillnessDetector(self.params.still_speed_mps, self.params.still_time_s,
                                       self.params.still_window_s)
        self.turn = TurnDetector(self.params.turn_angle_deg, self.params.turn_recent_s,
                                 self.params.turn_reference_s, self.params.turn_hold_s)
        # the same test on the elbow-to-palm line: a 31 cm baseline, a quarter of the wrist's
        # angular noise, so a lower angle over fewer frames sees a turn sooner
        self.turn_elbow = TurnDetector(self.params.turn_elbow_angle_deg, self.params.turn_elbow_recent_s,
                                       self.params.turn_reference_s, self.params.turn_hold_s)
        # and on the hand cloud's principal axis: from the RGBD frames, not the body tracker
        self.turn_cloud = TurnDetector(self.params.turn_cloud_angle_deg, self.params.turn_cloud_recent_s,
                                       self.params.turn_reference_s, self.params.turn_hold_s)

    def reset(self) -> None:
        """A new episode: forget attempts, latches and the palm history."""
        self.mem = Memory()
        self._forget_motion()

    def _forget_motion(self) -> None:
        """The palm's and forearm's histories go (a new episode, or the hand lost)."""
        for detector in (self.still, self.turn, self.turn_elbow, self.turn_cloud):
            detector.reset()

    def choose(self, w: World) -> Action:
        for action in reversed(self.actions):
            if action.applicable(w):
                return action
        raise AssertionError("WaitHome has no preconditions, so some action always applies")

    def world(self, obs: Observation) -> World:
        """Update the memory from the observation and build this tick's predicates."""
        p, mem, now = self.params, self.mem, obs.now_ns
        if obs.hand_visible and obs.vision_fresh:
            mem.hand_last_seen_ns = now
            if obs.palm_position is not None:
                still = self.still.update(obs.palm_stamp_ns or now, obs.palm_position)
                # a hand at rest out of the arm's reach (the giver before the reach, seen still
                # at 1.2 m) is not a presented object: an approach started then meets the hand
                # halfway on its way in
                near = float(np.linalg.norm(np.asarray(obs.palm_position, dtype=float))) <= p.present_reach_m
                if still and near:
                    mem.presented = True
            if obs.palm_axis is not None:
                self.turn.update(obs.palm_stamp_ns or now, obs.palm_axis)
            if obs.elbow_axis is not None:
                self.turn_elbow.update(obs.palm_stamp_ns or now, obs.elbow_axis)
            if obs.hand_axis is not None:
                self.turn_cloud.update(obs.palm_stamp_ns or now, obs.hand_axis)
        vision_lost = False
        if obs.vision_fresh:
            hand_present = mem.hand_last_seen_ns is not None and now - mem.hand_last_seen_ns <= p.hand_lost_s * 1e9
            mem.hand_present = hand_present
            mem.vision_stale_since_ns = None
        else:
            # Vision itself is gone (stale or future-stamped: a camera or perception process
            # died, a link is down): nothing says the hand left, so the robot keeps holding where
            # it is (Pause) rather than swing home past the person; it goes home when fresh
            # vision shows no hand for hand_lost_s, or (VisionLost) when vision stays gone for
            # vision_lost_home_s, since the arm may be what hides the hand.
            hand_present = mem.hand_present
            if mem.vision_stale_since_ns is None:
                mem.vision_stale_since_ns = now
            vision_lost = p.vision_lost_home_s > 0 and now - mem.vision_stale_since_ns >= p.vision_lost_home_s * 1e9
        if not hand_present:
            mem.presented = False
            self._forget_motion()

        # the gripper's grasp flag decides: a letter or a card held between the pads reads under
        # empty_width_m (seen: a spoon held at 1.6 mm let go as "closed on nothing")
        holding = obs.grasped
        gripper_open = obs.gripper_width_m >= p.open_width_m
        at_standoff = (
            obs.standoff_pos_err_m is not None and obs.standoff_pos_err_m <= p.at_standoff_pos_m
            and obs.standoff_rot_err_rad is not None and obs.standoff_rot_err_rad <= p.at_standoff_rot_rad
            and obs.line_reachable
        )
        retreated = obs.retreat_err_m is not None and obs.retreat_err_m <= p.retreat_tol_m
        mem.retreated_holding = holding and (retreated or mem.retreated_holding)
        retreated = retreated or mem.retreated_holding
        at_drop = obs.drop_err_m is not None and obs.drop_err_m <= p.drop_tol_m
        at_home = obs.home_err_rad is not None and obs.home_err_rad <= p.home_tol_rad

        # the grasp in progress ends on success (held and pulled back), on closing on nothing,
        # or on its timeout
        if mem.grasp_active and mem.grasp_paused_ns is not None and (
                now - mem.grasp_paused_ns > p.grasp_resume_s * 1e9 or not gripper_open or holding):
            # held too long by stale inputs, or the fingers had begun to close (control would
            # reopen them on a new line): the grasp ends as an interrupted one always did
            mem.grasp_active = False
            mem.grasp_paused_ns = None
            mem.grasp_failed = not holding
            mem.recover_started_ns = now
        if mem.grasp_active:
            timed_out = now - mem.grasp_started_ns > p.grasp_timeout_s * 1e9
            empty = obs.gripper_width_m <= p.empty_width_m and not obs.grasped
            if (holding and retreated) or empty or timed_out:
                mem.grasp_active = False
                if not holding:
                    mem.grasp_failed = True
                    mem.recover_started_ns = now
        if mem.grasp_failed:
            recovered = gripper_open and retreated
            if recovered or now - mem.recover_started_ns > p.recover_timeout_s * 1e9 and gripper_open:
                mem.grasp_failed = False

        if holding and at_drop:
            if mem.drop_arrived_ns is None:
                mem.drop_arrived_ns = now
        else:
            mem.drop_arrived_ns = None
        dwell_done = mem.drop_arrived_ns is not None and now - mem.drop_arrived_ns >= p.drop_dwell_s * 1e9
        if not p.release_at_drop:
            dwell_done = False  # carry and hold at the drop pose; never open
        return World(
            robot_fresh=obs.robot_fresh,
            vision_fresh=obs.vision_fresh,
            vision_lost=vision_lost,
            hand_present=hand_present,
            presented=mem.presented,
            turning=any(d.turning(obs.palm_stamp_ns or now) for d in (self.turn, self.turn_elbow, self.turn_cloud)),
            has_grasp=obs.has_grasp,
            at_standoff=at_standoff,
            gripper_open=gripper_open,
            holding=holding and not mem.delivered,
            grasp_active=mem.grasp_active,
            grasp_failed=mem.grasp_failed,
            retreated=retreated,
            at_drop=at_drop,
            dwell_done=dwell_done,
            delivered=mem.delivered,
            at_home=at_home,
        )

    def tick(self, obs: Observation) -> Decision:
        w = self.world(obs)
        action = self.choose(w)
        mem = self.mem
        mem.latch_grasp = False
        changed = action.name != mem.action
        if changed:
            if (mem.grasp_active and action.name in ("pause", "hold_stale") and self.params.grasp_resume_s > 0
                    and w.gripper_open and not w.holding):
                # stale inputs hold the arm (control brakes the grasp line); a hold shorter than
                # grasp_resume_s resumes the same latched grasp (control replans the line from
                # where the arm stopped) instead of counting a failed try: on a loaded machine
                # a single late robot state (> 20 ms) interrupted most grasps. Only while the
                # fingers are still open: a line resumed after they began to close would reopen them
                if mem.grasp_paused_ns is None:
                    mem.grasp_paused_ns = obs.now_ns
            elif mem.grasp_active and action.name != "grasp":
                # the grasp was interrupted for good (the hand went, say): a failed try
                mem.grasp_active = False
                mem.grasp_paused_ns = None
                mem.grasp_failed = not w.holding
                mem.recover_started_ns = obs.now_ns
            action.enter(mem, w, obs)
        if action.name == "grasp":
            mem.grasp_paused_ns = None
        mem.action = action.name
        return Decision(
            action=action.name, intent=action.intent, world=w, attempts=mem.attempts,
            reason=action.reason, changed=changed, latch_grasp=mem.latch_grasp,
        )


def plan(world: World, goal: Mapping[str, bool], actions: tuple[type[Action], ...] = ACTIONS,
         max_depth: int = 8) -> tuple[str, ...] | None:
    """The symbolic plan: the shortest action sequence whose effects reach ``goal`` (BFS).

    The reactive loop does not need it (it re-checks every tick); it explains, in status and
    logs, what the robot expects to do next, e.g. approach -> grasp -> drop -> release.
    """
    insts = [a() for a in actions]
    frontier: deque[tuple[World, tuple[str, ...]]] = deque([(world, ())])
    seen = {world}
    while frontier:
        w, seq = frontier.popleft()
        if w.satisfies(goal):
            return seq
        if len(seq) >= max_depth:
            continue
        for a in insts:
            if a.eff and a.applicable(w):
                nxt = w.apply(a.eff)
                if nxt not in seen:
                    seen.add(nxt)
                    frontier.append((nxt, (*seq, a.name)))
    return None
