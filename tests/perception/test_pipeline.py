"""The per-frame pipeline on synthetic frames: labels, base frame, self-filter, reasons, matching."""

from __future__ import annotations

import numpy as np

from common import messages as m
from common.geometry import make_transform, rot_axis, transform_points
from services.perception import synthetic as syn
from services.perception.config import CropConfig
from services.perception.pipeline import BodyMatcher, Extractor
from services.perception.segment import DepthSegmenter, SegInput, Segmenter

T_BASE_CAM = make_transform(rot_axis("x", -2.0) @ rot_axis("z", 0.3), np.array([1.2, -0.4, 0.9]))


class TruthSegmenter(Segmenter):
    """The mask the ideal network would give: the scene's own hand labels."""

    name = "truth"

    def __init__(self, labels: np.ndarray) -> None:
        self.labels = labels

    def mask(self, inp: SegInput) -> np.ndarray:
        return self.labels[inp.roi.slices] == syn.HAND


def _truth_points(frame, lab, palm, radius=0.2):
    from services.perception.cloud import CameraModel, backproject, depth_to_meters

    pts = backproject(depth_to_meters(frame.depth), CameraModel.from_msg(frame.intrinsics))
    inside = np.linalg.norm(pts - palm.astype(np.float32), axis=-1) <= radius
    return {k: transform_points(T_BASE_CAM, pts[inside & (lab == k)].astype(np.float64)) for k in (1, 2, 3)}


def test_ideal_mask_gives_the_true_hand_and_object_points_in_base():
    scene = syn.hand_scene()
    frame, body, lab = syn.frame_messages(scene, T_base_cam=T_BASE_CAM)
    ex = Extractor(TruthSegmenter(lab), CropConfig(voxel_m=0.0, flying_filter=False, fingertip_radius_m=0.0))
    res = ex.process(frame, body)
    assert res.reason is None
    truth = _truth_points(frame, lab, scene.keypoints["palm"])
    assert len(res.hand_points) == len(truth[1]) and len(res.object_points) == len(truth[2])
    assert np.allclose(np.sort(res.object_points[:, 0]), np.sort(truth[2][:, 0]), atol=1e-4)
    assert np.allclose(res.palm_base[:3, 3], transform_points(T_BASE_CAM, scene.keypoints["palm"][None])[0], atol=1e-6)
    assert np.allclose(res.palm_base[:3, :3] @ res.palm_base[:3, :3].T, np.eye(3), atol=1e-9)


def test_a_tracked_elbow_goes_to_the_clouds_in_base_and_none_without_one():
    scene = syn.hand_scene()
    frame, body, lab = syn.frame_messages(scene, T_base_cam=T_BASE_CAM)
    ex = Extractor(TruthSegmenter(lab), CropConfig(voxel_m=0.0, flying_filter=False))
    elbow_cam = np.asarray(scene.keypoints["wrist"]) + [0.0, 0.05, 0.27]
    with_elbow = body.model_copy(update={"keypoints": {**body.keypoints, "elbow": m.Keypoint(
        position=tuple(elbow_cam), confidence=0.8)}})
    res = ex.process(frame, with_elbow)
    assert res.reason is None
    want = transform_points(T_BASE_CAM, elbow_cam[None])[0]
    np.testing.assert_allclose(res.elbow_base, want, atol=1e-6)
    msg = res.message(m.Header(stamp_ns=frame.header.stamp_ns), 0.2)
    np.testing.assert_allclose(msg.elbow, want, atol=1e-6)
    assert msg.crop_radius_m == 0.2 and len(msg.object_points) == len(res.object_points)
    plain = ex.process(frame, body)
    assert plain.elbow_base is None and plain.message(m.Header(stamp_ns=1), None).elbow is None


def test_tracked_fingertips_join_the_hand_cloud():
    """A thumb behind the object is unseen by the camera; its tracked tip becomes hand points."""
    scene = syn.hand_scene()
    frame, body, lab = syn.frame_messages(scene, T_base_cam=T_BASE_CAM)
    seen = Extractor(TruthSegmenter(lab), CropConfig(voxel_m=0.0, flying_filter=False, fingertip_radius_m=0.0))
    with_tips = Extractor(TruthSegmenter(lab), CropConfig(voxel_m=0.0, flying_filter=False, fingertip_radius_m=0.015))
    a, b = seen.process(frame, body), with_tips.process(frame, body)
    tips = [k for k in ("thumb", "hand_tip") if k in scene.keypoints]
    assert tips
    extra = b.hand_points[len(a.hand_points):]
    assert len(extra) == 25 * len(tips) and len(b.object_points) == len(a.object_points)
    for k in tips:
        c = transform_points(T_BASE_CAM, scene.keypoints[k][None])[0]
        d = np.linalg.norm(extra - c, axis=1)
        assert (d < 0.0151).sum() >= 25  # the tip and a 1.5 cm shell round it


def test_robot_points_are_removed_with_the_robot_model():
    scene = syn.hand_scene(with_robot=True)
    frame, body, lab = syn.frame_messages(scene, T_base_cam=T_BASE_CAM)
    robot = np.array([transform_points(T_BASE_CAM, c[None])[0] for c, r, k in scene.spheres if k == syn.ROBOT])
    radii = np.array([r for c, r, k in scene.spheres if k == syn.ROBOT])

    def robot_distance(q, pts):  # a sphere model of the gripper, as common/robot's SphereModel gives
        return (np.linalg.norm(pts[:, None] - robot[None], axis=-1) - radii).min(axis=1)

    truth = _truth_points(frame, lab, scene.keypoints["palm"])
    assert len(truth[3]) > 50  # the gripper is in the crop
    # fragments off: the unfiltered gripper's small pieces would otherwise go to the hand cloud
    kw = dict(crop=CropConfig(voxel_m=0.0, flying_filter=False, fragment_min_voxels=0))
    kept = Extractor(TruthSegmenter(lab), **kw).process(frame, body, np.zeros(7))
    assert len(kept.object_points) == len(truth[2]) + len(truth[3])  # unfiltered: robot counts as object
    res = Extractor(TruthSegmenter(lab), robot_distance=robot_distance, **kw).process(frame, body, np.zeros(7))
    assert res.n_robot >= len(truth[3])
    assert robot_distance(None, res.object_points.astype(np.float64)).min() > 0.02
    assert len(res.object_points) >= 0.8 * len(truth[2])


def test_depth_fallback_never_calls_the_hand_an_object_on_the_synthetic_hand():
    scene = syn.hand_scene()
    frame, body, lab = syn.frame_messages(scene)
    res = Extractor(DepthSegmenter(), CropConfig(voxel_m=0.0)).process(frame, body)
    roi_lab = lab[res.roi.slices]
    hand = roi_lab == syn.HAND
    valid = frame.depth[res.roi.slices] < 1200
    assert (res.mask & hand).sum() / (hand & valid).sum() > 0.97
    assert res.reason is None and len(res.object_points) > 100


def test_reasons_for_frames_that_give_no_clouds():
    scene = syn.hand_scene()
    frame, body, lab = syn.frame_messages(scene)
    ex = Extractor(DepthSegmenter(), CropConfig())
    assert ex.process(frame, None).reason == "no_body"
    lost = body.model_copy(update={"tracked": False})
    assert ex.process(frame, lost).reason == "no_palm"
    unsure = body.model_copy(deep=True)
    unsure.keypoints["palm"].confidence = 0.1
    assert ex.process(frame, unsure).reason == "no_palm"
    dark = frame.model_copy(update={"depth": np.zeros_like(frame.depth)})
    assert ex.process(dark, body).reason == "no_depth"
    bare = syn.frame_messages(syn.hand_scene(with_object=False))
    assert ex.process(bare[0], bare[1]).reason == "no_object_points"
    wrong = frame.model_copy(update={"intrinsics": syn.intrinsics(320, 180)})
    assert ex.process(wrong, body).reason == "bad_frame"


def _body(stamp):
    return m.BodyFrame(header=m.Header(stamp_ns=stamp), tracked=True)


def test_body_matcher_waits_for_late_body_frames_and_matches_by_stamp():
    ms = 1_000_000
    bm = BodyMatcher(max_dt_ns=20 * ms, wait_ns=300 * ms)
    assert bm.match(1000 * ms, 1001 * ms)[0] == "wait"  # nothing yet, still young
    assert bm.match(1000 * ms, 1400 * ms)[0] == "no_body"  # waited too long
    for s in (900, 967, 1033):
        bm.add(_body(s * ms))
    st, b = bm.match(1030 * ms, 1100 * ms)
    assert st == "matched" and b.header.stamp_ns == 1033 * ms
    st, b = bm.match(970 * ms, 1100 * ms)
    assert st == "matched" and b.header.stamp_ns == 967 * ms
    assert bm.match(1500 * ms, 1510 * ms)[0] == "wait"
    assert bm.match(1500 * ms, 1900 * ms)[0] == "no_body"
    bm.add(_body(950 * ms))  # out of order
    assert bm.match(951 * ms, 1100 * ms)[1].header.stamp_ns == 950 * ms


def test_body_matcher_follows_a_timeline_that_restarts():
    ms = 1_000_000
    bm = BodyMatcher(max_dt_ns=20 * ms, wait_ns=300 * ms, history=8)
    for s in range(50_000, 50_400, 33):  # the end of a long episode: stamps near 50 s
        bm.add(_body(s * ms))
    for s in (0, 33, 66, 99):  # a new sim world starts at 0
        bm.add(_body(s * ms))
    st, b = bm.match(66 * ms, 100 * ms)
    assert st == "matched" and b.header.stamp_ns == 66 * ms


def test_color_fallback_finds_skin_and_not_the_blue_object():
    from services.perception.segment import ColorSegmenter

    scene = syn.hand_scene()
    frame, body, lab = syn.frame_messages(scene)
    res = Extractor(ColorSegmenter(), CropConfig(voxel_m=0.0)).process(frame, body)
    roi_lab = lab[res.roi.slices]
    assert not (res.mask & (roi_lab == syn.OBJECT)).any()
    near_palm = res.mask & (roi_lab == syn.HAND)
    assert near_palm.sum() > 0.8 * res.mask.sum() and near_palm.sum() > 1000


def test_make_segmenter_falls_back_to_depth_without_a_checkpoint(tmp_path):
    from services.perception.config import PerceptionConfig
    from services.perception.segment import make_segmenter

    cfg = PerceptionConfig.model_validate({"net": {"checkpoint": str(tmp_path / "none.pt")}})
    assert make_segmenter(cfg).name == "depth"
    cfg = PerceptionConfig.model_validate({"segmenter": "color"})
    assert make_segmenter(cfg).name == "color"


def test_the_pandas_own_gripper_is_removed_with_common_robot_sphere_model():
    from common.geometry import invert
    from common.robot.collision import SphereModel
    from common.robot.kinematics import PandaKinematics
    from common.robot.limits import Q_HOME
    from services.perception.pipeline import sphere_robot_distance

    model = SphereModel()
    q = np.asarray(Q_HOME, dtype=float)
    tcp = PandaKinematics().fk(q, "tcp")[:3, 3]
    # a camera 0.8 m in front of the gripper, looking back at it along -x of base
    eye = tcp + np.array([0.8, 0.0, 0.1])
    z = (tcp - eye) / np.linalg.norm(tcp - eye)
    x = np.cross(z, [0, 0, 1.0])
    x /= np.linalg.norm(x)
    T_base_cam = make_transform(np.stack([x, np.cross(z, x), z], axis=1), eye)
    T_cam_base = invert(T_base_cam)
    palm_cam = transform_points(T_cam_base, (tcp + np.array([0.12, 0.0, 0.0]))[None])[0]
    scene = syn.hand_scene(palm=palm_cam)
    centers, radii = model.spheres(q)
    for c, r in zip(transform_points(T_cam_base, centers), radii):
        scene.spheres.append((c, float(r), syn.ROBOT))
    frame, body, lab = syn.frame_messages(scene, T_base_cam=T_base_cam)
    ex = Extractor(TruthSegmenter(lab), CropConfig(voxel_m=0.0, flying_filter=False),
                   robot_distance=sphere_robot_distance(model.spheres))
    res = ex.process(frame, body, q)
    rows, cols = res.roi.to_image(res.pixels).T
    t = lab[rows, cols]
    assert (t == syn.ROBOT).sum() > 100  # the gripper is in the crop
    assert not (res.kept & (t == syn.ROBOT)).any()  # and none of it is published
    assert res.kept[t == syn.OBJECT].mean() > 0.9


def test_points_below_the_table_top_are_dropped_and_union_widens_the_hand():
    from services.perception.segment import UnionSegmenter

    scene = syn.hand_scene()
    frame, body, lab = syn.frame_messages(scene)
    # camera 0.82 m above the table looking down: base z = 0.82 - camera z (the hand's back is at 0.8-0.85)
    T = make_transform(rot_axis("x", np.pi), np.array([0.0, 0.0, 0.82]))
    frame = frame.model_copy(update={"camera_pose": syn.matrix_to_pose(T)})
    kept = Extractor(TruthSegmenter(lab), CropConfig(voxel_m=0.0, min_z_base_m=None)).process(frame, body)
    cut = Extractor(TruthSegmenter(lab), CropConfig(voxel_m=0.0, min_z_base_m=0.02)).process(frame, body)
    assert kept.object_points[:, 2].min() < 0.02 or kept.hand_points[:, 2].min() < 0.02
    assert min(cut.object_points[:, 2].min(), cut.hand_points[:, 2].min()) >= 0.02
    assert len(cut.object_points) + len(cut.hand_points) < len(kept.object_points) + len(kept.hand_points)

    class Nothing(Segmenter):
        name = "nothing"

        def mask(self, inp):
            return np.zeros(inp.depth_m.shape, bool)

    union = UnionSegmenter(Nothing(), DepthSegmenter())
    assert union.name == "nothing+depth"
    frame, body, lab = syn.frame_messages(scene)
    res = Extractor(union, CropConfig(voxel_m=0.0)).process(frame, body)
    rows, cols = res.roi.to_image(res.pixels).T
    assert res.is_hand[lab[rows, cols] == syn.HAND].mean() > 0.95


def test_the_forearm_cone_starts_flat_at_the_wrist_and_widens_back_along_the_arm():
    from services.perception.segment import in_forearm

    # palm 6 cm in front of the wrist along +x: the forearm runs back along -x
    kp = {"palm": np.array([0.06, 0.0, 0.5]), "wrist": np.array([0.0, 0.0, 0.5])}
    pts = np.array([
        [-0.01, 0.045, 0.5],  # just behind the wrist, 4.5 cm off the axis: inside (5 cm there)
        [0.01, 0.02, 0.5],    # 1 cm in front of the wrist: the held object's side, never forearm
        [-0.20, 0.08, 0.5],   # 20 cm back, 8 cm off: the cone has widened to 8.2 cm
        [-0.02, 0.08, 0.5],   # 2 cm back, 8 cm off: too far out so near the wrist
        [-0.30, 0.0, 0.5],    # past the cone's length
    ])
    got = in_forearm(pts, kp, 0.25, 0.05, 0.09)
    assert got.tolist() == [True, False, True, False, False]
    assert not in_forearm(pts, {"palm": kp["palm"]}, 0.25, 0.05, 0.09).any()


def test_with_a_tracked_elbow_the_forearm_cone_follows_the_elbow_and_stays_narrow():
    from services.perception.segment import in_forearm

    # the wrist-palm line says -x; the elbow says the forearm bends down 30 degrees behind the wrist
    kp = {"palm": np.array([0.06, 0.0, 0.5]), "wrist": np.array([0.0, 0.0, 0.5]),
          "elbow": np.array([-0.26 * np.cos(np.radians(30)), 0.0, 0.5 - 0.26 * np.sin(np.radians(30))])}
    down = (kp["elbow"] - kp["wrist"]) / 0.26
    pts = np.array([
        kp["wrist"] + 0.2 * down + [0.0, 0.05, 0.0],  # on the elbow's line, 5 cm off: inside
        [-0.20, 0.0, 0.5],                             # on the wrist-palm line's extension: 10 cm off the arm
        kp["wrist"] + 0.2 * down + [0.0, 0.09, 0.0],  # 9 cm off the elbow's line: the cone is 6.6 cm there
    ])
    assert in_forearm(pts, kp, 0.25, 0.05, 0.12, elbow_radius_m=0.07).tolist() == [True, False, False]
    # without elbow_radius_m, or with an elbow too near the wrist, the wrist-palm cone as before
    assert in_forearm(pts, kp, 0.25, 0.05, 0.12).tolist()[:2] == [False, True]
    near = dict(kp, elbow=kp["wrist"] + 0.05 * down)
    assert in_forearm(pts, near, 0.25, 0.05, 0.12, elbow_radius_m=0.07).tolist()[:2] == [False, True]


def test_the_gate_keeps_a_net_calling_everything_hand_from_taking_the_far_object():
    from services.perception.segment import UnionSegmenter

    class Everything(Segmenter):
        name = "everything"

        def mask(self, inp):
            return np.ones(inp.depth_m.shape, bool)

    scene = syn.hand_scene()
    frame, body, lab = syn.frame_messages(scene)
    tight = DepthSegmenter(0.015, 0.035)
    ungated = Extractor(UnionSegmenter(Everything(), tight), CropConfig(voxel_m=0.0)).process(frame, body)
    gated = Extractor(UnionSegmenter(Everything(), tight, gate=DepthSegmenter(0.07, 0.07)),
                      CropConfig(voxel_m=0.0)).process(frame, body)
    rows, cols = gated.roi.to_image(gated.pixels).T
    t = lab[rows, cols]
    assert ungated.reason == "no_object_points"
    # every hand point stays hand (the gate only takes pixels away from the net) ...
    assert gated.is_hand[t == syn.HAND].mean() > 0.97
    # ... and the object beyond the gate's 7 cm is object again
    assert gated.reason is None and len(gated.object_points) > 100


def test_the_tip_filter_averages_a_still_grip_and_starts_over_when_the_grip_moves():
    from services.perception.pipeline import TipFilter

    rng = np.random.default_rng(0)
    palm, thumb = np.array([0.1, 0.0, 0.8]), np.array([0.16, 0.03, 0.78])
    f = TipFilter(0.3, reset_m=0.06)
    raw_err, filt_err = [], []
    for k in range(60):
        shared = rng.normal(0, 0.004, 3)  # the whole skeleton shifted (cancels in the offset)
        kp = {"palm": palm + shared + rng.normal(0, 0.008, 3), "thumb": thumb + shared + rng.normal(0, 0.015, 3)}
        out = f.update(kp, k * 66_000_000)
        if k >= 10:
            raw_err.append(np.linalg.norm(kp["thumb"] - thumb))
            filt_err.append(np.linalg.norm(out["thumb"] - thumb))
    assert np.mean(filt_err) < 0.6 * np.mean(raw_err)
    # the thumb moves 8 cm (a new grip): one such frame is an outlier, the third in a row restarts
    moved = {"palm": palm, "thumb": thumb + np.array([0.0, 0.08, 0.0])}
    assert np.linalg.norm(f.update(moved, 60 * 66_000_000)["thumb"] - thumb) < 0.02
    f.update(moved, 61 * 66_000_000)
    assert np.allclose(f.update(moved, 62 * 66_000_000)["thumb"], moved["thumb"])
    # a tracking gap starts over too
    later = {"palm": palm, "thumb": thumb}
    assert np.allclose(f.update(later, 80 * 66_000_000)["thumb"], thumb)
    assert f.update(later | {"hand_tip": thumb}, 81 * 66_000_000).keys() == {"thumb", "hand_tip"}


def test_the_occlusion_memory_is_wired_to_its_switches():
    """With the switch on, object points seen in one frame and hidden by the robot in the next
    stay in the cloud (services/perception/memory.py); off (the object's default) they do not."""
    from services.perception.config import SelfFilterConfig

    bare, robot_scene = syn.hand_scene(), syn.hand_scene(with_robot=True)
    f1, b1, lab1 = syn.frame_messages(bare, T_base_cam=T_BASE_CAM)
    f2, b2, lab2 = syn.frame_messages(robot_scene, T_base_cam=T_BASE_CAM)
    f2 = f2.model_copy(update={"header": m.Header(stamp_ns=f1.header.stamp_ns + 66_000_000)})
    robot = np.array([transform_points(T_BASE_CAM, c[None])[0] for c, r, k in robot_scene.spheres if k == syn.ROBOT])
    radii = np.array([r for c, r, k in robot_scene.spheres if k == syn.ROBOT])

    def robot_distance(q, pts):
        return (np.linalg.norm(pts[:, None] - robot[None], axis=-1) - radii).min(axis=1)

    counts = {}
    for on in (False, True):
        seg = TruthSegmenter(lab1)
        ex = Extractor(seg, CropConfig(voxel_m=0.0, flying_filter=False, fingertip_radius_m=0.0),
                       SelfFilterConfig(remember_hidden_hand=False, remember_hidden_object=on), robot_distance)
        ex.process(f1, b1, np.zeros(7))
        seg.labels = lab2
        counts[on] = ex.process(f2, b2, np.zeros(7)).n_hidden
    assert counts[False] == 0 and counts[True] > 0


def test_a_small_island_of_hand_called_object_goes_to_the_hand_cloud():
    """The segmenter misses a patch of the forearm: with the fragment rule it is hand again, and
    the object, one large piece, keeps every point."""
    scene = syn.hand_scene()
    frame, body, lab = syn.frame_messages(scene, T_base_cam=T_BASE_CAM)
    truth = _truth_points(frame, lab, scene.keypoints["palm"])
    from services.perception.cloud import CameraModel, backproject, depth_to_meters

    pts = backproject(depth_to_meters(frame.depth), CameraModel.from_msg(frame.intrinsics))
    obj_cam = pts[lab == syn.OBJECT]
    hand_px = np.argwhere(lab == syn.HAND)
    d_obj = np.array([np.linalg.norm(obj_cam - pts[r, c], axis=1).min() for r, c in hand_px[::50]])
    d_palm = np.linalg.norm(pts[hand_px[::50, 0], hand_px[::50, 1]] - scene.keypoints["palm"], axis=1)
    r0, c0 = hand_px[::50][np.flatnonzero((d_obj > 0.05) & (d_palm < 0.15))[0]]
    missed = lab.copy()
    patch = np.zeros(lab.shape, bool)
    patch[r0 - 2:r0 + 3, c0 - 2:c0 + 3] = True
    patch &= lab == syn.HAND
    missed[patch] = syn.OBJECT
    kw = dict(voxel_m=0.0, flying_filter=False, fingertip_radius_m=0.0)
    off = Extractor(TruthSegmenter(missed), CropConfig(fragment_min_voxels=0, **kw)).process(frame, body)
    on = Extractor(TruthSegmenter(missed), CropConfig(fragment_min_voxels=20, **kw)).process(frame, body)
    n = int(patch.sum())
    assert len(off.object_points) == len(truth[2]) + n
    assert len(on.object_points) == len(truth[2]) and len(on.hand_points) == len(truth[1])
