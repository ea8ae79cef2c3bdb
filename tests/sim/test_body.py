"""Simulated body tracking: rate, latency, noise, dropouts, field of view."""

import numpy as np

from services.sim.body import BodyTrackerSim
from services.sim.camera import intrinsics_from_fovy
from services.sim.config import BodyTrackingConfig

K = intrinsics_from_fovy(640, 360, 59.0)
T_CAM = np.eye(4)  # camera at the base origin, looking along base +z (optical frame = base)
IN_VIEW = {"wrist": np.array([0.0, 0.0, 0.9]), "palm": np.array([0.0, 0.02, 1.0]),
           "hand_tip": np.array([0.0, 0.05, 1.05]), "thumb": np.array([0.03, 0.02, 1.0])}


def drive(tracker: BodyTrackerSim, seconds: float, kps=IN_VIEW, dt=0.002):
    delivered = []
    t = 0.0
    while t < seconds:
        if tracker.due(t):
            tracker.capture(t, kps, T_CAM, K)
        delivered += [(t, o) for o in tracker.ready(t)]
        t += dt
    return delivered


def test_rate_and_latency():
    tr = BodyTrackerSim(BodyTrackingConfig(latency_s=0.2, dropout_start=0.0), np.random.default_rng(0))
    out = drive(tr, 3.0)
    captures = np.array([o.capture_s for _, o in out])
    assert abs(np.median(np.diff(captures)) - 1 / 15) < 0.003
    lag = np.array([t - o.capture_s for t, o in out])
    assert np.all(lag >= 0.2 - 1e-9) and np.all(lag < 0.2 + 0.003)
    assert all(o.tracked for _, o in out)


def test_latency_is_configurable():
    tr = BodyTrackerSim(BodyTrackingConfig(latency_s=0.03), np.random.default_rng(0))
    out = drive(tr, 1.0)
    assert max(t - o.capture_s for t, o in out) < 0.033


def test_noise_and_dropouts():
    cfg = BodyTrackingConfig(noise_m=0.008, dropout_start=0.05, dropout_end=0.3)
    tr = BodyTrackerSim(cfg, np.random.default_rng(1))
    out = [o for _, o in drive(tr, 60.0)]
    tracked = [o for o in out if o.tracked]
    lost = len(out) - len(tracked)
    assert 0.05 < lost / len(out) < 0.35  # stationary share 0.05 / (0.05 + 0.3) = 14%
    err = np.array([o.keypoints["palm"][0] - IN_VIEW["palm"] for o in tracked])
    assert np.abs(err.mean(axis=0)).max() < 0.003
    assert 0.005 < err.std() < 0.013
    assert all(set(o.keypoints) == {"wrist", "palm", "hand_tip", "thumb"} for o in tracked)
    assert all(o.keypoints == {} for o in out if not o.tracked)


def test_out_of_view_is_not_tracked():
    behind = {k: v * np.array([1, 1, -1]) for k, v in IN_VIEW.items()}
    aside = {k: v + np.array([3.0, 0, 0]) for k, v in IN_VIEW.items()}
    for kps in (behind, aside):
        tr = BodyTrackerSim(BodyTrackingConfig(dropout_start=0.0), np.random.default_rng(2))
        out = drive(tr, 1.0, kps)
        assert out and not any(o.tracked for _, o in out)


def test_same_seed_same_observations():
    a = [o for _, o in drive(BodyTrackerSim(BodyTrackingConfig(), np.random.default_rng(5)), 2.0)]
    b = [o for _, o in drive(BodyTrackerSim(BodyTrackingConfig(), np.random.default_rng(5)), 2.0)]
    assert [o.tracked for o in a] == [o.tracked for o in b]
    for x, y in zip(a, b):
        for k in x.keypoints:
            assert np.array_equal(x.keypoints[k][0], y.keypoints[k][0])


def test_the_elbow_is_tracked_with_its_own_noise_and_leaves_the_other_joints_as_they_were():
    """The elbow (Kinect's ELBOW) comes with its own noise stream: the hand joints' noise of a
    seed is the same with or without it, so runs of a seed keep their giver and tracking."""
    with_elbow = dict(IN_VIEW, elbow=np.array([0.0, -0.28, 0.95]))
    cfg = BodyTrackingConfig(dropout_start=0.0, elbow_noise_m=0.012)
    a = [o for _, o in drive(BodyTrackerSim(cfg, np.random.default_rng(5)), 20.0, with_elbow)]
    b = [o for _, o in drive(BodyTrackerSim(cfg, np.random.default_rng(5)), 20.0)]
    assert all(set(o.keypoints) == set(with_elbow) for o in a)
    for x, y in zip(a, b):
        for k in IN_VIEW:
            assert np.array_equal(x.keypoints[k][0], y.keypoints[k][0])
    shared = np.array([o.keypoints["palm"][0] - IN_VIEW["palm"] for o in a])
    err = np.array([o.keypoints["elbow"][0] - with_elbow["elbow"] for o in a]) - shared
    assert 0.009 < err.std() < 0.016  # its own 12 mm (the frame's shared offset taken out with the palm's)

