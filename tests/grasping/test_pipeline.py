"""Frame-to-frame pipeline: bad clouds, following the palm, stability while the hand is still."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from common.geometry import rotation_angle
from services.grasping.analytic import AnalyticParams, hand_collision, prepare_frame
from services.grasping.pipeline import AnalyticBackend, GraspPipeline, PipelineParams, check_cloud
from services.grasping.refine import RefineParams
from tests.grasping.clouds import blob, cylinder_cloud

VIEW = np.array([1.0, 0.0, -0.3])
OBJ = np.array([0.6, 0.0, 0.4])
A = AnalyticParams(viewpoint=tuple(OBJ - 0.9 * VIEW / np.linalg.norm(VIEW)))


def _scene(rng, offset=np.zeros(3)):
    obj = cylinder_cloud(OBJ + offset, 0.03, 0.16, 900, VIEW, rng)
    hand = blob(OBJ + offset + [0.05, 0.0, -0.09], [0.012, 0.02, 0.015], 300, rng)
    palm = np.eye(4)
    palm[:3, 3] = OBJ + offset + [0.06, 0.0, -0.09]
    return obj, hand, palm


def _pipeline(**kw) -> GraspPipeline:
    b = AnalyticBackend(A)
    return GraspPipeline(b, b, PipelineParams(analytic=A, **kw), seed=0)


def test_check_cloud_reasons():
    p = PipelineParams()
    rng = np.random.default_rng(0)
    good = rng.normal(OBJ, 0.03, (200, 3)).astype(np.float32)
    hand = np.zeros((0, 3), np.float32)
    assert check_cloud(good, hand, p) is None
    assert check_cloud(good[:5], hand, p) == "rejected_empty"
    assert check_cloud(np.zeros((0, 3)), hand, p) == "rejected_empty"
    bad = good.copy()
    bad[3, 1] = np.nan
    assert check_cloud(bad, hand, p) == "rejected_nonfinite"
    huge = good.copy()
    huge[0] = [50.0, 0.0, 0.0]
    assert check_cloud(huge, hand, p) == "rejected_huge"
    assert check_cloud(good + 10.0, hand, p) == "rejected_far"
    assert check_cloud(good[:, :2], hand, p) == "rejected_shape"


def test_set_follows_the_palm_when_the_hand_moves():
    rng = np.random.default_rng(1)
    pl = _pipeline()
    obj, hand, palm = _scene(rng)
    first = pl.process(obj, hand, palm).state
    best_id = int(first.ids[0])
    ref = first.poses[0].copy()
    shift = np.array([0.05, -0.04, 0.03])  # 7 cm: far beyond the +-2 cm perturbation
    obj, hand, palm = _scene(rng, shift)
    res = pl.process(obj, hand, palm)
    assert res.carried
    ids = res.state.ids.tolist()
    assert best_id in ids
    moved = res.state.poses[ids.index(best_id)]
    assert np.linalg.norm(moved[:3, 3] - (ref[:3, 3] + shift)) <= 0.02 * np.sqrt(3) + 1e-9
    assert np.allclose(moved[:3, :3], ref[:3, :3])
    # the set survived the move (most ids kept)
    assert len(set(first.ids.tolist()) & set(ids)) >= 0.7 * len(first)


def test_without_following_the_set_is_lost_and_resampled():
    rng = np.random.default_rng(1)
    pl = _pipeline(follow_palm=False)
    obj, hand, palm = _scene(rng)
    first_ids = set(pl.process(obj, hand, palm).state.ids.tolist())
    obj, hand, palm = _scene(rng, np.array([0.05, -0.04, 0.03]))
    res = pl.process(obj, hand, palm)
    assert res.refine.resampled > 0
    assert len(first_ids & set(res.state.ids.tolist())) < len(first_ids) // 2


def test_best_grasp_is_steady_while_the_hand_is_still():
    rng = np.random.default_rng(2)
    pl = _pipeline()
    steps_cm, steps_deg = [], []
    prev = None
    for _ in range(12):
        obj, hand, palm = _scene(rng)  # a fresh noisy sample of the same surface each frame
        best = pl.process(obj, hand, palm).state.poses[0]
        if prev is not None:
            steps_cm.append(100 * np.linalg.norm(best[:3, 3] - prev[:3, 3]))
            steps_deg.append(np.degrees(rotation_angle(best[:3, :3], prev[:3, :3])))
        prev = best
    assert np.median(steps_cm) < 1.0
    assert np.median(steps_deg) < 10.0


def test_grasps_touching_a_flickering_hand_keep_their_ids_but_are_never_in_the_result():
    rng = np.random.default_rng(3)
    pl = _pipeline(refine=RefineParams(hand_frames_to_drop=3))
    obj, hand, palm = _scene(rng)
    first = pl.process(obj, hand, palm).state
    assert len(first) > 20
    # one frame's hand cloud grows a blob over the object's middle (segmentation flicker)
    obj2, hand2, palm2 = _scene(rng)
    blob_pts = blob(OBJ + [0.0, 0.0, 0.02], [0.02, 0.04, 0.02], 200, rng)
    res = pl.process(obj2, np.concatenate([hand2, blob_pts]), palm2)
    # the result holds none that touch that frame's hand ...
    f = prepare_frame(obj2, np.concatenate([hand2, blob_pts]), palm2, A, np.random.default_rng(0))
    assert not hand_collision(replace(f, hand=np.concatenate([hand2, blob_pts])), res.state.poses, A).any()
    held_back = set(pl.state.ids.tolist()) - set(res.state.ids.tolist())
    assert held_back  # ... but the kept set does
    # the blob is gone on the next frame: those grasps come back under the same ids
    obj3, hand3, palm3 = _scene(rng)
    back = set(pl.process(obj3, hand3, palm3).state.ids.tolist())
    assert len(held_back & back) >= len(held_back) // 2
