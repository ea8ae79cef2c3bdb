"""The task model: reverse-order action choice, stillness, stale inputs, retries, the full episode."""

from __future__ import annotations

import numpy as np
import pytest

from services.planner.task import (
    ACTIONS, Action, Intent, Observation, StillnessDetector, TaskModel, TaskParams, TurnDetector, World,
    plan,
)

MS = 1_000_000

# The states of the paper's task figure (wait, approach, grasp, drop) plus the reactive branches.
BASE = dict(robot_fresh=True, vision_fresh=True)
CASES = [
    ("wait_home", dict()),
    ("wait_home", dict(hand_present=True, has_grasp=True)),  # hand there but not yet still
    ("approach", dict(hand_present=True, presented=True, has_grasp=True)),
    ("track_object", dict(hand_present=True, presented=True, has_grasp=False)),
    ("grasp", dict(hand_present=True, presented=True, has_grasp=True, at_standoff=True)),
    ("grasp", dict(grasp_active=True, hand_present=True)),
    ("recover", dict(grasp_failed=True, hand_present=True, presented=True, has_grasp=True)),
    ("retreat", dict(holding=True, gripper_open=False)),
    ("drop", dict(holding=True, retreated=True, hand_present=True, presented=True, has_grasp=True,
                  at_standoff=True, gripper_open=False)),
    ("release", dict(holding=True, retreated=True, at_drop=True, dwell_done=True, gripper_open=False)),
    ("done", dict(delivered=True, hand_present=True, presented=True, has_grasp=True)),
    ("hold_off", dict(hand_present=True, presented=True, has_grasp=True, turning=True)),
    ("grasp", dict(grasp_active=True, hand_present=True, presented=True, turning=True)),  # open loop: no hold-off
    # ...but a grasp does not start while the object turns, even at the standoff
    ("hold_off", dict(hand_present=True, presented=True, has_grasp=True, at_standoff=True, turning=True)),
    ("pause", dict(hand_present=True, presented=True, has_grasp=True, vision_fresh=False)),
    ("vision_lost", dict(hand_present=True, presented=True, has_grasp=True, vision_fresh=False, vision_lost=True)),
    ("retreat", dict(holding=True, gripper_open=False, vision_fresh=False, vision_lost=True)),
    ("hold_stale", dict(robot_fresh=False, hand_present=True, presented=True, has_grasp=True)),
    ("hold_stale", dict(robot_fresh=False, holding=True, retreated=True)),
]


@pytest.mark.parametrize("expected,preds", CASES, ids=[f"{e}-{i}" for i, (e, _) in enumerate(CASES)])
def test_reverse_order_picks_the_right_action(expected, preds):
    w = World(**{**BASE, **preds})
    assert TaskModel().choose(w).name == expected


def test_stale_vision_never_approaches_or_grasps():
    for at_standoff in (False, True):
        w = World(robot_fresh=True, vision_fresh=False, hand_present=True, presented=True,
                  has_grasp=True, at_standoff=at_standoff)
        name = TaskModel().choose(w).name
        assert name == "pause"
        assert TaskModel().choose(w).intent.mode == "hold"


def test_symbolic_plan_reaches_delivery():
    w = World(robot_fresh=True, vision_fresh=True, hand_present=True, presented=True, has_grasp=True)
    assert plan(w, {"delivered": True}) == ("approach", "grasp", "drop", "release")
    assert plan(World(robot_fresh=True, holding=True, retreated=True), {"delivered": True}) == ("drop", "release")


def test_adding_an_action_is_adding_a_class():
    class Wave(Action):
        name = "wave"
        pre = ({"hand_present": True, "presented": False},)
        intent = Intent("hold", None, "keep")

    actions = (ACTIONS[0], Wave, *ACTIONS[1:])
    model = TaskModel(actions=actions)
    assert model.choose(World(robot_fresh=True, vision_fresh=True, hand_present=True)).name == "wave"
    with pytest.raises(TypeError, match="unknown predicates"):
        type("Bad", (Action,), {"name": "bad", "pre": ({"no_such": True},), "intent": Intent("hold")})


def test_stillness_detector():
    det = StillnessDetector(speed_mps=0.02, hold_s=0.5, window_s=0.2)
    t = 0
    # moving at 10 cm/s: never still
    for k in range(30):
        t = k * 66 * MS
        assert not det.update(t, (0.5 + 0.1 * t * 1e-9, 0.0, 0.4))
    # then still (with 1 mm jitter): still after 0.5 s, not before
    t0 = t
    still_at = None
    for k in range(1, 30):
        t = t0 + k * 66 * MS
        jitter = 0.001 * (-1) ** k
        if det.update(t, (0.5 + 0.1 * t0 * 1e-9 + jitter, 0.0, 0.4)) and still_at is None:
            still_at = (t - t0) * 1e-9
    assert still_at is not None and 0.5 <= still_at <= 0.9


class Sim:
    """A tiny scripted world around the task model: palm, standoff error, gripper."""

    def __init__(self, **kw):
        self.model = TaskModel(TaskParams(**kw))
        self.t = 0
        self.obs = dict(robot_fresh=True, vision_fresh=True, hand_visible=True,
                        palm_position=(0.6, 0.0, 0.4), has_grasp=True, standoff_pos_err_m=0.3,
                        standoff_rot_err_rad=1.0, retreat_err_m=0.3, drop_err_m=0.5,
                        gripper_width_m=0.08, grasped=False)

    def tick(self, dt_ms=66, **changes):
        self.obs.update(changes)
        self.t += dt_ms * MS
        return self.model.tick(Observation(now_ns=self.t, palm_stamp_ns=self.t, **self.obs))

    def run_until(self, action, n=50, **changes):
        for _ in range(n):
            d = self.tick(**changes)
            if d.action == action:
                return d
        raise AssertionError(f"never reached {action}; last {d.action}")


def test_approach_starts_once_still_and_stale_inputs_stop_it():
    s = Sim()
    first = s.tick()
    assert first.action == "wait_home"
    d = s.run_until("approach")
    assert s.t >= 0.5e9  # waited for the palm to be still
    assert d.intent == Intent("track_pose", "standoff", "open")
    # vision goes stale: the approach stops and the arm holds for as long as vision stays stale
    # (a dead perception process says nothing about where the hand is) ...
    assert s.tick(vision_fresh=False).action == "pause"
    for _ in range(30):  # 2 s
        d = s.tick(vision_fresh=False)
        assert d.action == "pause" and d.intent.mode == "hold"
    # ... fresh vision without the hand sends it home after hand_lost_s
    assert s.run_until("wait_home", vision_fresh=True, hand_visible=False).intent.mode == "home"
    # the hand again: the object must be presented (still) again before approaching
    assert s.tick(hand_visible=True).action == "wait_home"
    s.run_until("approach")


def test_vision_stale_for_long_sends_the_arm_home_unless_it_holds_the_object():
    """The arm can hide the hand from the camera: perception then publishes nothing, and a
    robot that held until vision came back would never move again."""
    s = Sim(vision_lost_home_s=3.0)
    s.run_until("approach")
    for _ in range(44):  # 2.9 s: still holding where it is
        assert s.tick(vision_fresh=False).action == "pause"
    d = s.run_until("vision_lost", n=3, vision_fresh=False)
    assert d.intent == Intent("home", None, "open")
    # vision back, the hand still there and presented: the approach takes up again
    assert s.run_until("approach", vision_fresh=True).intent.target == "standoff"
    # and the rule off: it holds
    s = Sim(vision_lost_home_s=0.0)
    s.run_until("approach")
    for _ in range(100):
        assert s.tick(vision_fresh=False).action == "pause"
    # holding the object, stale vision changes nothing: the retreat and the drop need no vision
    s = Sim(vision_lost_home_s=3.0)
    s.run_until("approach")
    s.tick(standoff_pos_err_m=0.01, standoff_rot_err_rad=0.05)
    s.tick(gripper_width_m=0.03, grasped=True)
    for _ in range(60):
        assert s.tick(vision_fresh=False, gripper_width_m=0.03, grasped=True).action != "vision_lost"


def test_failed_grasp_opens_backs_off_and_retries_counting_attempts():
    s = Sim()
    s.run_until("approach")
    d = s.tick(standoff_pos_err_m=0.01, standoff_rot_err_rad=0.05)
    assert d.action == "grasp" and d.attempts == 1 and d.latch_grasp
    assert d.intent.mode == "grasp_line"
    assert s.tick(standoff_pos_err_m=0.05).action == "grasp"  # open loop: keeps going off the standoff
    # closes on nothing
    d = s.tick(gripper_width_m=0.0, grasped=False)
    assert d.action == "recover" and d.intent == Intent("track_pose", "retreat", "open")
    d = s.tick(gripper_width_m=0.04)
    assert d.action == "recover"  # still opening
    # open and back at the standoff: approach again, then a second attempt
    d = s.tick(gripper_width_m=0.08, retreat_err_m=0.01, standoff_pos_err_m=0.01)
    assert d.action == "grasp" and d.attempts == 2


def test_successful_grasp_retreats_drops_releases_and_ends():
    s = Sim(drop_dwell_s=0.2)
    s.run_until("approach")
    s.tick(standoff_pos_err_m=0.01, standoff_rot_err_rad=0.05)
    d = s.tick(gripper_width_m=0.03, grasped=True)
    assert d.action == "grasp"  # control is still pulling back
    d = s.tick(retreat_err_m=0.01, hand_visible=False)
    assert d.action == "drop" and d.intent.gripper == "keep"
    # carrying it away from the retreat pose does not send it back there (no drop/retreat chatter)
    for err in (0.05, 0.2, 0.4):
        assert s.tick(retreat_err_m=err).action == "drop"
    assert s.tick(drop_err_m=0.01).action == "drop"
    d = s.run_until("release")
    assert d.intent.gripper == "open"
    d = s.tick(gripper_width_m=0.05, grasped=False)
    assert d.action == "done"
    s.model.reset()
    assert s.tick(gripper_width_m=0.08, hand_visible=True).action == "wait_home"


def test_stale_vision_during_grasp_aborts_it_but_not_once_held():
    s = Sim()
    s.run_until("approach")
    s.tick(standoff_pos_err_m=0.01, standoff_rot_err_rad=0.05)
    assert s.tick(vision_fresh=False).action == "pause"
    # a short hold resumes the same grasp, no new attempt
    d = s.tick(vision_fresh=True)
    assert d.action == "grasp" and d.attempts == 1
    assert s.tick(vision_fresh=False).action == "pause"
    for _ in range(6):  # held past grasp_resume_s (0.3 s)
        d = s.tick(vision_fresh=False)
    assert d.action == "recover"  # the interrupted grasp counts as failed: back off, open

    s = Sim()
    s.run_until("approach")
    s.tick(standoff_pos_err_m=0.01, standoff_rot_err_rad=0.05)
    s.tick(gripper_width_m=0.03, grasped=True)
    assert s.tick(vision_fresh=False).action == "grasp"  # held: finish pulling back


def test_robot_state_stale_holds_even_when_holding():
    s = Sim()
    s.run_until("approach")
    d = s.tick(robot_fresh=False)
    assert d.action == "hold_stale" and d.intent.mode == "hold"


def test_stillness_holds_under_body_tracking_noise():
    # ~1 cm per axis of white noise at 15 Hz (the sim's body tracker): a still palm reads as
    # still within about a second and a half; one moving at 5 cm/s never does
    rng = np.random.default_rng(0)
    det = StillnessDetector(speed_mps=0.02, hold_s=0.5, window_s=1.0)
    still_at = None
    for k in range(60):
        t = k * 66 * MS
        if det.update(t, np.array([0.5, 0.0, 0.4]) + rng.normal(0.0, 0.009, 3)) and still_at is None:
            still_at = t * 1e-9
    assert still_at is not None and 0.5 <= still_at <= 1.6
    det = StillnessDetector(speed_mps=0.02, hold_s=0.5, window_s=1.0)
    for k in range(90):
        t = k * 66 * MS
        p = np.array([0.5 + 0.05 * t * 1e-9, 0.0, 0.4]) + rng.normal(0.0, 0.009, 3)
        assert not det.update(t, p)


def test_a_hold_after_the_fingers_began_to_close_does_not_resume_the_grasp():
    s = Sim()
    s.run_until("approach")
    assert s.tick(standoff_pos_err_m=0.01, standoff_rot_err_rad=0.05).action == "grasp"
    s.tick(gripper_width_m=0.05)  # closing
    assert s.tick(gripper_width_m=0.05, robot_fresh=False).action == "hold_stale"
    d = s.tick(gripper_width_m=0.05, robot_fresh=True)
    assert d.action != "grasp"  # not a new grasp line (it would reopen the fingers)
    # and an object held through a hold is pulled back, not regrasped
    s = Sim()
    s.run_until("approach")
    s.tick(standoff_pos_err_m=0.01, standoff_rot_err_rad=0.05)
    s.tick(gripper_width_m=0.03, grasped=True)
    assert s.tick(gripper_width_m=0.03, grasped=True, robot_fresh=False).action == "hold_stale"
    assert s.tick(gripper_width_m=0.03, grasped=True, robot_fresh=True).action == "retreat"


def test_a_hand_still_out_of_reach_is_not_presenting():
    s = Sim()
    # the giver's hand at rest 1.2 m away, before the reach: still, but no approach
    for _ in range(40):
        assert s.tick(palm_position=(1.1, 0.3, 0.4)).action == "wait_home"
    # brought within reach and held still there: the approach starts
    s.run_until("approach", palm_position=(0.6, 0.0, 0.4))


def _axis(deg):
    a = np.radians(deg)
    return np.array([0.0, np.cos(a), np.sin(a)])  # the forearm along y, raised by deg


def test_turn_detector_sees_a_turning_forearm_through_tracking_noise():
    # a still forearm whose direction swings by ~15 degrees per frame (two keypoints 8 cm apart
    # with 1.5 cm of noise): never turning in 10 s
    rng = np.random.default_rng(0)
    det = TurnDetector(angle_deg=30.0, recent_s=0.25, reference_s=1.0, hold_s=0.5)
    for k in range(150):
        assert not det.update(k * 66 * MS, _axis(0) + rng.normal(0.0, 0.19, 3))
    # the same forearm raised by 90 degrees in 0.8 s: turning before the turn ends, and
    # no longer turning 0.5 s after it stopped plus a window
    det.reset()
    seen, last = None, None
    for k in range(60):
        t = k * 66 * MS
        deg = float(np.clip((t * 1e-9 - 1.0) / 0.8, 0.0, 1.0)) * 90.0
        if det.update(t, _axis(deg) + rng.normal(0.0, 0.19, 3)):
            seen = t * 1e-9 if seen is None else seen
            last = t * 1e-9
    assert seen is not None and 1.0 < seen < 1.8
    assert last is not None and last <= 1.8 + 0.25 + 0.5 + 0.1


def _min_jerk(x):
    x = float(np.clip(x, 0.0, 1.0))
    return x ** 3 * (10 - 15 * x + 6 * x * x)


def test_the_elbow_line_sees_a_turn_sooner_than_the_wrist_line():
    """The sim's tracker: 8 mm of noise on the palm and wrist keypoints (6 cm apart), 12 mm on
    the elbow (31 cm back). The elbow test (12 degrees, 3 frames) never fires on a still arm and
    sees a 1 s min-jerk turn by 90 degrees within 0.5 s of its start, before the wrist test."""
    rng = np.random.default_rng(1)
    p = TaskParams()
    wrist = TurnDetector(p.turn_angle_deg, p.turn_recent_s, p.turn_reference_s, p.turn_hold_s)
    elbow = TurnDetector(p.turn_elbow_angle_deg, p.turn_elbow_recent_s, p.turn_reference_s, p.turn_hold_s)

    def seen_lines(deg):
        palm = rng.normal(0.0, 0.008, 3)
        return palm - (-_axis(deg) * 0.06 + rng.normal(0.0, 0.008, 3)), palm - (-_axis(deg) * 0.31 + rng.normal(0.0, 0.012, 3))

    for k in range(1500):
        _, e = seen_lines(0.0)
        assert not elbow.update(k * 66 * MS, e)
    earlier = 0
    for trial in range(20):
        wrist.reset()
        elbow.reset()
        first = {}
        for k in range(45):
            t = k * 66 * MS + trial * 3 * MS
            w, e = seen_lines(90.0 * _min_jerk(t * 1e-9 - 1.0))
            for name, det, axis in (("wrist", wrist, w), ("elbow", elbow, e)):
                if det.update(t, axis) and name not in first:
                    first[name] = t * 1e-9 - 1.0
        assert 0.0 < first["elbow"] < 0.5
        earlier += first["elbow"] < first.get("wrist", 9.0)
    assert earlier >= 18


def test_the_robot_holds_off_when_the_elbow_line_turns():
    s = Sim()
    s.run_until("approach", palm_axis=tuple(_axis(0)), elbow_axis=tuple(_axis(0)))
    d = None
    for k in range(6):  # 15 degrees a frame on the elbow line, the palm frame's x unchanged
        d = s.tick(palm_axis=tuple(_axis(0)), elbow_axis=tuple(_axis(min(90.0, 15.0 * (k + 1)))))
        if d.action == "hold_off":
            break
    assert d.action == "hold_off"
    # the hand lost: both lines' histories go with it, so no old direction counts afterwards
    s.tick(hand_visible=False, elbow_axis=tuple(_axis(90)))
    s.run_until("wait_home", hand_visible=False)
    assert s.model.turn_elbow.angle_rad is None and s.model.turn.angle_rad is None
    # the elbow test off: the same turn changes nothing
    s = Sim(turn_elbow_angle_deg=0.0)
    s.run_until("approach", palm_axis=tuple(_axis(0)), elbow_axis=tuple(_axis(0)))
    for k in range(6):
        assert s.tick(palm_axis=tuple(_axis(0)), elbow_axis=tuple(_axis(min(90.0, 15.0 * (k + 1))))).action == "approach"


def test_the_robot_holds_off_while_the_giver_turns_the_object():
    s = Sim(turn_angle_deg=30.0)
    s.run_until("approach", palm_axis=tuple(_axis(0)))
    # the arm swings up: the approach gives way to the clear pose, then resumes
    d = None
    for k in range(12):
        d = s.tick(palm_axis=tuple(_axis(min(90.0, 9.0 * (k + 1)))))
        if d.action == "hold_off":
            break
    assert d.action == "hold_off" and d.intent == Intent("track_pose", "clear", "open")
    d = s.run_until("approach", n=40, palm_axis=tuple(_axis(90)))
    assert d.intent.target == "standoff"
    # off (rate 0): a turn changes nothing
    s = Sim(turn_angle_deg=0.0)
    s.run_until("approach", palm_axis=tuple(_axis(0)))
    for k in range(12):
        assert s.tick(palm_axis=tuple(_axis(min(90.0, 9.0 * (k + 1))))).action == "approach"


def test_the_robot_holds_off_when_the_hand_cloud_turns_opt_in():
    # the hand cloud's axis turns, the tracker's palm and elbow lines do not (they lag)
    s = Sim(turn_cloud_angle_deg=12.0)
    s.run_until("approach", palm_axis=tuple(_axis(0)), elbow_axis=tuple(_axis(0)), hand_axis=tuple(_axis(0)))
    d = None
    for k in range(6):
        d = s.tick(palm_axis=tuple(_axis(0)), elbow_axis=tuple(_axis(0)),
                   hand_axis=tuple(_axis(min(90.0, 12.0 * (k + 1)))))
        if d.action == "hold_off":
            break
    assert d.action == "hold_off"
    # off by default: the same turn changes nothing
    s = Sim()
    s.run_until("approach", palm_axis=tuple(_axis(0)), elbow_axis=tuple(_axis(0)), hand_axis=tuple(_axis(0)))
    for k in range(6):
        assert s.tick(palm_axis=tuple(_axis(0)), elbow_axis=tuple(_axis(0)),
                      hand_axis=tuple(_axis(min(90.0, 12.0 * (k + 1))))).action == "approach"


def test_the_hand_cloud_axis_follows_the_forearm_and_keeps_its_sign():
    from services.planner.giver_motion import hand_cloud_axis

    rng = np.random.default_rng(3)

    def rod(deg):  # a hand and forearm stub: 16 cm long, 4 cm thick, along _axis(deg)
        t = rng.uniform(-0.08, 0.08, (400, 1))
        return np.array([0.6, 0.0, 0.4]) + t * _axis(deg) + rng.normal(0.0, 0.01, (400, 3))

    prev = None
    for deg in range(0, 100, 10):
        a = hand_cloud_axis(rod(deg), prev)
        assert np.degrees(np.arccos(min(1.0, abs(float(a @ _axis(deg)))))) < 5.0
        if prev is not None:
            assert float(a @ prev) > 0.0  # no flip from frame to frame
        prev = a
    assert hand_cloud_axis(rod(0)[:20]) is None  # too few points
