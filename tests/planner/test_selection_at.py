"""bench/selection_at.py: the planner's verdict on each grasp of a recorded set (a reachable
grasp in front of the robot is feasible, one 2 m away has no IK), from the inputs last received
before the asked time."""

from __future__ import annotations

import numpy as np
import pytest

from common import messages as m
from common.geometry import make_transform, matrix_to_pose
from common.robot.kinematics import PandaKinematics
from common.robot.limits import Q_HOME
from tests.support import load_bench, write_recording

MS = 1_000_000
SCENARIO = "systematic_cereal_box_flat"


@pytest.fixture(scope="module")
def bench():
    return load_bench("selection_at")


def _grasp(x: float) -> np.ndarray:
    # from above, turned as the hand is at home
    R = PandaKinematics().fk(np.asarray(Q_HOME, float), "hand")[:3, :3]
    return make_transform(R, [x, 0.0, 0.30])


def _recording(path) -> None:
    rng = np.random.default_rng(0)
    box = (rng.uniform(-1, 1, (400, 3)) * [0.015, 0.015, 0.03] + [0.5, 0.0, 0.19]).astype(np.float32)
    hand = (rng.uniform(-1, 1, (200, 3)) * 0.02 + [0.62, 0.0, 0.12]).astype(np.float32)
    # the palm frame's x runs from the wrist to the palm: the forearm lies behind it, away from the robot
    palm = matrix_to_pose(make_transform(np.diag([-1.0, -1.0, 1.0]), [0.62, 0.0, 0.12]))
    msgs: list = [("sim/episode", m.EpisodeEvent(header=m.Header(stamp_ns=0), event="start", scenario=SCENARIO,
                                                 object="cereal_box"))]
    for k, t_ms in enumerate((100, 200, 300)):
        h = m.Header(stamp_ns=t_ms * MS)
        msgs.append(("robot/state", m.RobotState(header=h, q=np.asarray(Q_HOME, float), dq=np.zeros(7),
                                                 gripper_width=0.08, ee_pose=matrix_to_pose(np.eye(4)))))
        msgs.append(("perception/clouds", m.HandObjectClouds(header=h, hand_points=hand, object_points=box, palm=palm,
                                                             crop_radius_m=0.2)))
        # the set changes at 300 ms: asked for 250 ms, the script must take the 200 ms set
        x_far = 2.5 if t_ms < 300 else 0.5
        poses = np.stack([_grasp(0.5), _grasp(x_far)])
        msgs.append(("grasping/grasps", m.GraspSet(header=h, poses=poses, scores=np.array([0.3, 0.6], np.float32),
                                                   ids=np.array([1, 2 + k]), widths=np.array([0.04, 0.04], np.float32))))
    write_recording(path, msgs)


def test_verdicts_name_the_feasible_grasp_and_the_unreachable_one(bench, tmp_path):
    rec = tmp_path / "rec.mcap"
    _recording(rec)
    grasps, clouds, state = bench.inputs_at(str(rec), SCENARIO, 0.25)
    assert grasps.header.stamp_ns == 200 * MS and list(grasps.ids) == [1, 3]
    rows = bench.verdicts(grasps, clouds, state)
    assert len(rows) == 4  # each grasp and its flip
    assert [r["score"] for r in rows] == sorted((r["score"] for r in rows), reverse=True)
    far = [r for r in rows if r["id"] == 3]
    near = [r for r in rows if r["id"] == 1]
    assert all(r["verdict"] == "no_ik" for r in far)  # 2.5 m out: past the arm's reach
    assert any(r["verdict"].startswith("feasible") for r in near)
    with pytest.raises(SystemExit):
        bench.inputs_at(str(rec), "household_b_book", 1.0)  # no such episode
