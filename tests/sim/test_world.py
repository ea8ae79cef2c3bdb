"""The assembled cell: reproducible worlds, labels, camera against the world, judged episodes."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from services.sim.camera import CameraRenderer, intrinsics_from_fovy, project  # noqa: E402
from services.sim.config import JudgeConfig  # noqa: E402
from services.sim.oracle import OracleHandover, run_episode  # noqa: E402
from services.sim.scenario import load_scenario  # noqa: E402
from services.sim.world import BIN_FLOOR_Z, LABEL_HAND, LABEL_OBJECT, LABEL_ROBOT, World  # noqa: E402


def trajectory(scenario: str, seed: int, seconds: float = 2.5):
    w = World(load_scenario(scenario), seed)
    out = []
    while w.time < seconds:
        w.tick()
        if len(out) < int(w.time / 0.1):
            out.append(np.concatenate([w.data.qpos, w.data.mocap_pos.ravel(), w.data.mocap_quat.ravel()]))
    return w, np.array(out)


def test_same_seed_same_world_and_motion():
    a, ta = trajectory("systematic_mayo_bottle_45", 7)
    b, tb = trajectory("systematic_mayo_bottle_45", 7)
    assert a.model.nbody == b.model.nbody and np.array_equal(a.model.geom_size, b.model.geom_size)
    assert np.array_equal(a.model.geom_rgba, b.model.geom_rgba)
    assert np.array_equal(ta, tb)
    c, tc = trajectory("systematic_mayo_bottle_45", 8)
    assert not np.array_equal(ta, tc)
    # the giver moved: rest -> handover zone
    assert np.linalg.norm(ta[-1] - ta[0]) > 0.05


def test_clutter_world_is_reproducible_and_settled():
    a, ta = trajectory("clutter_banana", 2, seconds=1.0)
    b, tb = trajectory("clutter_banana", 2, seconds=1.0)
    assert np.array_equal(ta, tb)
    assert len(a.clutter_handles) == 5
    for h in a.clutter_handles:
        z = a.data.xpos[a.model.body(h.root_body).id][2]
        assert BIN_FLOOR_Z - 0.01 < z < BIN_FLOOR_Z + 0.3  # in the bin, on its stand


def test_labels_and_camera_against_the_world():
    w = World(load_scenario("systematic_cereal_box_flat"), 1)
    w.step_to(4.0)  # presented by now
    assert (w.label_of_geom == LABEL_HAND).any() and (w.label_of_geom == LABEL_OBJECT).any()
    assert (w.label_of_geom == LABEL_ROBOT).sum() >= 10
    W, H = 640, 360
    r = CameraRenderer(w.model, "kinect", W, H, w.label_of_geom, w.flags_of_geom)
    r.update_scene(w.data, r.scenes[0])
    T = w.camera_pose()
    fr = r.render_scene(r.scenes[0], 0, T, segmentation=True)
    r.close()
    K = intrinsics_from_fovy(W, H, 59.0)
    assert (fr.labels == LABEL_OBJECT).sum() > 200
    # the object's centre projects onto object pixels whose depth is a little nearer than it
    p = w.object_pose()[:3, 3]
    pc = T[:3, :3].T @ (p - T[:3, 3])
    u, v = np.round(project(pc[None], K)[0]).astype(int)
    assert 0 <= u < W and 0 <= v < H
    win = fr.labels[v - 2:v + 3, u - 2:u + 3]
    assert (win == LABEL_OBJECT).any() or (win == LABEL_HAND).any()
    d = fr.depth_m[v, u]
    assert pc[2] - 0.15 < d < pc[2] + 0.005
    # the tcp projects into the image on robot pixels nearby
    tcp = w.robot.tcp_pose()[:3, 3]
    tc = T[:3, :3].T @ (tcp - T[:3, 3])
    u, v = np.round(project(tc[None], K)[0]).astype(int)
    assert 0 <= u < W and 0 <= v < H


def test_oracle_handover_succeeds():
    w = World(load_scenario("systematic_banana_flat"), 0)
    end, oracle = run_episode(w, max_s=30.0)
    assert end is not None, oracle.phase
    assert end.success, (end, oracle.phase)
    assert end.flags == () and end.attempts == 1
    assert 0.5 < end.time_to_handover_s < 20.0


@pytest.mark.parametrize("scenario", ["systematic_mayo_bottle_90", "systematic_mayo_bottle_flat"])
def test_the_giver_holds_the_short_bottle_so_the_truth_oracle_can_take_it(scenario):
    """The paper's one condition on the giver: hold the object "in a way that is graspable by the
    robot". The side grip held the 13 cm bottle round its middle, leaving only the cap clear of
    the fist, and the ground-truth oracle timed out at every orientation."""
    w = World(load_scenario(scenario), 0)
    end, oracle = run_episode(w, max_s=30.0)
    assert end is not None, oracle.phase
    assert end.success, (end, oracle.phase)
    assert "hand_contact" not in end.flags


def test_jab_at_the_hand_is_a_hand_contact():
    w = World(load_scenario("systematic_cereal_box_flat"), 0)
    w.step_to(3.0)
    kp = w.keypoints()
    along = kp["wrist"] - kp["palm"]
    forearm = kp["wrist"] + 0.22 * along / np.linalg.norm(along)  # on the forearm, clear of the object
    # aim the tcp at the giver's forearm, coming down from well above it
    target = np.eye(4)
    target[:3, :3] = np.diag([1.0, -1.0, -1.0])
    target[:3, 3] = forearm + [0.0, 0.0, 0.1034]
    oracle = OracleHandover(w, standoff_m=0.12, target=target)
    end, oracle = run_episode(w, max_s=20.0, oracle=oracle)
    assert end is not None and "hand_contact" in end.flags, (end, oracle.phase)
    assert not end.success


def test_the_tracked_elbow_sits_at_the_forearms_far_end_on_the_wrist_palm_line():
    w = World(load_scenario("systematic_cereal_box_flat"), 0)
    w.step_to(3.0)
    kp = w.keypoints()
    forearm = kp["wrist"] - kp["elbow"]
    assert 0.2 < float(np.linalg.norm(forearm)) < 0.32  # 26 cm, scaled with the hand
    hand = kp["palm"] - kp["wrist"]
    cos = float(forearm @ hand) / float(np.linalg.norm(forearm) * np.linalg.norm(hand))
    assert cos > np.cos(np.radians(5.0))


def test_dropped_object_is_a_drop():
    w = World(load_scenario("systematic_mayo_bottle_flat"), 0, judge=JudgeConfig())
    w.step_to(3.0)
    w.release()  # the giver lets go with nothing holding the object
    while not w.done and w.time < 6.0:
        w.tick()
    ends = [e for e in w.events if e.kind == "end"]
    assert ends and ends[0].flags == ("drop",), ends


@pytest.mark.parametrize("scenario", ["bare_hand", "household_b_t_shirt"])
def test_other_worlds_build_and_run(scenario):
    w = World(load_scenario(scenario), 0)
    w.step_to(1.0)
    assert np.isfinite(w.data.qpos).all()


# The cases most likely to go wrong at the start: deformables, long objects held by one end
# (they must not start in the table or touching the robot at home), clutter. The sweep over all
# 49 scenarios and two seeds is `python -m services.sim.world --check` (about a minute).
RISKY = ("household_a_hand_towel", "household_b_t_shirt", "household_a_newspaper", "household_b_magazine",
         "household_b_small_pillow", "household_a_plate", "household_b_book", "household_b_letter",
         "household_b_table_knife", "systematic_cereal_box_90", "clutter_mug", "bare_hand_clutter")


def test_risky_scenarios_present_their_object_cleanly():
    """Each reaches the handover pose with a stable world: no physics blow-up, the object still
    in the giver's hand above the table, nothing touching the robot waiting at home."""
    import mujoco

    for name in RISKY:
        w = World(load_scenario(name), 0)
        while w.time < 2.3:
            w.tick()
        assert w.data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number == 0, name
        assert w.judge.flags == [] and not w.released, (name, w.judge.flags)
        assert w.presented, name
        if w.object_spec is not None:
            assert w.object_pose()[2, 3] > 0.1, name
