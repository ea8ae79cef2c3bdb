"""Analytic sampler/evaluator: frame conventions, agreement with common/robot/gripper.py, the
hand filter, and the approach preference."""

from __future__ import annotations

import numpy as np
import pytest

from common.robot import gripper as gr
from services.grasping import analytic, backs, boxes, pinch
from tests.grasping.clouds import blob, box_cloud, cylinder_cloud

VIEW = np.array([1.0, 0.0, -0.3])  # camera beside the robot, looking at the handover zone
OBJ = np.array([0.6, 0.0, 0.4])
EYE = OBJ - 0.9 * VIEW / np.linalg.norm(VIEW)  # where the camera of these clouds stands
P = analytic.AnalyticParams(viewpoint=tuple(EYE))


@pytest.fixture
def rng():
    return np.random.default_rng(0)


@pytest.fixture
def bottle(rng):
    obj = cylinder_cloud(OBJ, 0.03, 0.16, 900, VIEW, rng)
    hand = blob(OBJ + [0.05, 0.0, -0.09], [0.012, 0.02, 0.015], 300, rng)
    palm = np.eye(4)
    palm[:3, 3] = OBJ + [0.06, 0.0, -0.09]
    return obj, hand, palm


def test_back_completion_mirrors_the_visible_half(rng):
    obj = cylinder_cloud(OBJ, 0.03, 0.16, 900, VIEW, rng)
    frame = analytic.prepare_frame(obj, np.zeros((0, 3)), None, P, rng)
    # the visible half of the cylinder plus its mirror: points all around the axis
    radial = frame.points[:, :2] - OBJ[:2]
    ang = np.arctan2(radial[:, 1], radial[:, 0])
    assert np.histogram(ang, bins=8, range=(-np.pi, np.pi))[0].min() > 10
    assert np.median(np.abs(np.linalg.norm(radial, axis=1) - 0.03)) < 0.005
    assert len(frame.raw) == len(obj) and len(frame.points) > len(frame.raw) * 0.6 * 1.5


def test_normals_by_pca_are_unit_and_outward(rng):
    pts = rng.normal(size=(500, 3))
    pts /= np.linalg.norm(pts, axis=1, keepdims=True)
    n = analytic.estimate_normals(pts, k=12)
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0)
    assert np.median(np.einsum("ij,ij->i", n, pts)) > 0.98


def test_grasp_frames_follow_the_convention(bottle, rng):
    obj, hand, palm = bottle
    frame = analytic.prepare_frame(obj, hand, palm, P, rng)
    poses, scores, widths = analytic.sample(frame, 100, rng, P)
    assert len(poses) >= 20
    R = poses[:, :3, :3]
    assert np.allclose(np.einsum("nji,njk->nik", R, R), np.eye(3), atol=1e-9)
    assert np.allclose(np.linalg.det(R), 1.0)
    assert np.all(np.diff(scores) <= 0) and np.all(scores > 0)
    # object points sit between the fingers (gripper.py's closing region), the closing width
    # along y fits the opening, and the tcp is inside the bottle's neighbourhood
    inside = gr.points_in_closing_region(poses, frame.points)
    assert np.all(inside.sum(axis=1) >= P.min_points_in_region)
    for k in range(len(poses)):
        y = (frame.points[inside[k]] - poses[k, :3, 3]) @ poses[k, :3, 1]
        assert y.max() - y.min() <= gr.MAX_WIDTH
    assert np.all(widths <= gr.MAX_WIDTH)
    tcp = gr.grasp_to_tcp(poses)[:, :3, 3]
    assert np.all(np.linalg.norm(tcp[:, :2] - OBJ[:2], axis=1) < 0.03 + 0.05)  # radius + reach
    # the open gripper meets no seen object point and at most a few stray guessed ones (the
    # margin about it tolerates sensor noise)
    for k in range(len(poses)):
        local = (frame.points - poses[k, :3, 3]) @ poses[k, :3, :3]
        in_any = np.zeros(len(local), bool)
        for box in gr.gripper_boxes():
            in_any |= np.all(np.abs(local - box.center) <= box.half_extents, axis=1)
        in_any &= ~inside[k]
        assert (in_any & frame.observed).sum() <= P.object_core_tolerance == 0
        assert in_any.sum() <= P.object_collision_tolerance
    # the closing axis of a side grasp of an upright bottle is horizontal
    assert np.median(np.abs(poses[:, 2, 1])) < 0.5


def test_closing_mask_agrees_with_gripper_module(bottle, rng):
    obj, hand, palm = bottle
    frame = analytic.prepare_frame(obj, hand, palm, P, rng)
    poses = analytic.candidate_poses(frame, rng, P)[:50]
    local = pinch.hand_frame_points(poses, frame.points)
    assert np.array_equal(analytic.closing_mask(local), gr.points_in_closing_region(poses, frame.points))
    ours = analytic.swept_gripper_mask(local, gr.MAX_WIDTH, 0.01, 0.0).any(axis=1)
    assert np.array_equal(ours, gr.gripper_collision(poses, frame.points, margin=0.01))


def test_hand_filter_rejects_a_grasp_through_the_hand_and_keeps_one_clear(rng):
    hand = blob([0.6, 0.0, 0.4], 0.01, 200, rng)
    obj = box_cloud([0.6, 0.0, 0.5], [0.02, 0.02, 0.02], 200, VIEW, rng)
    frame = analytic.prepare_frame(obj, hand, None, P, rng)
    down = np.eye(4)
    down[:3, :3] = np.diag([-1.0, 1.0, -1.0])  # approach -z (from above), fingers along y
    through = down.copy()
    through[:3, 3] = [0.6, 0.0, 0.4 + 0.0854]  # the hand blob sits between the fingers
    clear = down.copy()
    clear[:3, 3] = [0.6, 0.0, 0.5 + 0.0854]    # on the object, 10 cm above the hand
    clear_but_margin = down.copy()
    # fingertips 2.5 cm above the blob's top: clear, but inside a 5 cm margin
    clear_but_margin[:3, 3] = [0.6, 0.0, 0.4 + 0.03 + 0.025 + gr.FINGER_BASE_Z + gr.FINGER_LENGTH]
    poses = np.stack([through, clear, clear_but_margin])
    assert analytic.hand_collision(frame, poses, P).tolist() == [True, False, False]
    wide = analytic.AnalyticParams(hand_margin=0.05, viewpoint=tuple(EYE))
    assert analytic.hand_collision(frame, poses, wide).tolist() == [True, False, True]
    # the approach corridor: a grasp whose straight approach passes through the hand
    behind = np.eye(4)
    behind[:3, 3] = [0.6, 0.0, 0.45]  # approaching +z from below: the hand is on the way in
    assert analytic.hand_collision(frame, behind[None], P)[0]
    assert not analytic.hand_collision(frame, behind[None], analytic.AnalyticParams(approach_corridor=0.0, viewpoint=tuple(EYE)))[0]


def test_hand_filter_rejects_a_grasp_that_would_close_on_a_finger_beside_the_object(rng):
    # a finger lies against the object inside the pads' sweep, 1.4 cm from either pad: the open
    # gripper clears it by more than hand_margin, but closing would pinch it
    obj = box_cloud(OBJ, [0.015, 0.015, 0.02], 300, VIEW, rng)
    finger = blob(OBJ + [0.0, 0.022, 0.0], 0.0015, 40, rng)
    frame = analytic.prepare_frame(obj, finger, None, P, rng)
    down = np.eye(4)
    down[:3, :3] = np.diag([-1.0, 1.0, -1.0])  # approach -z (from above), fingers along y
    down[:3, 3] = OBJ + [0.0, 0.0, 0.0854]      # the object between the pads
    beside = down.copy()
    beside[:3, 3] += [0.035, 0.0, 0.0]          # the pads 3.5 cm along x: the finger is clear
    assert not gr.gripper_collision(down, finger, margin=P.hand_margin)
    assert analytic.hand_collision(frame, np.stack([down, beside]), P).tolist() == [True, False]
    assert gr.pinches(down, finger, margin=P.hand_margin) and not gr.pinches(beside, finger, margin=P.hand_margin)
    # two stray points are tolerated (flying pixels at the hand's silhouette)
    assert not gr.pinches(down, finger[:gr.PINCH_STRAY_POINTS])


def test_score_prefers_centred_grasps(rng):
    obj = box_cloud(OBJ, [0.02, 0.02, 0.06], 400, VIEW, rng)
    frame = analytic.prepare_frame(obj, np.zeros((0, 3)), None, P, rng)
    g = np.eye(4)
    g[:3, :3] = np.array([[0, 0, 1], [1, 0, 0], [0, 1, 0]]).T  # x=ey? built below explicitly
    z = np.array([1.0, 0.0, 0.0])
    y = np.array([0.0, 1.0, 0.0])
    g[:3, :3] = np.stack([np.cross(y, z), y, z], axis=1)
    g[:3, 3] = OBJ - 0.0854 * z
    off = g.copy()
    off[:3, 3] += 0.012 * g[:3, 1]  # off-centre between the fingers
    s, w = analytic.score(frame, np.stack([g, off]), P)
    assert s[0] > 0 and s[0] > s[1]
    assert w[0] == pytest.approx(0.04, abs=0.004)


def test_sampler_prefers_approaching_from_the_robot_side(bottle, rng):
    obj, hand, palm = bottle
    frame = analytic.prepare_frame(obj, hand, palm, P, rng)
    poses, scores, _ = analytic.sample(frame, 50, rng, P)
    to_obj = (OBJ - np.asarray(P.robot_origin))
    to_obj /= np.linalg.norm(to_obj)
    approach = poses[:10, :3, 2]
    assert np.mean(approach @ to_obj) > 0.3
    # and never from behind the hand: the gripper sits on the object's side away from the palm
    gripper_pos = poses[:10, :3, 3]
    assert np.all(np.linalg.norm(gripper_pos - palm[:3, 3], axis=1) > 0.05)


def _sheet(rng, n=900, half=(0.12, 0.09)):
    """A thin tilted sheet (a letter or a plate seen from the camera side), 1 mm noise."""
    u = rng.uniform(-1, 1, (n, 2)) * np.asarray(half)
    R = np.array([[1, 0, 0], [0, np.cos(0.4), -np.sin(0.4)], [0, np.sin(0.4), np.cos(0.4)]])
    local = np.c_[u, rng.normal(0, 0.001, n)]
    return (local @ R.T + [0.6, 0.0, 0.4]).astype(np.float32), R[:, 2]


def test_a_sheet_is_not_given_a_mirrored_back_and_is_pinched_at_its_edge(rng):
    pts, normal = _sheet(rng)
    params = analytic.AnalyticParams()
    assert backs.is_sheet(pts.astype(float), params)
    assert not backs.is_sheet(box_cloud([0.6, 0, 0.4], [0.04, 0.06, 0.08], 300, [0.3, 0.85, -0.1], rng), params)
    frame = analytic.prepare_frame(pts, np.zeros((0, 3)), None, params, rng)
    assert frame.observed.all()  # no invented back slab
    # the antipodal and tangent candidates cannot hold a 24 x 18 cm sheet; the edge pinches can
    edges = analytic.edge_pinches(frame, rng, params)
    assert len(edges) > 0
    # closing axis along the sheet's normal, approach in its plane
    assert np.all(np.abs(edges[:, :3, 1] @ normal) > 0.95)
    assert np.all(np.abs(edges[:, :3, 2] @ normal) < 0.3)
    s, w = analytic.score(frame, edges, params)
    assert (s > 0).sum() >= len(edges) // 3
    assert np.all(w[s > 0] < 0.02)  # closes on the sheet's thickness
    # and the sampler returns grasps for it
    p, s, _ = analytic.sample(frame, 50, rng, params)
    assert len(p) > 0 and np.all(s > 0)


def _draped(rng, n=3000, amplitude=0.015, wavelength=0.2):
    """A cloth hanging in folds (a T-shirt held by its end): 30 x 20 cm, folds `amplitude` deep
    across x, 0.5 mm noise; facing -y (the camera's side)."""
    u = rng.uniform(-1, 1, (n, 2)) * [0.15, 0.10]
    fold = amplitude * np.sin(2 * np.pi * u[:, 0] / wavelength) + rng.normal(0, 0.0005, n)
    return np.c_[u[:, 0], fold, u[:, 1]] + [0.6, 0.0, 0.4]


def test_a_cloth_in_folds_is_a_draped_sheet_and_a_bottle_is_not(rng):
    params = analytic.AnalyticParams()
    cloth = _draped(rng)
    assert not backs.is_sheet(cloth, params)  # 1 cm thick as a whole: the flat test says no
    assert backs.is_draped_sheet(cloth, params)
    frame = analytic.prepare_frame(cloth, np.zeros((0, 3)), None, params, rng)
    assert frame.sheet and frame.observed.all()  # no mirrored back 2 cm behind the folds
    edges = analytic.edge_pinches(frame, rng, params)
    assert len(edges) > 0
    s, w = analytic.score(frame, edges, params)
    assert (s > 0).any() and np.median(w[s > 0]) < 0.02  # pinches across the cloth, not the folds
    # the test is off at 0
    assert not backs.is_draped_sheet(cloth, analytic.AnalyticParams(draped_min_extent=0.0))
    # folds too deep for a sheet: a 3 cm wave is a solid's surface as far as one view tells
    assert not backs.is_draped_sheet(_draped(rng, amplitude=0.03), params)
    # the seen half of a bottle (3.5 cm radius, 20 cm long): narrow and curved
    a = rng.uniform(-np.pi / 2, np.pi / 2, 3000)
    bottle = np.c_[0.035 * np.sin(a), -0.035 * np.cos(a), rng.uniform(-0.1, 0.1, 3000)] + [0.6, 0.0, 0.4]
    assert not backs.is_draped_sheet(bottle, params)
    # corrugations finer than the neighbourhoods fail the local test (the flat test alone decides)
    rough = _draped(rng, amplitude=0.004, wavelength=0.01)
    assert not backs.is_draped_sheet(rough, params)


def test_a_flat_face_with_the_palm_far_behind_it_is_a_solid_not_a_sheet(rng):
    # a 17 x 12 cm face (the plastic container's lid turned to the camera): as a sheet it is
    # pinched at its edge with the far pad inside the container; the giver's palm 7 cm behind
    # the face says the object goes back that far
    pts, normal = _sheet(rng, half=(0.085, 0.06))
    params = analytic.AnalyticParams()
    assert backs.is_sheet(pts.astype(float), params)

    def palm(behind: float) -> np.ndarray:
        T = np.eye(4)
        T[:3, 3] = pts.mean(axis=0) - behind * normal
        return T

    thin = analytic.prepare_frame(pts, np.zeros((0, 3)), palm(0.025), params, rng)
    assert thin.sheet and thin.observed.all()
    thick = analytic.prepare_frame(pts, np.zeros((0, 3)), palm(0.07), params, rng)
    assert not thick.sheet
    back = thick.points[~thick.observed]
    depth = (back - pts.mean(axis=0)) @ normal
    assert len(back) and np.allclose(depth, -(0.07 - params.solid_palm_skin), atol=0.004)
    assert np.all(thick.normals[~thick.observed] @ normal < -0.99)
    # no grasp closes on the face's thickness any more: a pinch along the face's normal spans
    # the slab's depth
    p, s, w = analytic.sample(thick, 50, rng, params)
    across = np.abs(p[:, :3, 1] @ normal) > 0.8
    assert across.any() and np.all(w[across] > 0.04)
    assert s[across].max() > 0.2  # centred on the slab, not on the seen face at one pad
    p, s, w = analytic.sample(thin, 50, rng, params)
    across = np.abs(p[:, :3, 1] @ normal) > 0.8
    assert across.any() and np.all(w[across] < 0.02)
    # the seen half of a 3 cm bottle with the palm as far behind is curved, not a face
    obj = cylinder_cloud(OBJ, 0.03, 0.16, 900, VIEW, rng).astype(float)
    view = np.asarray(VIEW, float) / np.linalg.norm(VIEW)
    T = np.eye(4)
    T[:3, 3] = OBJ + 0.08 * view
    assert backs.solid_behind_face(obj, T, OBJ - 0.5 * view, params) is None


def _turned_box(rng, half=(0.095, 0.0325, 0.135), yaw_deg=40.0, noise=0.0015):
    """A cereal box (19 x 6.5 x 27 cm) turned about z so that the default camera sees two of
    its faces across a corner, with depth noise; and its rotation."""
    eye = np.asarray(analytic.AnalyticParams().viewpoint)
    c = np.array([0.6, 0.0, 0.4])
    a = np.radians(yaw_deg)
    R = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    local = box_cloud(np.zeros(3), half, 500, R.T @ (c - eye), rng).astype(float)
    pts = local @ R.T + c
    pts += rng.normal(0, noise, pts.shape)
    return pts.astype(np.float32), R, c, np.asarray(half)


def test_a_box_seen_across_a_corner_is_fitted_and_completed_within_itself(rng):
    pts, R, c, half = _turned_box(rng)
    params = analytic.AnalyticParams()
    frame = analytic.prepare_frame(pts, np.zeros((0, 3)), None, params, rng)
    box = frame.box
    assert box is not None and box.faces >= 2
    # its axes are the box's (up to order and sign) and its extents the box's
    match = np.abs(R.T @ box.R)
    assert np.all(match.max(axis=1) > np.cos(np.radians(4)))
    order = match.argmax(axis=0)
    np.testing.assert_allclose(box.hi - box.lo, 2 * half[order], atol=0.006)
    # the completed back lies on the box's unseen faces: nothing beyond the box (the mirror
    # through the deepest point puts points up to a box's depth outside it)
    inside = np.abs((frame.points - c) @ R) <= half + 0.006
    assert inside.all(axis=1).mean() > 0.99
    mirrored, _ = backs.complete_back(frame.points[frame.observed], frame.normals[frame.observed],
                                         np.asarray(params.viewpoint))
    assert (np.abs((mirrored - c) @ R) <= half + 0.006).all(axis=1).mean() < 0.8
    # a cylinder is not a box
    bottle = cylinder_cloud(OBJ, 0.035, 0.2, 900, [0.3, 0.85, -0.1], rng)
    assert analytic.prepare_frame(bottle, np.zeros((0, 3)), None, params, rng).box is None


def test_a_box_is_pinched_across_its_thin_side_and_a_wedge_scores_less(rng):
    pts, R, c, half = _turned_box(rng)
    params = analytic.AnalyticParams()
    frame = analytic.prepare_frame(pts, np.zeros((0, 3)), None, params, rng)
    thin = R[:, 1]  # the 6.5 cm axis: the only one that fits the 8 cm opening
    pinches = boxes.box_pinches(frame.box, rng, params)
    assert len(pinches) > 0 and np.all(np.abs(pinches[:, :3, 1] @ thin) > 0.999)
    p, s, _ = analytic.sample(frame, 30, rng, params)
    assert len(p) > 0
    assert np.mean(np.abs(p[:10, :3, 1] @ thin) > np.cos(np.radians(params.box_aligned_deg))) >= 0.8
    # the alignment factor: 1 on a box axis, the floor across an edge at 45 degrees
    diag = (R[:, 0] + R[:, 1]) / np.sqrt(2)
    f = boxes.box_alignment(frame.box, np.stack([thin, diag]), params)
    assert f[0] == pytest.approx(1.0, abs=0.02) and f[1] == pytest.approx(params.box_wedge_floor)


def test_a_box_pinch_across_its_depth_is_centred_on_the_whole_box(rng):
    # the box's thin axis points mostly away from the camera here: the seen face lies at one
    # pad, the fitted box's back face at the other; a pinch centred on the box scores well,
    # one centred on the seen face (as if the box were thin) does not
    pts, R, c, half = _turned_box(rng, yaw_deg=-40.0)
    params = analytic.AnalyticParams()
    frame = analytic.prepare_frame(pts, np.zeros((0, 3)), None, params, rng)
    assert frame.box is not None and frame.back_measured
    view = (c - np.asarray(params.viewpoint)) / np.linalg.norm(c - np.asarray(params.viewpoint))
    thin = R[:, 1] * np.sign(R[:, 1] @ view)
    assert thin @ view > 0.5
    z = np.cross(thin, [0.0, 0.0, 1.0])
    z /= np.linalg.norm(z)
    z *= np.sign(z @ (c - np.asarray(analytic.AnalyticParams().robot_origin)))

    def pinch(centre):
        T = np.eye(4)
        T[:3, 1], T[:3, 2] = thin, z
        T[:3, 0] = np.cross(thin, z)
        T[:3, 3] = centre - params.contact_depth * z
        return T

    edge = c - z * (half[0] - 0.02)  # 2 cm inside the box's near end, from outside it
    s, w = analytic.score(frame, np.stack([pinch(edge), pinch(edge - thin * half[1])]), params)
    assert s[0] > 0.1 and w[0] == pytest.approx(2 * half[1], abs=0.008)
    assert s[1] < 0.2 * s[0]


def test_grasps_reaching_where_the_crop_cut_the_object_are_blocked(rng):
    """A 40 cm bar held in the middle and cropped 19 cm about the palm: its cropped ends are cuts,
    so a grasp approaching along the bar from an end would drive the palm into the unseen rest;
    a grasp across the bar near the palm is fine."""
    palm = np.eye(4)
    palm[:3, 3] = OBJ
    bar = box_cloud(OBJ, (0.20, 0.015, 0.015), 3000, VIEW, rng)  # half extents
    kept = bar[np.linalg.norm(bar - OBJ, axis=1) <= 0.19]
    frame = analytic.prepare_frame(kept, np.zeros((0, 3)), palm, P, rng, crop_radius_m=0.19)
    assert len(frame.cut) > 10 and np.all(np.linalg.norm(frame.cut - OBJ, axis=1) >= 0.19 - P.crop_band)

    def pose(z_axis, y_axis, contact):
        z, y = np.asarray(z_axis, float), np.asarray(y_axis, float)
        T = np.eye(4)
        T[:3, :3] = np.stack([np.cross(y, z), y, z], axis=1)
        T[:3, 3] = contact - P.contact_depth * z
        return T

    # along the bar (+x), pinching it 3 cm inside the crop's cut end at x = -0.19
    along = pose([1, 0, 0], [0, 1, 0], OBJ + [-0.16, 0, 0])
    # across the bar from above, 8 cm from the palm
    across = pose([0, 0, -1], [0, 1, 0], OBJ + [0.08, 0, 0])
    hit = analytic.reaches_past_crop(frame, np.stack([along, across]), P)
    assert hit.tolist() == [True, False]
    assert analytic.blocked(frame, np.stack([along, across]), P).tolist() == [True, False]
    # without the crop radius nothing is known to be cut
    plain = analytic.prepare_frame(kept, np.zeros((0, 3)), palm, P, rng)
    assert not analytic.reaches_past_crop(plain, np.stack([along, across]), P).any()


def _full_box(center, half, n, rng):
    """Points on all six faces of an axis-aligned box (the whole surface, no completion)."""
    faces = []
    for ax in range(3):
        for sgn in (-1.0, 1.0):
            p = rng.uniform(-1.0, 1.0, (n, 3)) * half
            p[:, ax] = sgn * half[ax]
            faces.append(p)
    return (np.concatenate(faces) + center).astype(np.float32)


def _pinch(center, approach, closing):
    z = np.asarray(approach, float) / np.linalg.norm(approach)
    y = np.asarray(closing, float) - (np.asarray(closing, float) @ z) * z
    y /= np.linalg.norm(y)
    T = np.eye(4)
    T[:3, :3] = np.stack([np.cross(y, z), y, z], axis=1)
    T[:3, 3] = center - P.contact_depth * z
    return T


def test_a_pinch_turned_off_the_narrowest_direction_scores_less(rng):
    # a toothpaste tube standing up: 4.5 cm wide (y), 2.5 cm deep (x), 14 cm tall (z)
    half = np.array([0.0125, 0.0225, 0.07])
    pts = _full_box(OBJ, half, 400, rng)
    frame = analytic.Frame(points=pts, normals=np.zeros_like(pts), hand=np.zeros((0, 3)), centroid=OBJ,
                           preferred_approach=np.array([1.0, 0.0, 0.0]), raw=pts, observed=np.ones(len(pts), bool))
    approach = [1.0, 0.0, 0.0]
    poses = [_pinch(OBJ, approach, [0.0, np.cos(a), np.sin(a)]) for a in np.radians([0.0, 30.0])]
    g = analytic._geometry(frame, np.stack(poses), P)
    assert g.width[0] == pytest.approx(0.045, abs=0.003) and g.width[1] > 0.06  # across, and the diagonal
    gain = pinch.turn_gain(frame, np.stack(poses), P)
    assert gain[0] < P.turn_gain_tol and gain[1] > P.turn_gain_full
    f = pinch.turn_factor(gain, P)
    assert f[0] == pytest.approx(1.0) and f[1] == pytest.approx(P.turn_floor)
    s, _ = analytic.score(frame, np.stack(poses), P)
    assert s[0] > 0 and s[1] < 0.5 * s[0]


def test_a_pinch_across_a_cylinder_is_not_a_wedge(bottle, rng):
    obj, hand, palm = bottle
    frame = analytic.prepare_frame(obj, hand, palm, P, rng)
    # the bottle stands along z at OBJ: closing across its diameter from the robot's side
    poses = np.stack([_pinch(OBJ, [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]), _pinch(OBJ, [1.0, 0.3, 0.0], [-0.3, 1.0, 0.0])])
    g = analytic._geometry(frame, poses, P)
    assert (g.n_in > P.min_points_in_region).all()
    assert (pinch.turn_gain(frame, poses, P) < P.turn_gain_tol).all()


def test_a_pinch_that_squeezes_the_object_out_scores_less(rng):
    # a 7 cm bottle standing up (its back mirrored): pinched across its axis, and on a 5.9 cm
    # chord with its axis 1.9 cm beyond the fingertips (it squeezes out along the approach)
    obj = cylinder_cloud(OBJ, 0.035, 0.16, 1500, VIEW, rng)
    frame = analytic.prepare_frame(obj, np.zeros((0, 3)), None, P, rng)
    tip = gr.FINGER_BASE_Z + gr.FINGER_LENGTH
    centred = _pinch(OBJ, [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
    at_tips = centred.copy()
    at_tips[0, 3] = OBJ[0] - (tip + 0.019)  # hand-frame z = base x here
    poses = np.stack([centred, at_tips])
    g = analytic._geometry(frame, poses, P)
    assert g.width[0] == pytest.approx(0.07, abs=0.006) and g.width[1] < 0.064
    # the chord's ends slope back by asin(1.9 / 3.5) = 33 degrees (39 measured on the band)
    assert np.degrees(np.arcsin(g.expel[0])) < P.expel_deg_tol
    assert np.degrees(np.arcsin(g.expel[1])) > 30.0
    f = pinch.expel_factor(g.expel, P)
    assert f[0] == pytest.approx(1.0) and f[1] < 0.5


def test_a_fitted_box_with_6_mm_to_spare_on_each_side_is_pinched(rng):
    # a food container 17 x 6.9 x 12 cm: 5.5 mm of room beside each pad across its thin side,
    # under the 6 mm object margin of a cloud, over the 4 mm of a fitted box's measured faces
    pts, R, c, half = _turned_box(rng, half=(0.085, 0.0345, 0.06), noise=0.001)
    thin = R[:, 1]
    for margin, holds in ((0.004, True), (0.0065, False)):
        params = analytic.AnalyticParams(box_object_margin=margin)
        frame = analytic.prepare_frame(pts, np.zeros((0, 3)), None, params, np.random.default_rng(1))
        assert frame.box is not None
        p, s, _ = analytic.sample(frame, 30, np.random.default_rng(2), params)
        across = len(p) > 0 and np.mean(np.abs(p[:, :3, 1] @ thin) > 0.98) > 0.5
        assert across == holds, (margin, len(p))


def test_one_seen_point_in_the_open_gripper_blocks_a_grasp_but_one_guessed_point_does_not(rng):
    # a thin sparse blade seen edge-on: the points of its far edge are few, and the palm must not
    # close on them (the grasping bench's table knife: two tolerated points were that edge)
    obj = box_cloud(OBJ, [0.003, 0.02, 0.06], 300, VIEW, rng)
    frame = analytic.prepare_frame(obj, np.zeros((0, 3)), None, P, rng)
    poses = analytic.candidate_poses(frame, rng, P)
    s, _ = analytic.score(frame, poses, P)
    T = poses[np.argmax(s)]
    assert s.max() > 0
    palm_front = T[:3, 3] + T[:3, :3] @ np.array([0.0, 0.0, gr.FINGER_BASE_Z - 0.002])
    for seen, kept in ((True, False), (False, True)):
        extra = analytic.Frame(np.r_[frame.points, palm_front[None]], np.r_[frame.normals, [[0.0, 0.0, 1.0]]],
                               frame.hand, frame.centroid, frame.preferred_approach, frame.raw,
                               np.r_[frame.observed, [seen]], frame.sheet, frame.cut, frame.box,
                               frame.back_measured)
        s1, _ = analytic.score(extra, T[None], P)
        assert (s1[0] > 0) == kept, (seen, s1)


def test_narrow_preference_scales_a_pinch_by_its_width_and_is_off_by_default(rng):
    # the toothpaste tube again: pinched across its 2.5 cm depth and across its 4.5 cm width
    half = np.array([0.0125, 0.0225, 0.07])
    pts = _full_box(OBJ, half, 400, rng)
    frame = analytic.Frame(points=pts, normals=np.zeros_like(pts), hand=np.zeros((0, 3)), centroid=OBJ,
                           preferred_approach=np.array([1.0, 0.0, 0.0]), raw=pts, observed=np.ones(len(pts), bool))
    top = OBJ + [0.0, 0.0, 0.05]  # from above, the pads 2 cm below the tube's top
    poses = np.stack([_pinch(top, [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]), _pinch(top, [0.0, 0.0, -1.0], [0.0, 1.0, 0.0])])
    assert P.narrow_preference == 0.0
    s0, w = analytic.score(frame, poses, P)
    assert w[0] == pytest.approx(0.025, abs=0.003) and w[1] == pytest.approx(0.045, abs=0.003)
    k = 0.5
    s1, _ = analytic.score(frame, poses, analytic.AnalyticParams(viewpoint=P.viewpoint, narrow_preference=k))
    assert (s0 > 0).all()
    np.testing.assert_allclose(s1, s0 * (1.0 - k * np.clip(w / gr.MAX_WIDTH, 0, 1)))
    assert s1[1] / s1[0] < s0[1] / s0[0]  # the wider pinch loses ground
