"""The human giver: the hand model builds for every grip with the right names and collision bits,
the object sits in the fingers and follows the hand through the weld without fighting it, and
the scripted giver is seeded, reaches with a minimum-jerk profile, trembles and drifts within
bounds, rotates only once the robot moves, pulls back, releases and withdraws."""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import pytest

from common.geometry import make_transform, matrix_to_quat, rotation_angle
from services.sim.human import (
    GRIPS, PALM_BODY, BareHandParams, BareHandScript, GiverParams, GiverScript, HandParams,
    HumanModelError, add_human, object_grip_pose, pose_quat,
)
from services.sim.objects import OBJECTS, PAPER_OBJECTS, add_object

PANDA = Path(__file__).resolve().parents[2] / "common" / "robot" / "panda.xml"
WELD_IDENTITY = [0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 1, 0]


def _luminance(rgba):
    return 0.2126 * rgba[0] + 0.7152 * rgba[1] + 0.0722 * rgba[2]


def test_hand_params_sample_is_seeded_and_covers_skin_tones_and_sizes():
    a = [HandParams.sample(np.random.default_rng(s)) for s in range(60)]
    b = [HandParams.sample(np.random.default_rng(s)) for s in range(60)]
    assert a == b
    assert all(0.85 <= p.scale <= 1.15 for p in a)
    lum = [_luminance(p.skin_rgba) for p in a]
    assert min(lum) < 0.2 and max(lum) > 0.8            # deep and light skin both occur
    assert len({p.sleeve_length for p in a}) == 3 and len({p.sleeve_rgba for p in a}) > 4


@pytest.mark.parametrize("grip", GRIPS + ("open",))
def test_hand_builds_for_every_grip_with_prefixed_names(grip):
    s = mujoco.MjSpec()
    h = add_human(s, s.worldbody, HandParams(), grip, None if grip == "open" else OBJECTS["banana"])
    m = s.compile()
    assert h.palm_body == PALM_BODY and m.body(PALM_BODY).mocapid[0] == 0
    names = [m.geom(i).name for i in range(m.ngeom)]
    assert names == list(h.geoms) and all(n.startswith("human/") for n in names)
    assert sum(n.startswith("human/thumb") for n in names) == 3
    assert sum(n[len("human/"):].startswith(("index", "middle", "ring", "little")) for n in names) == 12
    assert {"human/forearm", "human/sleeve", "human/palm"} <= set(names)
    for site in h.sites.values():
        assert m.site(site).id >= 0


def test_bad_grip_and_parent_are_refused():
    s = mujoco.MjSpec()
    with pytest.raises(HumanModelError, match="grip"):
        add_human(s, s.worldbody, HandParams(), "karate_chop")
    body = s.worldbody.add_body(name="table")
    with pytest.raises(HumanModelError, match="world"):
        add_human(s, body, HandParams(), "side")
    with pytest.raises(HumanModelError):
        GiverParams(grip="nope")


def _palm_frame_points(m, d, geoms):
    """Sample points on the hand geoms (centres and capsule ends) in the palm frame."""
    T = make_transform(d.xmat[m.body(PALM_BODY).id].reshape(3, 3), d.xpos[m.body(PALM_BODY).id])
    pts = []
    for g in geoms:
        gid = m.geom(g).id
        c, R = d.geom_xpos[gid], d.geom_xmat[gid].reshape(3, 3)
        pts.append(c)
        if m.geom_type[gid] == mujoco.mjtGeom.mjGEOM_CAPSULE:
            pts += [c + R[:, 2] * m.geom_size[gid][1], c - R[:, 2] * m.geom_size[gid][1]]
    pts = np.asarray(pts)
    return (pts - T[:3, 3]) @ T[:3, :3]


@pytest.mark.parametrize("grip", GRIPS)
def test_objects_sit_in_the_fingers(grip):
    """For every paper object held in this grip (one of its grips) the hand touches or nearly
    touches the object's box without burying itself in it."""
    params = HandParams(scale=1.0)
    names = [n for n in PAPER_OBJECTS if grip in OBJECTS[n].grips]
    assert names
    for name in names:
        obj = OBJECTS[name]
        s = mujoco.MjSpec()
        h = add_human(s, s.worldbody, params, grip, obj)
        m = s.compile()
        d = mujoco.MjData(m)
        mujoco.mj_forward(m, d)
        hand_pts = _palm_frame_points(m, d, [g for g in h.geoms if "forearm" not in g and "sleeve" not in g])
        T = object_grip_pose(grip, obj, params)
        local = (hand_pts - T[:3, 3]) @ T[:3, :3]             # hand points in the object frame
        half = np.asarray(obj.extents) / 2
        gap = np.linalg.norm(np.maximum(np.abs(local) - half, 0), axis=1).min()
        assert gap < 0.02, f"{grip} {name}: hand {gap * 1000:.0f} mm from the object"
        # ...and the object is not swallowed: most of it lies outside the hand.
        inside = np.all(np.abs(local) < half, axis=1).mean()
        assert inside < 0.5, f"{grip} {name}"


def _world_with_giver(obj, grip, script_params, robot_box_at=None):
    s = mujoco.MjSpec()
    s.option.timestep = 0.001
    params = HandParams.sample(np.random.default_rng(1))
    h = add_human(s, s.worldbody, params, grip, obj)
    script = GiverScript(script_params)
    T_palm = script.palm_pose(0.0)
    T_obj = T_palm @ object_grip_pose(grip, obj, params)
    oh = add_object(s, s.worldbody, obj, pos=T_obj[:3, 3], quat=matrix_to_quat(T_obj[:3, :3]))
    rel = object_grip_pose(grip, obj, params)
    s.add_equality(name="giver_hold", type=mujoco.mjtEq.mjEQ_WELD, name1=PALM_BODY, name2=oh.root_body,
                   objtype=mujoco.mjtObj.mjOBJ_BODY, solref=[0.005, 1],
                   data=[0, 0, 0, *rel[:3, 3], *matrix_to_quat(rel[:3, :3]), 1, 0])
    return s, h, oh, script


def test_object_follows_the_reaching_hand_without_touching_it():
    obj = OBJECTS["mug"]
    s, h, oh, script = _world_with_giver(obj, "side", GiverParams(grip="side", seed=3))
    m = s.compile()
    d = mujoco.MjData(m)
    pos, quat = pose_quat(script.palm_pose(0.0))
    d.mocap_pos[0], d.mocap_quat[0] = pos, quat
    mujoco.mj_forward(m, d)
    human_ids = {m.geom(g).id for g in h.geoms}
    obj_ids = {m.geom(g).id for g in oh.geoms}
    rel = object_grip_pose("side", obj, HandParams.sample(np.random.default_rng(1)))
    worst = 0.0
    for k in range(2500):
        t = k * 0.001
        d.mocap_pos[0], d.mocap_quat[0] = pose_quat(script.palm_pose(t))
        mujoco.mj_step(m, d)
        for c in d.contact[: d.ncon]:
            pair = {c.geom1, c.geom2}
            assert not (pair & human_ids and pair & obj_ids), "hand and object collide"
        if k % 100 == 0:
            T_palm = make_transform(d.xmat[m.body(PALM_BODY).id].reshape(3, 3), d.xpos[m.body(PALM_BODY).id])
            want = T_palm @ rel
            worst = max(worst, np.linalg.norm(d.xpos[m.body("object").id] - want[:3, 3]))
    assert worst < 0.01


def test_robot_touching_the_hand_makes_a_contact():
    """Robot geoms keep MuJoCo's contype/conaffinity 1: the hand (4/1) must meet them."""
    s = mujoco.MjSpec()
    h = add_human(s, s.worldbody, HandParams(), "side", OBJECTS["banana"])
    base = s.worldbody.add_body(name="gripper", pos=[0.03, 0.0, -0.02])   # its palm in the hand
    base.add_freejoint()            # a moving body, like the arm's links (static pairs are skipped)
    hand = base.add_frame().attach_body(mujoco.MjSpec.from_file(str(PANDA)).body("hand"), "g/", "")
    hand.pos, hand.quat = [0, 0, 0], [1, 0, 0, 0]
    m = s.compile()
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    human_ids = {m.geom(g).id for g in h.geoms}
    robot_ids = {i for i in range(m.ngeom) if m.geom(i).name.startswith("g/")}
    pairs = [(c.geom1, c.geom2) for c in d.contact[: d.ncon]]
    assert any({a, b} & human_ids and {a, b} & robot_ids for a, b in pairs)


def _reach_params(**kw):
    base = dict(grip="side", tremor_amplitude_m=0.0, drift_speed_mps=0.0, seed=7)
    base.update(kw)
    return GiverParams(**base)


def test_giver_script_is_deterministic_for_a_seed():
    times = np.arange(0, 8, 0.013)
    a, b, c = (GiverScript(GiverParams(seed=s, rotate_on_robot_motion_deg=45)) for s in (5, 5, 6))
    pa = [a.palm_pose(t, robot_moving=t > 3) for t in times]
    pb = [b.palm_pose(t, robot_moving=t > 3) for t in times]
    pc = [c.palm_pose(t, robot_moving=t > 3) for t in times]
    assert all(np.array_equal(x, y) for x, y in zip(pa, pb))
    assert any(not np.allclose(x, y) for x, y in zip(pa, pc))


def test_minimum_jerk_reach_arrives_at_the_handover_pose_at_rest():
    p = _reach_params(hand_angle_deg=45)
    g = GiverScript(p)
    assert g.state_at(0.1) == "rest" and g.presented_at is None
    T0 = g.palm_pose(0.0)
    assert np.allclose(T0[:3, 3], g.rest_position)
    # The rest pose is out of the Panda's reach (0.855 m) and below the handover pose.
    assert np.linalg.norm(g.rest_position) > 0.855 and g.rest_position[2] < p.handover_position[2] - 0.3
    t1 = g.t_present
    dt = 1e-3
    pos = lambda t: g.palm_pose(t)[:3, 3]
    assert np.allclose(pos(t1), p.handover_position, atol=1e-9)
    v_end = np.linalg.norm(pos(t1) - pos(t1 - dt)) / dt
    v_start = np.linalg.norm(pos(g.t_reach + dt) - pos(g.t_reach)) / dt
    v_mid = np.linalg.norm(pos(g.t_reach + p.reach_duration_s / 2 + dt) - pos(g.t_reach + p.reach_duration_s / 2)) / dt
    assert v_end < 1e-3 and v_start < 1e-3 and v_mid > 0.3
    assert g.state_at(g.t_reach + 0.5) == "reach"
    g.palm_pose(t1 + 0.01)
    assert g.presented_at == pytest.approx(t1) and g.state == "present"
    # Flat/45/90 degrees: the presented orientation turns about the approach axis.
    flat = GiverScript(_reach_params()).palm_pose(t1)
    assert np.degrees(rotation_angle(flat[:3, :3], g.palm_pose(t1)[:3, :3])) == pytest.approx(45, abs=1e-6)


def test_tremor_and_drift_stay_within_bounds():
    p = _reach_params(tremor_amplitude_m=0.003, drift_speed_mps=0.0)
    g = GiverScript(p)
    ts = np.arange(g.t_present, g.t_present + 10, 0.002)
    dev = np.array([g.palm_pose(t)[:3, 3] - p.handover_position for t in ts])
    amp = np.linalg.norm(dev, axis=1)
    assert amp.max() <= 0.003 + 1e-9 and amp.max() > 0.0015
    # A few Hz: sign changes of one axis per second.
    crossings = np.count_nonzero(np.diff(np.sign(dev[500:, 0])) != 0) / (ts[-1] - ts[500])
    assert 4 <= crossings <= 16
    q = _reach_params(tremor_amplitude_m=0.0, drift_speed_mps=0.008)
    h = GiverScript(q)
    ts = np.arange(h.t_present, h.t_present + 30, 0.01)
    pos = np.array([h.palm_pose(t)[:3, 3] for t in ts])
    speed = np.linalg.norm(np.diff(pos, axis=0), axis=1) / 0.01
    assert speed.max() < 0.008 * 1.05 and np.linalg.norm(pos[-1] - pos[0]) > 1e-4


@pytest.mark.parametrize("angle", [45, 90])
def test_rotation_starts_only_when_the_robot_moves(angle):
    g = GiverScript(_reach_params(rotate_on_robot_motion_deg=angle))
    R_present = g.palm_pose(g.t_present)[:3, :3]
    for t in np.arange(0, 6, 0.01):                        # the robot never moves: no rotation
        T = g.palm_pose(t, robot_moving=False)
    assert g.state == "present" and rotation_angle(T[:3, :3], R_present) < 1e-9
    g2 = GiverScript(_reach_params(rotate_on_robot_motion_deg=angle))
    g2.palm_pose(0.2, robot_moving=True)                   # moving before the hand is presented: ignored
    assert g2.robot_moved_at is None
    tm = 4.0
    for t in np.arange(0, tm, 0.01):
        g2.palm_pose(t, robot_moving=False)
    g2.palm_pose(tm, robot_moving=True)
    assert g2.state == "rotate"
    T_mid = g2.palm_pose(tm + 0.5, robot_moving=True)
    assert 0 < np.degrees(rotation_angle(T_mid[:3, :3], R_present)) < angle
    T_end = g2.palm_pose(tm + 1.2, robot_moving=False)
    assert np.degrees(rotation_angle(T_end[:3, :3], R_present)) == pytest.approx(angle, abs=1e-6)
    assert g2.state == "hold"
    # About the approach axis: the axis itself does not move.
    a = g2.approach
    R_rel = T_end[:3, :3] @ R_present.T
    assert np.allclose(R_rel @ a, a, atol=1e-9)


def test_pull_back_and_offer_again():
    p = _reach_params(pull_back_and_reoffer=True)
    g = GiverScript(p)
    tm = g.t_present + 0.5
    for t in np.arange(0, tm, 0.01):
        g.palm_pose(t)
    g.palm_pose(tm, robot_moving=True)
    t_back = tm + p.pullback_after_s + p.reach_duration_s * 0.5 + 0.1
    back = g.palm_pose(t_back)[:3, 3]
    assert g.state == "pullback"
    assert np.dot(back - p.handover_position, -g.approach) == pytest.approx(p.pullback_distance_m, abs=1e-6)
    again = g.palm_pose(tm + p.pullback_after_s + g._pullback_total() + 0.1)[:3, 3]
    assert np.allclose(again, p.handover_position, atol=1e-9) and g.state == "hold"


def test_release_then_withdraw_to_rest():
    p = _reach_params(tremor_amplitude_m=0.002)
    g = GiverScript(p)
    t_rel = g.t_present + 2.0
    for t in np.arange(0, t_rel, 0.01):
        g.palm_pose(t, robot_moving=t > g.t_present + 0.5)
    T_rel = g.palm_pose(t_rel)
    g.release(t_rel)
    assert g.state_at(t_rel + 0.1) == "release"
    assert np.allclose(g.palm_pose(t_rel + 0.1)[:3, 3], T_rel[:3, 3], atol=0.006)
    assert g.state_at(t_rel + p.release_pause_s + 0.5) == "withdraw"
    T_end = g.palm_pose(t_rel + p.release_pause_s + p.withdraw_duration_s + 0.1)
    assert np.allclose(T_end[:3, 3], g.rest_position) and g.state == "rest"


def test_bare_hand_wanders_over_the_zone_with_varied_poses():
    p = BareHandParams(seed=4, duration_s=30)
    a, b = BareHandScript(p), BareHandScript(p)
    ts = np.arange(0, 30, 0.01)
    pa = np.array([a.palm_pose(t) for t in ts])
    pb = np.array([b.palm_pose(t) for t in ts])
    assert np.array_equal(pa, pb)
    c, half = np.asarray(p.centre), np.asarray(p.half_extent)
    assert np.all(np.abs(pa[:, :3, 3] - c) <= half + 1e-9)
    step = np.linalg.norm(np.diff(pa[:, :3, 3], axis=0), axis=1)
    assert step.max() < 0.03                                 # continuous, no teleporting
    normals = pa[::50, :3, 2]
    assert np.linalg.eigvalsh(np.cov(normals.T)).min() > 0.01   # palm normals point many ways
    s = mujoco.MjSpec()
    add_human(s, s.worldbody, HandParams(), "open")
    s.compile()
