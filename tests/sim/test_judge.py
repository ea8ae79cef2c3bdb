"""The episode judge on HandoverSim's rules: release, success, hand contact, drop, timeout."""

import numpy as np

from services.sim.config import JudgeConfig
from services.sim.judge import ContactSummary, Judge

GOAL = np.array([0.3, 0.0, 0.5])
DT = 0.002


def contacts(**kw) -> ContactSummary:
    base = dict(left_pad_object=False, right_pad_object=False, robot_object_other=False,
                robot_human_force=0.0, object_support=False, object_z=0.35, tcp=(0.6, 0.0, 0.35))
    base.update(kw)
    return ContactSummary(**base)


def run(judge: Judge, t0: float, t1: float, c: ContactSummary, presented=True, holds=None, attempts=1):
    events = []
    t = t0
    while t < t1 - 1e-9 and not judge.ended:
        t += DT
        h = (not judge.release_due) if holds is None else holds
        events += judge.update(t, c, presented=presented, human_holds=h, attempts=attempts)
    return events, t


def test_release_needs_both_pads_for_a_tenth_of_a_second():
    j = Judge(JudgeConfig(), GOAL)
    run(j, 0.0, 1.0, contacts())
    assert j.t_presented is not None and not j.release_due
    # one pad only: never
    run(j, 1.0, 2.0, contacts(left_pad_object=True))
    assert not j.release_due
    # both pads, but broken contact every 60 ms: never 0.1 s in a row
    t = 2.0
    for _ in range(10):
        _, t = run(j, t, t + 0.06, contacts(left_pad_object=True, right_pad_object=True))
        _, t = run(j, t, t + 0.01, contacts(left_pad_object=True))
    assert not j.release_due
    events, t = run(j, t, t + 0.2, contacts(left_pad_object=True, right_pad_object=True))
    assert j.release_due
    kinds = [e.kind for e in events]
    assert kinds == ["released"]
    assert abs(j.t_released - (t - 0.2) - 0.1) < 3 * DT


def test_success_carries_time_to_handover_and_attempts():
    j = Judge(JudgeConfig(), GOAL)
    events, t = run(j, 0.0, 1.5, contacts())
    assert [e.kind for e in events] == ["presented"]
    held = contacts(left_pad_object=True, right_pad_object=True)
    run(j, t, t + 0.15, held)
    assert j.release_due
    # carried towards the goal, then held there
    at_goal = contacts(left_pad_object=True, right_pad_object=True, tcp=tuple(GOAL + [0.05, 0, 0]))
    events, _ = run(j, t + 0.15, t + 1.0, at_goal, holds=False, attempts=2)
    end = [e for e in events if e.kind == "end"]
    assert len(end) == 1 and end[0].success and end[0].flags == ()
    assert end[0].attempts == 2
    assert abs(end[0].time_to_handover_s - (j.t_released - j.t_presented)) < 1e-9
    assert 1.55 < end[0].time_to_handover_s < 1.65  # presented at the first tick, released after 1.5 + 0.1 s


def test_scripted_hand_contact_fails_at_once():
    j = Judge(JudgeConfig(), GOAL)
    run(j, 0.0, 1.0, contacts())
    events, _ = run(j, 1.0, 1.1, contacts(robot_human_force=0.3, robot_human_pair="hand_link / human/index1"))
    end = [e for e in events if e.kind == "end"]
    assert end and end[0].success is False and "hand_contact" in end[0].flags
    assert j.ended
    # the log says which robot part touched which part of the giver, and when
    assert end[0].cause.startswith("hand contact: hand_link / human/index1 at t=1.0")


def test_drop_after_release():
    j = Judge(JudgeConfig(), GOAL)
    run(j, 0.0, 1.0, contacts())
    run(j, 1.0, 1.2, contacts(left_pad_object=True, right_pad_object=True))
    assert j.release_due
    # the gripper lets go and the object lands on the table
    events, _ = run(j, 1.2, 2.0, contacts(object_support=True, object_z=0.02), holds=False)
    end = [e for e in events if e.kind == "end"]
    assert end and end[0].flags == ("drop",) and not end[0].success
    # the log says which trigger released it and what the pads held when it fell
    assert j.release_cause == "pads"
    assert end[0].cause.startswith("drop: no pad on the object") and "released by pads" in end[0].cause


def test_no_drop_while_the_giver_holds_it():
    j = Judge(JudgeConfig(), GOAL)
    run(j, 0.0, 1.0, contacts(object_support=True, object_z=0.01), holds=True)
    assert not j.ended and j.flags == []


def test_timeout_counts_from_presentation():
    j = Judge(JudgeConfig(timeout_s=2.0), GOAL)
    run(j, 0.0, 5.0, contacts(), presented=False)
    assert not j.ended  # never presented: the clock has not started
    events, t = run(j, 5.0, 8.0, contacts())
    end = [e for e in events if e.kind == "end"]
    assert end and end[0].flags == ("timeout",)
    assert abs(end[0].t_s - (j.t_presented + 2.0)) < 2 * DT
    assert end[0].time_to_handover_s is None


def test_release_on_robot_contact_elsewhere_is_configurable():
    on = Judge(JudgeConfig(), GOAL)
    off = Judge(JudgeConfig(release_on_robot_contact=False), GOAL)
    for j in (on, off):
        events, _ = run(j, 0.0, 1.0, contacts(robot_object_other=True, robot_object_part="hand_link"))
    assert on.release_due and not off.release_due
    assert on.release_cause == "robot_contact" and off.release_cause == ""
    assert on.release_part == "hand_link"  # the log names the part that made the giver let go


def test_bare_hand_never_releases_and_times_out():
    j = Judge(JudgeConfig(timeout_s=1.0), GOAL, bare_hand=True)
    events, _ = run(j, 0.0, 3.0, contacts(left_pad_object=True, right_pad_object=True, object_support=True))
    assert not j.release_due
    assert [e.kind for e in events] == ["presented", "end"] and events[-1].flags == ("timeout",)
