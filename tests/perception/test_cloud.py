"""Crop, projection, labelling and cloud clean-up on synthetic frames with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from common import codec
from common import messages as m
from common.errors import DecodeError
from common.geometry import make_transform, rot_axis
from services.perception import synthetic as syn
from services.perception.cloud import (
    CameraModel,
    backproject,
    crop_sphere,
    HoleFill,
    depth_to_meters,
    fill_holes,
    filled_labels,
    flying_pixels,
    label_points,
    project,
    small_fragments,
    sphere_roi,
    transform_points,
    voxel_downsample,
)

CAM = CameraModel.from_msg(syn.intrinsics(640, 360))


def test_sphere_roi_contains_every_projected_point_of_the_sphere():
    rng = np.random.default_rng(0)
    for center in ([0.0, 0.0, 0.8], [0.3, -0.1, 0.5], [-0.4, 0.2, 0.3], [0.0, 0.0, 0.25]):
        c = np.array(center)
        roi = sphere_roi(c, 0.2, CAM)
        assert roi is not None
        dirs = rng.normal(size=(5000, 3))
        pts = c + 0.2 * dirs / np.linalg.norm(dirs, axis=1, keepdims=True) * rng.uniform(0, 1, (5000, 1)) ** (1 / 3)
        pts = pts[pts[:, 2] > 0.05]
        uv = project(pts, CAM)
        on = (uv[:, 0] >= 0) & (uv[:, 0] < CAM.width) & (uv[:, 1] >= 0) & (uv[:, 1] < CAM.height)
        u, v = np.floor(uv[on]).T
        assert (u >= roi.x0).all() and (u < roi.x1).all() and (v >= roi.y0).all() and (v < roi.y1).all()


def test_sphere_roi_is_small_for_a_far_palm_and_none_behind_the_camera():
    roi = sphere_roi(np.array([0.0, 0.0, 1.0]), 0.2, CAM)
    # 0.4 m wide sphere at 0.8-1.2 m: about 2 * 0.2 / 0.8 * fx pixels
    assert roi.width < 2 * 0.2 / 0.8 * CAM.fx + 4
    assert sphere_roi(np.array([0.0, 0.0, -0.5]), 0.2, CAM) is None
    assert sphere_roi(np.array([50.0, 0.0, 1.0]), 0.2, CAM) is None


def test_backproject_then_project_returns_the_pixels():
    depth = np.full((360, 640), 1.25, dtype=np.float32)
    pts = backproject(depth, CAM).reshape(-1, 3)
    uv = project(pts, CAM)
    vv, uu = np.mgrid[0:360, 0:640]
    assert np.allclose(uv[:, 0], uu.ravel(), atol=1e-3)
    assert np.allclose(uv[:, 1], vv.ravel(), atol=1e-3)
    assert np.allclose(pts[:, 2], 1.25)


def test_crop_keeps_exactly_the_points_within_the_radius():
    scene = syn.hand_scene()
    frame, body, lab = syn.frame_messages(scene)
    palm = scene.keypoints["palm"]
    crop = crop_sphere(frame.depth, CAM, palm, 0.2)
    full = backproject(depth_to_meters(frame.depth), CAM)
    inside = np.linalg.norm(full - palm.astype(np.float32), axis=-1) <= 0.2
    assert len(crop.points) == int(inside.sum())
    rows, cols = crop.pixels.T
    assert inside[rows + crop.roi.y0, cols + crop.roi.x0].all()
    # the far wall is never inside, and every hand and object pixel near the palm is
    assert (lab[rows + crop.roi.y0, cols + crop.roi.x0] != 0).all()
    assert np.allclose(crop.points, full[rows + crop.roi.y0, cols + crop.roi.x0], atol=1e-5)


def test_crop_reads_only_the_roi_so_its_size_does_not_follow_the_resolution():
    scene = syn.hand_scene()
    small, _, _ = syn.frame_messages(scene, 640, 360)
    big, _, _ = syn.frame_messages(scene, 1280, 720)
    c_small = crop_sphere(small.depth, CameraModel.from_msg(small.intrinsics), scene.keypoints["palm"], 0.2, max_side=400)
    c_big = crop_sphere(big.depth, CameraModel.from_msg(big.intrinsics), scene.keypoints["palm"], 0.2, max_side=400)
    assert c_small.roi.step == 1 and c_big.roi.step == 2
    assert max(c_big.roi.width, c_big.roi.height) <= 400
    assert 0.8 < len(c_big.points) / len(c_small.points) < 1.25
    # strided cells still map back to the right image pixels
    rows, cols = c_big.roi.to_image(c_big.pixels).T
    cam = CameraModel.from_msg(big.intrinsics)
    full = backproject(depth_to_meters(big.depth), cam)
    assert np.allclose(c_big.points, full[rows, cols], atol=1e-5)


def test_flying_pixels_between_surfaces_are_removed_and_edges_kept():
    d = np.full((20, 20), 2.0, dtype=np.float32)
    d[:, :10] = 1.0  # a foreground surface on the left
    d[5, 10] = 1.5  # a flying pixel in the gap
    d[12, 15] = 1.0  # an isolated speck on the background
    fly = flying_pixels(d, 0.02, 0.02)
    assert fly[5, 10] and fly[12, 15]
    assert not fly[:, 9].any()  # the foreground's own edge column stays
    assert not fly[:, :9].any() and fly.sum() == 2


def test_fill_holes_fills_a_sparsely_seen_surface_and_nothing_between_surfaces():
    rng = np.random.default_rng(0)
    d = np.zeros((60, 80), np.float32)
    d[:, :40] = 0.70 + rng.normal(0, 0.001, (60, 40))          # the hand: every reading
    dark = 0.75 + rng.normal(0, 0.001, (60, 40))               # a dark object 5 cm behind it
    seen = rng.random((60, 40)) < 0.15                          # 15 % of its readings survive
    d[:, 40:] = np.where(seen, dark, 0.0)
    out = fill_holes(d, d == 0, window=7, min_valid=4, max_std_m=0.004)
    obj = out[:, 44:]
    assert (out[5:-5, 44:-5] > 0).mean() > 0.9                  # the dark surface is dense again
    assert np.abs(obj[obj > 0] - 0.75).max() < 0.004            # at its own depth
    assert (out[:, :40] == d[:, :40]).all()                     # readings are never changed
    # at the edge the window spans both surfaces (5 cm apart): nothing invented between them
    edge = out[:, 40:42]
    assert not ((edge > 0.705) & (edge < 0.745)).any()
    # "missing" is the camera's: a reading out of the crop's range is not filled
    assert (fill_holes(d, np.zeros_like(d, bool), 7, 4, 0.004) == d).all()
    # outside a silhouette the background past the camera's range reads as missing too: with the
    # surface on one side only, nothing is filled there (it ringed the hand with points whose
    # colour shows the background, and they went to the object cloud)
    bare = d.copy()
    bare[:, 40:] = 0.0
    ring = fill_holes(bare, bare == 0, window=7, min_valid=4, max_std_m=0.004)
    assert (ring[:, 40:] == 0).all()
    # a missing reading inside the surface is still filled
    holed = bare.copy()
    holed[30, 20] = 0.0
    assert fill_holes(holed, holed == 0, 7, 4, 0.004)[30, 20] == pytest.approx(0.70, abs=0.004)


def test_filled_readings_take_the_label_of_the_readings_they_were_filled_from():
    # a 10x10 ROI: hand readings (label hand) on the left, a filled cell among them whose
    # colour the segmenter called "not hand", and an object's filled cell among object readings
    rows, cols = np.mgrid[0:10, 0:10]
    pixels = np.stack([rows.ravel(), cols.ravel()], axis=1)
    is_hand = pixels[:, 1] < 5
    filled = np.zeros((10, 10), bool)
    filled[4, 3] = filled[4, 8] = True
    seg = is_hand.copy()
    seg[4 * 10 + 3] = False                      # the segmenter's view of the filled hand cell
    out = filled_labels(pixels, seg, filled, window=5)
    assert out[4 * 10 + 3] and not out[4 * 10 + 8]
    assert (out[~filled.ravel()] == seg[~filled.ravel()]).all()   # real readings keep their label


def test_crop_with_hole_fill_keeps_a_dark_object_that_flying_pixels_would_erase():
    scene = syn.hand_scene()
    frame, body, lab = syn.frame_messages(scene)
    palm = scene.keypoints["palm"]
    dark = frame.depth.copy()
    rng = np.random.default_rng(1)
    dark[(lab == syn.OBJECT) & (rng.random(dark.shape) < 0.85)] = 0  # 15 % of the object's readings
    args = dict(flying_jump_m=0.02, flying_rel=0.02)
    full, raw = crop_sphere(frame.depth, CAM, palm, 0.2, **args), crop_sphere(dark, CAM, palm, 0.2, **args)
    filled = crop_sphere(dark, CAM, palm, 0.2, hole_fill=HoleFill(), **args)

    def n_object(c):
        rows, cols = c.pixels.T
        return int((lab[rows + c.roi.y0, cols + c.roi.x0] == syn.OBJECT).sum())

    assert n_object(raw) < 0.1 * n_object(full)        # isolated readings count as flying pixels
    # most of it comes back; cells at its silhouette, with the surface on one side only, stay empty
    assert n_object(filled) > 0.6 * n_object(full) and filled.filled > 0
    rows, cols = filled.pixels.T
    assert not (lab[rows + filled.roi.y0, cols + filled.roi.x0] == 0).any()  # 0: background
    # filled points sit on the object's own surface (within 1 cm of the full frame's depth)
    rows, cols = filled.pixels.T
    on_obj = lab[rows + filled.roi.y0, cols + filled.roi.x0] == syn.OBJECT
    truth = backproject(depth_to_meters(frame.depth), CAM)[rows + filled.roi.y0, cols + filled.roi.x0]
    assert np.abs(filled.points[on_obj, 2] - truth[on_obj, 2]).max() < 0.01


def test_voxel_downsample_means_per_voxel():
    pts = np.array([[0.001, 0.001, 0.001], [0.003, 0.003, 0.003], [0.011, 0.0, 0.0]], dtype=np.float32)
    out = voxel_downsample(pts, 0.01)
    assert len(out) == 2
    assert np.allclose(sorted(out[:, 0]), [0.002, 0.011], atol=1e-6)
    assert voxel_downsample(pts, 0.0) is pts


def test_label_points_and_transform():
    mask = np.zeros((4, 5), dtype=bool)
    mask[1, 2] = True
    pix = np.array([[1, 2], [0, 0], [3, 4]])
    assert label_points(mask, pix).tolist() == [True, False, False]
    T = make_transform(rot_axis("z", np.pi / 2), np.array([1.0, 0.0, 0.0]))
    out = transform_points(T, np.array([[1.0, 0.0, 0.0]], dtype=np.float32))
    assert np.allclose(out, [[1.0, 1.0, 0.0]], atol=1e-6)


def test_codec_rejects_zero_intrinsics_and_nan_pose():
    frame, _, _ = syn.frame_messages(syn.hand_scene(), 64, 36)
    raw = codec.encode(frame)
    bad = frame.model_copy(deep=True)
    object.__setattr__(bad.intrinsics, "fx", 0.0)
    with pytest.raises(DecodeError):
        codec.decode(codec.encode(bad), m.RgbdFrame)
    bad = frame.model_copy(deep=True)
    object.__setattr__(bad.camera_pose, "position", (float("nan"), 0.0, 0.0))
    with pytest.raises(DecodeError):
        codec.decode(codec.encode(bad), m.RgbdFrame)
    assert codec.decode(raw, m.RgbdFrame).depth.shape == (36, 64)


def test_palm_frame_x_follows_the_forearm_line_whatever_the_fingers_do():
    from services.perception.cloud import palm_frame

    wrist, palm = np.array([0.0, 0.0, 1.0]), np.array([0.06, 0.0, 1.0])
    kp = {"wrist": wrist, "palm": palm, "thumb": np.array([0.05, 0.04, 1.0]),
          "hand_tip": np.array([0.07, 0.05, 0.95])}  # fingers curled round an object
    T = palm_frame(kp, palm)
    assert np.allclose(T[:3, 0], [1.0, 0.0, 0.0])  # wrist -> palm, not wrist -> tip
    assert np.allclose(T[:3, 3], palm)
    assert np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-9) and np.linalg.det(T[:3, :3]) > 0
    assert np.allclose(palm_frame({"palm": palm}, palm)[:3, :3], np.eye(3))  # no wrist: identity


def test_small_fragments_are_the_small_pieces_besides_the_largest():
    g = np.arange(0.0, 0.10, 0.003)
    plate = np.stack(np.meshgrid(g, g, [0.0]), -1).reshape(-1, 3)          # 10 x 10 cm: ~280 voxels of 6 mm
    island = plate[(plate[:, 0] < 0.012) & (plate[:, 1] < 0.012)] + [0.16, 0.0, 0.0]  # 1.2 cm square, 6 cm off
    twin = plate + [0.0, 0.16, 0.0]                                        # as large as the plate
    pts = np.concatenate([plate, island, twin])
    small = small_fragments(pts, 0.006, 20)
    n0, n1 = len(plate), len(island)
    assert not small[:n0].any() and small[n0:n0 + n1].all() and not small[n0 + n1:].any()
    # a piece as small as the largest one's share spares it: an object seen in several pieces
    pieces = np.concatenate([island, island + [0.05, 0, 0], island + [0.10, 0, 0]])
    assert not small_fragments(pieces, 0.006, 20, max_share=0.5).any()
    assert small_fragments(pieces, 0.006, 20, max_share=1.0).sum() == 2 * n1
    assert not small_fragments(pts, 0.006, 0).any() and len(small_fragments(np.zeros((0, 3)), 0.006, 20)) == 0
    # only small pieces (the largest under min_largest): the object seen in bits keeps them all
    assert not small_fragments(pieces, 0.006, 20, max_share=1.0, min_largest=10).any()
    assert small_fragments(pts, 0.006, 20, min_largest=10)[n0:n0 + n1].all()
