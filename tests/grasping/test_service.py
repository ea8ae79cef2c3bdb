"""The handover-grasping daemon as a real process: clouds in, grasps out; bad clouds counted."""

from __future__ import annotations

import json
import time

import numpy as np

from common import codec
from common import messages as m
from common.geometry import matrix_to_pose
from tests.grasping.clouds import blob, cylinder_cloud
from tests.support import wait_for

VIEW = np.array([1.0, 0.0, -0.3])
OBJ = np.array([0.6, 0.0, 0.4])


def _clouds(rng, stamp_ns: int, source_ns: int, obj=None) -> m.HandObjectClouds:
    if obj is None:
        obj = cylinder_cloud(OBJ, 0.03, 0.16, 900, VIEW, rng)
    hand = blob(OBJ + [0.05, 0.0, -0.09], [0.012, 0.02, 0.015], 300, rng)
    palm = np.eye(4)
    palm[:3, 3] = OBJ + [0.06, 0.0, -0.09]
    return m.HandObjectClouds(header=m.Header(stamp_ns=stamp_ns, source_stamp_ns=source_ns),
                              hand_points=hand, object_points=obj, palm=matrix_to_pose(palm))


def test_service_publishes_grasps_and_counts_bad_clouds(bus, start_service):
    rng = np.random.default_rng(0)
    grasps = bus.subscribe("grasping/grasps", m.GraspSet, queue=50)
    metrics = bus.subscribe("metrics/grasping", m.ServiceMetrics)
    pub = bus.publisher("perception/clouds", m.HandObjectClouds)
    eye = OBJ - 0.9 * VIEW / np.linalg.norm(VIEW)
    svc = start_service("services.grasping.service", "--set", "publish_best=50",
                        "--set", "camera_position=" + json.dumps([float(v) for v in eye]))
    assert wait_for(lambda: "grasping" in bus.live_services(0.5), timeout=30), svc.log()

    # publish at 5 Hz until three grasp sets came back (the service keeps only the newest cloud)
    sources, got = [], []
    deadline = time.monotonic() + 30
    while len(got) < 3 and time.monotonic() < deadline:
        now = time.time_ns()
        sources.append(now - 7)
        pub.put(_clouds(rng, now, sources[-1]))
        time.sleep(0.2)
        got += grasps.drain()
    assert len(got) >= 3, svc.log()
    assert {g.header.source_stamp_ns for g in got} <= set(sources)
    last = got[-1]
    assert 0 < len(last.poses) <= 50
    # best first: the first may be last frame's best, kept while within keep_best_margin of the top
    assert np.all(np.diff(last.scores[1:]) <= 0)
    assert last.scores[0] >= (1 - 0.3) * last.scores.max()
    assert len(set(last.ids.tolist())) == len(last.ids)
    R = last.poses[:, :3, :3]
    assert np.allclose(np.einsum("nji,njk->nik", R, R), np.eye(3), atol=1e-6)
    # ids carry over between frames
    assert len(set(got[-1].ids.tolist()) & set(got[-2].ids.tolist())) > 0

    # bad clouds, one at a time (the service keeps only the newest cloud): empty, huge (1 m wide),
    # NaN (built without validation: the bus must catch it)
    def counter(name):
        msg = metrics.latest()
        if msg is None:
            return 0
        return msg.decode_errors.get("perception/clouds", 0) if name == "decode" else msg.counters.get(name, 0)

    def until_counted(name, make):
        # re-sent each half second: a busy service skips clouds that went stale meanwhile
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline:
            make()
            if wait_for(lambda: counter(name) >= 1, timeout=0.5):
                return True
        return False

    def empty():
        now = time.time_ns()
        pub.put(_clouds(rng, now, now, obj=np.zeros((0, 3), np.float32)))

    def huge():
        now = time.time_ns()
        pts = rng.uniform(-0.5, 0.5, (500, 3)).astype(np.float32) + OBJ.astype(np.float32)
        pub.put(_clouds(rng, now, now, obj=pts))

    def nan():
        now = time.time_ns()
        good = _clouds(rng, now, now)
        nan_obj = good.object_points.copy()
        nan_obj[10] = np.nan
        bad = m.HandObjectClouds.model_construct(header=good.header, hand_points=good.hand_points,
                                                 object_points=nan_obj, palm=good.palm)
        pub.put_bytes(codec.encode(bad))

    for name, make in (("rejected_empty", empty), ("rejected_huge", huge), ("decode", nan)):
        assert until_counted(name, make), (name, metrics.latest(), svc.log())
    msg = metrics.latest()
    assert msg.counters["rejected"] >= 2
    assert svc.alive()
    assert svc.stop() == 0, svc.log()[-4000:]
