"""The sim's Franka driver: bad commands are rejected and counted, reflex hold, gripper grasp."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from common.robot.limits import Q_HOME, Q_MAX  # noqa: E402
from services.sim.config import DriverConfig  # noqa: E402
from services.sim.robot import SimRobot  # noqa: E402
from services.sim.robot import PANDA_XML  # noqa: E402


def panda_world(box_width: float | None = None):
    """The Panda alone on the world origin, optionally with a box held up between the pads."""
    spec = mujoco.MjSpec()
    spec.option.timestep = 0.001
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.attach(mujoco.MjSpec.from_file(str(PANDA_XML)), prefix="panda/", frame=spec.worldbody.add_frame())
    model0 = spec.compile()
    data0 = mujoco.MjData(model0)
    qadr = [model0.jnt_qposadr[mujoco.mj_name2id(model0, mujoco.mjtObj.mjOBJ_JOINT, f"panda/joint{i}")] for i in range(1, 8)]
    data0.qpos[qadr] = Q_HOME
    mujoco.mj_kinematics(model0, data0)
    tcp = data0.site_xpos[mujoco.mj_name2id(model0, mujoco.mjtObj.mjOBJ_SITE, "panda/tcp")].copy()
    R = data0.site_xmat[mujoco.mj_name2id(model0, mujoco.mjtObj.mjOBJ_SITE, "panda/tcp")].reshape(3, 3)
    if box_width is not None:
        # A fixed box at the tcp, its y side (the closing direction) box_width wide.
        quat = np.empty(4)
        mujoco.mju_mat2Quat(quat, R.reshape(9))
        spec.worldbody.add_geom(name="box", type=mujoco.mjtGeom.mjGEOM_BOX, pos=tcp.tolist(), quat=quat.tolist(),
                                size=[0.01, box_width / 2, 0.01])
    model = spec.compile()
    data = mujoco.MjData(model)
    data.qpos[qadr] = Q_HOME
    for f in ("finger_joint1", "finger_joint2"):
        data.qpos[model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "panda/" + f)]] = 0.04
    mujoco.mj_forward(model, data)
    return model, data


def run(model, data, robot, seconds, dt=0.002):
    for _ in range(int(round(seconds / dt))):
        robot.update(data.time, dt)
        mujoco.mj_step(model, data, nstep=int(round(dt / model.opt.timestep)))


def test_bad_joint_commands_are_rejected_and_counted():
    model, data = panda_world()
    robot = SimRobot(model, data, DriverConfig())
    q = Q_HOME.copy()
    nan = q.copy()
    nan[2] = np.nan
    beyond = q.copy()
    beyond[3] = Q_MAX[3] + 0.01
    jump = q.copy()
    jump[0] += 1.0
    assert not robot.command_joint(nan, None, 0.0)
    assert not robot.command_joint(beyond, None, 0.0)
    assert not robot.command_joint(jump, None, 0.0)
    assert not robot.command_joint(q, np.full(7, 5.0), 0.0)
    assert not robot.command_joint(q[:6], None, 0.0)
    assert robot.rejected == {"non_finite": 1, "position_limit": 1, "jump": 1, "velocity_limit": 1, "shape": 1}
    assert robot.rejected_total == 5 and robot.accepted == 0
    # the arm did not move
    run(model, data, robot, 0.1)
    assert np.allclose(data.qpos[robot.qadr], Q_HOME, atol=1e-3)
    # a good one is taken
    good = q.copy()
    good[0] += 0.05
    assert robot.command_joint(good, np.zeros(7), data.time)
    assert robot.accepted == 1


def test_tracks_commands_then_holds_when_they_stop():
    model, data = panda_world()
    robot = SimRobot(model, data, DriverConfig(hold_after_s=0.05))
    # a slow sweep of joint 1 at 0.5 rad/s, commanded every 2 ms for 0.4 s
    dt = 0.002
    for k in range(200):
        t = data.time
        q = Q_HOME.copy()
        q[0] += 0.5 * (t + dt)
        dq = np.zeros(7)
        dq[0] = 0.5
        assert robot.command_joint(q, dq, t)
        run(model, data, robot, dt)
    assert abs(data.qpos[robot.qadr[0]] - 0.2) < 0.02
    moving_at_stop = data.qvel[robot.dadr[0]]
    assert moving_at_stop > 0.3
    # commands stop: within 50 ms the driver holds where the arm is, and it comes to rest
    run(model, data, robot, 0.3)
    assert robot.holding
    assert abs(data.qvel[robot.dadr[0]]) < 0.01
    assert 0.2 < data.qpos[robot.qadr[0]] < 0.26


@pytest.mark.parametrize("box", [0.04, None])
def test_grasp_closes_with_limited_force_and_reports_grasped(box):
    model, data = panda_world(box)
    robot = SimRobot(model, data)
    from common import messages as m

    assert robot.command_gripper(m.GripperCommand(header=m.Header(stamp_ns=0), action="grasp", width=0.0, speed=0.1, force=40.0))
    run(model, data, robot, 1.2)
    if box is None:
        assert robot.width() < 0.002 and not robot.grasped()
    else:
        assert abs(robot.width() - box) < 0.003
        assert robot.grasped()
        # the squeeze is limited to the commanded force
        assert abs(data.actuator_force[robot.grip_act]) <= 40.0 + 1e-6
    assert robot.gripper_closings == 1
    robot.command_gripper(m.GripperCommand(header=m.Header(stamp_ns=0), action="move", width=0.08, speed=0.1))
    run(model, data, robot, 1.0)
    assert robot.width() > 0.075 and not robot.grasped()


def test_a_blocked_grasp_squeezes_with_its_force_at_once():
    # the Franka Hand's grasp switches to force control on contact: 0.05 s after the fingers
    # stop on a 6 cm box, at full speed, the squeeze is (nearly) the commanded force, long before
    # the 0.2 m/s ramp could reach the goal width of 0
    from common import messages as m

    model, data = panda_world(0.06)
    robot = SimRobot(model, data)
    robot.command_gripper(m.GripperCommand(header=m.Header(stamp_ns=0), action="grasp", width=0.0, speed=0.2, force=40.0))
    t_touch = None
    for _ in range(300):
        run(model, data, robot, 0.002)
        if t_touch is None and robot.width() < 0.0605:
            t_touch = data.time
        if t_touch is not None and data.time >= t_touch + 0.05:
            break
    assert t_touch is not None and robot.grip_set > 0.02  # the ramp is far from its goal
    assert abs(data.actuator_force[robot.grip_act]) > 35.0
