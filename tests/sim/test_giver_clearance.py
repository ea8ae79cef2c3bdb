"""bench/giver_clearance.py: the kinematic replay of a recorded episode measures how near the robot
came to the giver (far at home, zero with the hand put into the giver's palm)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from common import messages as m
from common.geometry import matrix_to_pose
from common.robot.ik import solve_ik_one
from common.robot.kinematics import PandaKinematics
from common.robot.limits import Q_HOME
from services.sim.scenario import load_scenario
from services.sim.world import World
from tests.support import load_bench, write_recording

MS = 1_000_000
SCENARIO = "systematic_banana_flat"


@pytest.fixture(scope="module")
def bench():
    return load_bench("giver_clearance")


def _recording(path: Path, q_at) -> None:
    """One episode of SCENARIO seed 0: robot/state at 120 Hz for 6 s with q_at(t), task 'approach'."""
    ee = matrix_to_pose(np.eye(4))
    msgs: list[tuple[str, m.Message]] = [("sim/episode", m.EpisodeEvent(
        header=m.Header(stamp_ns=0), event="start", scenario=SCENARIO, object="banana"))]
    msgs.append(("planner/status", m.TaskStatus(header=m.Header(stamp_ns=MS), state="approach")))
    for k in range(720):
        t = k * 8.33e-3
        msgs.append(("robot/state", m.RobotState(header=m.Header(stamp_ns=int(t * 1e9) + 2 * MS), q=q_at(t),
                                                 dq=np.zeros(7), gripper_width=0.08, ee_pose=ee)))
    msgs.append(("sim/episode", m.EpisodeEvent(header=m.Header(stamp_ns=6100 * MS), event="end", scenario=SCENARIO,
                                               object="banana", success=False, flags=["timeout"])))
    write_recording(path, msgs)


def test_the_robot_at_home_is_far_from_the_giver_and_a_hand_in_the_palm_is_not(bench, tmp_path):
    home = tmp_path / "home.mcap"
    _recording(home, lambda t: np.asarray(Q_HOME, float))
    (ep,) = list(bench.episodes(str(home)))
    assert ep.scenario == SCENARIO and len(ep.states) == 720 and ep.result == "timeout"
    far = bench.closest_approach(ep, cap=0.05)
    assert far["min_cm"] == pytest.approx(5.0)  # nothing within the cap

    # the hand frame put on the giver's palm (where the script holds it at 5 s, the still pose)
    w = World(load_scenario(SCENARIO), 0)
    palm = w.script.palm_pose(5.0, False)
    kin = PandaKinematics()
    ik = solve_ik_one(kin, palm, np.asarray(Q_HOME, float), time_limit=0.5, rng=np.random.default_rng(0))
    assert ik.success.all()
    q_in = ik.q[0]
    into = tmp_path / "into.mcap"
    _recording(into, lambda t: q_in if t >= 5.0 else np.asarray(Q_HOME, float))
    near = bench.closest_approach(next(bench.episodes(str(into))), cap=0.05)
    assert near["min_cm"] <= 0.0 and near["t_s"] >= 5.0 and near["task"] == "approach"
    assert "human" in near["pair"] and "panda" in near["pair"]
    s = bench.summarize([far, near])
    assert s["episodes"] == 2 and s["under_1cm"] == 1 and s["grasp_under_1cm"] == 0
