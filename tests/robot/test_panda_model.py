"""panda.xml: loads in MuJoCo and pinocchio, agrees with the limits and gripper constants, and
MuJoCo and pinocchio place the tcp identically."""

from __future__ import annotations

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from common.robot import gripper
from common.robot.kinematics import ARM_JOINTS, PANDA_XML, PandaKinematics
from common.robot.limits import PANDA, Q_HOME, TAU_MAX


@pytest.fixture(scope="module")
def mj() -> tuple[mujoco.MjModel, mujoco.MjData]:
    model = mujoco.MjModel.from_xml_path(str(PANDA_XML))
    return model, mujoco.MjData(model)


def test_names_and_sizes(mj):
    model, _ = mj
    bodies = {model.body(i).name for i in range(model.nbody)}
    assert {f"link{i}" for i in range(8)} | {"hand", "left_finger", "right_finger"} <= bodies
    joints = [model.joint(i).name for i in range(model.njnt)]
    assert joints == list(ARM_JOINTS) + ["finger_joint1", "finger_joint2"]
    assert {model.site(i).name for i in range(model.nsite)} == {"flange", "tcp"}
    assert [model.actuator(i).name for i in range(model.nu)] == [f"actuator{i}" for i in range(1, 8)] + ["gripper"]
    assert model.geom("left_pad").condim >= 4 and model.geom("right_pad").condim >= 4


def test_ranges_and_force_limits_match_limits_module(mj):
    model, _ = mj
    np.testing.assert_allclose(model.jnt_range[:7, 0], PANDA.q_min)
    np.testing.assert_allclose(model.jnt_range[:7, 1], PANDA.q_max)
    np.testing.assert_allclose(model.actuator_ctrlrange[:7], model.jnt_range[:7])
    np.testing.assert_allclose(model.actuator_forcerange[:7, 1], TAU_MAX)
    np.testing.assert_allclose(model.jnt_range[7:], [[0.0, 0.04], [0.0, 0.04]])
    np.testing.assert_allclose(model.actuator_ctrlrange[7], [0.0, gripper.MAX_WIDTH])


def test_home_keyframe(mj):
    model, data = mj
    key = model.key("home")
    np.testing.assert_allclose(key.qpos[:7], Q_HOME)
    np.testing.assert_allclose(key.qpos[7:], [0.04, 0.04])
    mujoco.mj_resetDataKeyframe(model, data, key.id)
    mujoco.mj_forward(model, data)
    assert data.ncon == 0  # no self-contact at home
    # The well-known Panda home: tcp about 0.31 m in front of the base, 0.49 m up, pointing down.
    np.testing.assert_allclose(data.site("tcp").xpos, [0.30689, 0.0, 0.48688], atol=1e-4)
    np.testing.assert_allclose(data.site("tcp").xmat.reshape(3, 3) @ [0, 0, 1], [0, 0, -1], atol=1e-9)


def test_hand_frames(mj):
    model, data = mj
    data.qpos[:7] = Q_HOME
    mujoco.mj_forward(model, data)
    flange = np.eye(4)
    flange[:3, :3] = data.site("flange").xmat.reshape(3, 3)
    flange[:3, 3] = data.site("flange").xpos
    hand = np.eye(4)
    hand[:3, :3] = data.body("hand").xmat.reshape(3, 3)
    hand[:3, 3] = data.body("hand").xpos
    rel = np.linalg.inv(flange) @ hand
    c, s = np.cos(gripper.FLANGE_TO_HAND_YAW), np.sin(gripper.FLANGE_TO_HAND_YAW)
    np.testing.assert_allclose(rel[:3, :3], [[c, -s, 0], [s, c, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(rel[:3, 3], 0.0, atol=1e-12)
    tcp_in_hand = np.linalg.inv(hand) @ np.append(data.site("tcp").xpos, 1.0)
    np.testing.assert_allclose(tcp_in_hand[:3], [0, 0, gripper.HAND_TCP_OFFSET], atol=1e-12)


def test_finger_geometry_matches_gripper_module(mj):
    model, data = mj
    for pad, side in (("left_pad", 1), ("right_pad", 2)):
        geom = model.geom(pad)
        np.testing.assert_allclose(geom.size, [gripper.FINGER_WIDTH / 2, gripper.FINGER_THICKNESS / 2,
                                               gripper.FINGER_LENGTH / 2])
    palm = model.geom("palm")
    np.testing.assert_allclose(palm.size, gripper.PALM_HALF_EXTENTS)
    np.testing.assert_allclose(palm.pos, gripper.PALM_CENTER)
    # With the fingers at 0.03 m each the pad centres sit where gripper_boxes(0.06) puts them.
    data.qpos[:7] = Q_HOME
    data.qpos[7:] = 0.03
    mujoco.mj_forward(model, data)
    hand_R = data.body("hand").xmat.reshape(3, 3)
    hand_p = data.body("hand").xpos
    boxes = {b.name: b for b in gripper.gripper_boxes(0.06)}
    for pad, box in (("left_pad", "left_finger"), ("right_pad", "right_finger")):
        local = hand_R.T @ (data.geom(pad).xpos - hand_p)
        np.testing.assert_allclose(local, boxes[box].center, atol=1e-12)


def test_pinocchio_and_mujoco_agree_on_tcp(mj):
    model, data = mj
    kin = PandaKinematics()
    rng = np.random.default_rng(0)
    Q = kin.random_configurations(1000, rng)
    pin_model = pin.buildModelFromMJCF(str(PANDA_XML))
    pin_data = pin_model.createData()
    tcp_id = pin_model.getFrameId("tcp")
    mj_pose = np.empty((1000, 4, 4))
    pin_pose = np.empty((1000, 4, 4))
    for i, q in enumerate(Q):
        data.qpos[:7] = q
        data.qpos[7:] = 0.04
        mujoco.mj_kinematics(model, data)
        mj_pose[i] = np.eye(4)
        mj_pose[i, :3, :3] = data.site("tcp").xmat.reshape(3, 3)
        mj_pose[i, :3, 3] = data.site("tcp").xpos
        pin.framesForwardKinematics(pin_model, pin_data, np.append(q, [0.04, 0.04]))
        pin_pose[i] = pin_data.oMf[tcp_id].homogeneous
    np.testing.assert_allclose(pin_pose[:, :3, 3], mj_pose[:, :3, 3], atol=1e-6)
    np.testing.assert_allclose(pin_pose[:, :3, :3], mj_pose[:, :3, :3], atol=1e-6)
    np.testing.assert_allclose(kin.fk_batch(Q, "tcp"), mj_pose, atol=1e-6)


def test_attaches_into_a_world_and_servos_track():
    child = mujoco.MjSpec.from_file(str(PANDA_XML))
    world = mujoco.MjSpec()
    world.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_PLANE, size=[2, 2, 0.1])
    box = world.worldbody.add_body(name="object", pos=[0.6, 0.0, 0.5])
    box.add_freejoint()
    box.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.02, 0.02, 0.02])
    world.worldbody.add_frame(pos=[0, 0, 0]).attach_body(child.body("link0"), "robot/", "")
    model = world.compile()
    data = mujoco.MjData(model)
    arm = [model.joint(f"robot/{j}").qposadr[0] for j in ARM_JOINTS]
    fingers = [model.joint(f"robot/finger_joint{i}").qposadr[0] for i in (1, 2)]
    data.qpos[arm] = Q_HOME
    target = Q_HOME + np.array([0.2, 0.1, -0.1, 0.2, 0.2, -0.2, 0.3])
    data.ctrl[:7] = target
    data.ctrl[model.actuator("robot/gripper").id] = 0.02
    for _ in range(1500):  # 3 s at the default 2 ms step
        mujoco.mj_step(model, data)
    np.testing.assert_allclose(data.qpos[arm], target, atol=0.01)
    np.testing.assert_allclose(data.qpos[fingers], [0.01, 0.01], atol=2e-3)


@pytest.mark.parametrize("integrator", ["mjINT_EULER", "mjINT_IMPLICITFAST"])
@pytest.mark.parametrize("timestep", [0.001, 0.002])
def test_servos_follow_a_fast_smooth_move(integrator, timestep):
    model = mujoco.MjModel.from_xml_path(str(PANDA_XML))
    model.opt.timestep = timestep
    model.opt.integrator = getattr(mujoco.mjtIntegrator, integrator)
    data = mujoco.MjData(model)
    data.qpos[:7] = Q_HOME
    data.qpos[7:] = 0.04
    # A quintic move whose peak speed is about the Panda's velocity limits.
    delta = np.array([0.9, 0.6, -0.9, 0.9, 1.1, -1.0, 1.1])
    duration = 0.8
    worst = 0.0
    for k in range(int(1.2 / timestep)):
        s = min((k + 1) * timestep / duration, 1.0)
        data.ctrl[:7] = Q_HOME + (10 * s**3 - 15 * s**4 + 6 * s**5) * delta
        data.ctrl[7] = 0.05
        mujoco.mj_step(model, data)
        worst = max(worst, np.abs(data.qpos[:7] - data.ctrl[:7]).max())
    assert worst < 0.03
    np.testing.assert_allclose(data.qpos[:7], data.ctrl[:7], atol=1e-3)
    np.testing.assert_allclose(data.qpos[7:9], [0.025, 0.025], atol=1e-3)
