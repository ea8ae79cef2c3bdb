"""bench/planner.py's sim scenes: the shipped npz loads as planner inputs, and extraction from a
recording picks presented (clouds, grasps) pairs with the nearest robot state."""

from __future__ import annotations

import json

import numpy as np
import pytest

from common import messages as m
from common.geometry import make_transform, matrix_to_pose
from services.planner.config import PlannerConfig
from tests.support import ROOT, load_bench, write_recording

MS = 1_000_000


@pytest.fixture(scope="module")
def bench():
    return load_bench("planner")


def test_shipped_sim_scenes_load_as_planner_inputs(bench):
    path = ROOT / "bench" / "data" / "sim_scenes.npz"
    assert path.stat().st_size < 1_000_000
    sim = bench.SimScenes(path)
    assert len(sim.scenes) >= 30 and sim.sequences
    cfg = PlannerConfig()
    for f in sim.scenes[:5] + [sim.sequences[0][0]]:
        gs, cl = sim.frame(f)
        assert 0 < len(cl.hand_points) <= cfg.max_check_points
        assert len(gs.poses) == len(gs.ids) == len(gs.scores) > 0
        R = gs.poses[:, :3, :3]
        assert np.allclose(R @ np.swapaxes(R, 1, 2), np.eye(3), atol=1e-3)
        assert gs.header.source_stamp_ns == cl.header.stamp_ns <= gs.header.stamp_ns
        assert sim.q(f).shape == (7,)
    filled = bench.fill_grasps(sim.frame(sim.scenes[0])[0], 100)
    assert len(filled.poses) == 100 and len(set(filled.ids.tolist())) == 100
    for a, b in sim.sequences:
        stamps = [sim.stamp(f) for f in range(a, b)]
        assert stamps == sorted(stamps) and len({sim.episode(f) for f in range(a, b)}) == 1


def test_extraction_pairs_grasps_with_their_clouds_while_presented(bench, tmp_path):
    rng = np.random.default_rng(0)
    palm = matrix_to_pose(make_transform(np.eye(3), [0.6, 0.0, 0.4]))
    msgs: list[tuple[str, m.Message]] = []

    def ep(event, t):
        msgs.append(("sim/episode", m.EpisodeEvent(header=m.Header(stamp_ns=t), event=event,
                                                   scenario="test_scene", object="box")))

    ep("start", 0)
    ep("presented", 1000 * MS)
    for k in range(60):  # 4 s at 15 Hz; the hand is presented after 1 s
        t = 500 * MS + k * 66 * MS
        msgs.append(("robot/state", m.RobotState(header=m.Header(stamp_ns=t), q=np.full(7, k * 0.01),
                                                 dq=np.zeros(7), gripper_width=0.08, ee_pose=palm)))
        hand = (rng.normal(0, 0.03, (900, 3)) + [0.65, 0, 0.4]).astype(np.float32)
        obj = (rng.normal(0, 0.02, (300, 3)) + [0.6, 0, 0.4]).astype(np.float32)
        msgs.append(("perception/clouds", m.HandObjectClouds(header=m.Header(stamp_ns=t), hand_points=hand,
                                                             object_points=obj, palm=palm)))
        poses = np.repeat(make_transform(np.eye(3), [0.55, 0.0, 0.4])[None], 5, axis=0)
        msgs.append(("grasping/grasps", m.GraspSet(
            header=m.Header(stamp_ns=t + 40 * MS, source_stamp_ns=t), poses=poses,
            scores=np.full(5, 0.6, np.float32), ids=np.arange(5) + k, widths=np.full(5, 0.04, np.float32))))
    ep("end", 5000 * MS)
    rec = tmp_path / "rec.mcap"
    write_recording(rec, msgs)
    out = tmp_path / "scenes.npz"
    info = bench.extract_scenes([rec], out, n_scenes=10, seq_s=2.0, min_seq_s=1.0)
    assert info["scenes"] == 10 and info["sequences"] >= 1
    sim = bench.SimScenes(out)
    d = sim.d
    # every frame is presented, its clouds are the set's source, strided to max_check_points
    assert (d["frame_cloud_stamp_ns"] >= 1000 * MS).all()
    assert np.diff(d["hand_offsets"]).max() == PlannerConfig().max_check_points
    f = sim.scenes[3]
    gs, cl = sim.frame(f)
    assert gs.header.stamp_ns - cl.header.stamp_ns == 40 * MS
    k = round((cl.header.stamp_ns - 500 * MS) / (66 * MS))
    assert np.allclose(sim.q(f), k * 0.01, atol=0.011)  # the nearest robot state (at the set's stamp)
    assert json.loads(str(d["meta"]))["max_hand_points"] == PlannerConfig().max_check_points
    runs = list(bench.sim_still_runs(sim, 1))
    phases = [p for p, *_ in runs[0][1]]
    assert phases[0] == "still" and phases[-1] == "turn"
