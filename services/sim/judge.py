"""The episode judge, on HandoverSim's rules (Chao et al. 2022; REFERENCES.md), so our success
rates mean what theirs mean.

Pure: it sees one `ContactSummary` per control tick (computed by the world from MuJoCo's
contact list) and the giver's phase, and says when the human should let go and how the episode
ended. Rules:

- release: the giver lets go once both finger pads have touched the object for
  `release_contact_s` (0.1 s) without a break, or (HandoverSim's second trigger, on by default)
  the robot has touched it elsewhere for as long;
- success: after the release, both pads touch the object and the tcp stays within
  `goal_radius_m` (0.15 m) of the goal for `success_hold_s` (0.1 s);
- hand_contact: any robot geom touching any human geom with force > 0, at any time;
- drop: the object touches the table or floor (or falls below the table top) while the giver
  does not hold it and the pads do not both touch it;
- timeout: `timeout_s` after the hand was presented.

The first failure ends the episode (HandoverSim terminates there too); the outcome carries
every flag raised on the way, the time from presentation to release, and the grasp attempts.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from services.sim.config import JudgeConfig

TABLE_TOP_Z = 0.0


@dataclass(frozen=True)
class ContactSummary:
    """What the judge needs from one tick of physics."""

    left_pad_object: bool  # left finger pad touches the handed object
    right_pad_object: bool
    robot_object_other: bool  # a robot geom other than the pads touches the object
    robot_human_force: float  # largest normal force of a robot-human contact (N), 0 if none
    object_support: bool  # the object touches the table, the floor or the bin
    object_z: float  # lowest point (or centre) height of the object in base
    tcp: tuple[float, float, float]  # tcp position in base
    robot_human_pair: str = ""  # "robot geom / human geom" of the strongest robot-human contact
    robot_object_part: str = ""  # a robot geom other than the pads touching the object

    @property
    def both_pads(self) -> bool:
        return self.left_pad_object and self.right_pad_object


@dataclass(frozen=True)
class JudgeEvent:
    kind: str  # presented | released | end
    t_s: float
    success: bool | None = None
    flags: tuple[str, ...] = ()
    time_to_handover_s: float | None = None
    attempts: int = 0
    # why a release or a drop happened, for the log ("pads", "robot_contact"; a drop: what the
    # pads were touching and how long after the release it fell)
    cause: str = ""


@dataclass
class Judge:
    cfg: JudgeConfig
    goal: np.ndarray  # (3,) drop-region centre in base
    timeout_s: float = 30.0
    bare_hand: bool = False
    t_presented: float | None = None
    t_released: float | None = None
    flags: list[str] = field(default_factory=list)
    ended: bool = False
    success: bool | None = None
    release_due: bool = False
    release_cause: str = ""  # pads | robot_contact (HandoverSim's second trigger)
    release_part: str = ""  # robot_contact: the robot geom that touched the object
    drop_cause: str = ""
    contact_cause: str = ""  # the first robot-human contact: which geoms, when, how hard
    _pads_since: float | None = None
    _other_since: float | None = None
    _goal_since: float | None = None

    def __post_init__(self) -> None:
        self.goal = np.asarray(self.goal, dtype=np.float64)
        if self.cfg.timeout_s is not None:
            self.timeout_s = self.cfg.timeout_s

    def _flag(self, name: str) -> None:
        if name not in self.flags:
            self.flags.append(name)

    def update(self, t: float, c: ContactSummary, presented: bool, human_holds: bool,
               attempts: int = 0) -> list[JudgeEvent]:
        """Advance to time t (s); returns the events of this tick (presented, released, end)."""
        if self.ended:
            return []
        events: list[JudgeEvent] = []
        if presented and self.t_presented is None:
            self.t_presented = t
            events.append(JudgeEvent("presented", t))

        if c.robot_human_force > 0.0:
            if "hand_contact" not in self.flags:
                since = "" if self.t_presented is None else f", {t - self.t_presented:.2f} s after the presentation"
                self.contact_cause = (f"{c.robot_human_pair or 'robot / human'} at t={t:.2f} s"
                                      f"{since}, {c.robot_human_force:.1f} N")
            self._flag("hand_contact")

        if not self.bare_hand:
            self._update_release(t, c, human_holds, events)
            if not human_holds and not c.both_pads and (c.object_support or c.object_z < TABLE_TOP_Z - 0.01):
                if "drop" not in self.flags:
                    pads = "one pad" if (c.left_pad_object or c.right_pad_object) else "no pad"
                    after = "" if self.t_released is None else f" {t - self.t_released:.2f} s after the release"
                    by = self.release_cause or "?"
                    if self.release_part:
                        by += f": {self.release_part}"
                    self.drop_cause = f"{pads} on the object{after} (released by {by})"
                self._flag("drop")
            if self.t_released is not None and not human_holds:
                near = np.linalg.norm(np.asarray(c.tcp) - self.goal) <= self.cfg.goal_radius_m
                if c.both_pads and near:
                    if self._goal_since is None:
                        self._goal_since = t
                    if t - self._goal_since >= self.cfg.success_hold_s - 1e-9:
                        self.success = True
                else:
                    self._goal_since = None

        if self.t_presented is not None and t - self.t_presented >= self.timeout_s and self.success is None:
            self._flag("timeout")

        failed = bool(self.flags)
        if self.success or (failed and (self.cfg.end_on_failure or "timeout" in self.flags)):
            self.ended = True
            if self.success is None:
                self.success = False
            if self.success and self.flags:
                # A flag raised on the way (with end_on_failure off) spoils the success.
                self.success = False
            tth = None
            if self.t_presented is not None and self.t_released is not None:
                tth = self.t_released - self.t_presented
            events.append(JudgeEvent("end", t, success=self.success, flags=tuple(self.flags),
                                     time_to_handover_s=tth, attempts=attempts, cause=self.end_cause))
        return events

    @property
    def end_cause(self) -> str:
        """What went wrong, for the log: the drop's cause and the first hand contact."""
        parts = ([f"drop: {self.drop_cause}"] if self.drop_cause else []) + (
            [f"hand contact: {self.contact_cause}"] if self.contact_cause else [])
        return "; ".join(parts)

    def _update_release(self, t: float, c: ContactSummary, human_holds: bool, events: list[JudgeEvent]) -> None:
        if self.t_released is not None or not human_holds:
            return
        self._pads_since = (self._pads_since if self._pads_since is not None else t) if c.both_pads else None
        other = c.robot_object_other and self.cfg.release_on_robot_contact
        self._other_since = (self._other_since if self._other_since is not None else t) if other else None
        hold = self.cfg.release_contact_s - 1e-9
        by_pads = self._pads_since is not None and t - self._pads_since >= hold
        by_other = self._other_since is not None and t - self._other_since >= hold
        if by_pads or by_other:
            self.release_due = True
            self.t_released = t
            self.release_cause = "pads" if by_pads else "robot_contact"
            self.release_part = "" if by_pads else c.robot_object_part
            events.append(JudgeEvent("released", t, cause=self.release_cause))
