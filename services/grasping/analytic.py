"""Analytic grasp sampler and evaluator: model-free 6-DOF grasps from the object cloud alone.

Where it sits: the baseline every learned number is compared against, and the fallback the
service uses when no checkpoint is configured. `pipeline.py` calls `prepare_frame` once per
cloud, then `sample` (new grasps) and `score` (the evaluator f of the refinement step) on it.

Method (numpy + scipy's KD-tree; no training):
- normals by PCA of each point's k nearest neighbours, oriented away from the cloud's centroid;
- candidate contacts (centre c, closing axis a) of two kinds: antipodal pairs (p_i, p_j) whose
  normals oppose each other inside a friction cone along the line between them (c = midpoint,
  a = p_j - p_i), and tangent pinches (a random direction in the tangent plane at p_i, c = the
  middle of the points' extent along it): a single camera rarely sees both faces a finger pair
  touches on a box, but it sees the silhouette of the face it looks at;
- edge pinches for sheets (a plate, a letter, a towel: the whole seen surface is thin and
  flat, `is_sheet`): at points on the boundary of the seen surface, the closing axis along the
  surface normal and the approach in the surface's plane, from outside the edge inward, so the
  fingers straddle the sheet. Only for sheets: behind the edge of a thick object's face the far
  finger would sit inside the object, where no point (seen or mirrored) can tell (on the bench
  they took the cereal box and the plastic container from 0.5 to 0.0);
- box pinches for boxes (`boxes.py`; `fit_box`: two or three seen faces at right angles
  explain the cloud): closing along a box axis that fits the opening, from the faces around
  it; the box's unseen faces replace the mirrored back, and pinches off the box's axes
  (wedges across an edge) score less;
- one flat face with the giver's palm far behind it (`backs.solid_behind_face`: a container
  held lid to the camera) is the front of a solid: its back is the face moved back toward the
  palm (`backs.slab_back`), in place of the mirrored guess or the sheet's nothing;
- on any other object, a pinch that a turn of 25 degrees about the approach would make narrower
  across the pads (it spans a corner or a diagonal: `turn_gain`) scores less;
- for each antipodal or tangent contact, grasp frames with y = a (Franka's closing axis) and
  several approach directions z around a, the first one as close as possible to the preferred
  approach: from the robot's side and not from behind the human hand;
- a grasp is rejected when the open gripper (fingers at the maximum opening, the palm) or the
  approach corridor behind it meets a seen object point, or more than two object points come
  within `object_margin` of it, or it comes within `hand_margin` of a hand
  point; it is scored in (0, 1] from antipodality of the contacts, the number of seen points in
  the closing region, centring of those points between and along the pads (of the whole extent
  between them where the back is a fitted box's or the palm's slab), the width fitting the
  opening, and the approach preference.
The gripper's shape (closing region, finger and palm volumes, opening) comes from
`common/robot/gripper.py`; this module only decides where to put it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from common.robot import gripper as gr
from services.grasping.backs import complete_back, is_draped_sheet, is_sheet, slab_back, solid_behind_face
from services.grasping.boxes import Box, box_alignment, box_back, box_pinches, fit_box, snap_normals
from services.grasping.pinch import expel_factor, group_min_max, hand_frame_points, turn_factor, turn_gain


@dataclass(frozen=True)
class AnalyticParams:
    max_object_points: int = 1024
    max_hand_points: int = 512
    voxel: float = 0.004            # object points are averaged per voxel of this size (m)
    normal_k: int = 12
    pair_samples: int = 96          # seed points for antipodal pairs per sampling call
    tangent_samples: int = 64       # seed points for tangent pinches per sampling call
    edge_samples: int = 64          # seed points tested for edge pinches per sampling call
    edge_k: int = 16                # neighbours that decide whether a seed lies on an edge
    # how far inside the edge the contact centre sits (m): the pads overlap the sheet by about
    # this much plus half their length, and the palm stays clear of the edge
    edge_inset: tuple[float, float] = (0.011, 0.02)
    n_approach: int = 6             # approach directions tried around each closing axis
    friction_cone_deg: float = 25.0
    contact_depth: float = 0.0854   # hand-frame z at which the contact centre sits (pad middle)
    hand_margin: float = 0.01       # clearance (m) kept from every hand point
    # Object points within this of the crop sphere's surface (perception's 20 cm about the palm)
    # are where the cloud was cut, not where the object ends: a gripper reaching there meets the
    # unseen rest (seen: the palm pushed into a book and a plate beyond the crop, the giver let go)
    crop_band: float = 0.015
    approach_corridor: float = 0.10  # the straight approach from the standoff must be free too
    object_collision_tolerance: int = 2  # stray points (sensor noise) tolerated in the gripper's margin
    # Seen object points tolerated inside the open gripper itself (its boxes without the margin)
    # and its approach corridor: none. Noise strays reach the margin, not 2 mm deep into the palm;
    # on a sparse cloud (a table knife's blade seen edge-on: 172 points) the two points tolerated
    # before were the blade's far edge, and seven of the ten best grasps closed the palm on it.
    # None: only the margin's tolerance.
    object_core_tolerance: int | None = 0
    # Clearance (m) kept between the open gripper and object points: a partial view
    # underestimates the object, mostly at its silhouette, where the fingers pass.
    object_margin: float = 0.006
    min_points_in_region: int = 5
    robot_origin: tuple[float, float, float] = (0.0, 0.0, 0.4)
    prefer_robot_side: float = 1.0   # weight of "approach from the robot"
    prefer_away_from_hand: float = 1.0  # weight of "not from behind the human hand"
    # Camera position in base: orients normals and mirrors the visible surface to guess the
    # unseen back (see complete_back). None: no completion, normals point away from the centroid.
    viewpoint: tuple[float, float, float] | None = (0.30, -0.85, 0.50)
    complete_back: bool = True
    # A seen surface this flat (RMS thickness, and thickness over the second extent) is a sheet
    # (a plate, a letter, a towel): its back is right behind it, and mirroring it at the depth of
    # its deepest point would invent a slab that blocks every grasp of its edge.
    sheet_thickness: float = 0.008
    sheet_ratio: float = 0.12
    # A draped sheet (`backs.is_draped_sheet`): a cloth or a towel hanging from the giver's hand
    # bends in folds, so its seen surface is 9-13 mm thick RMS as a whole (over the flat sheet's
    # 8 mm) while every few centimetres of it is flat to a millimetre. Wide (second extent over
    # `draped_min_extent`), at most `draped_thickness` and `draped_ratio` of that extent thick,
    # and its points within `draped_local_rms` of their 20-neighbour planes (RMS, the median
    # point): a sheet too. Measured on recorded clouds: the towel and the T-shirt 1.1-1.5 mm
    # local RMS, the frames of a bottle's seen half that pass the extents (the mayo bottle
    # upright, 8 cm wide with the fingers' gaps) 1.6-7.5 mm; a bowl has ratio 0.5. 0 for
    # `draped_min_extent` turns the test off.
    draped_min_extent: float = 0.045
    draped_thickness: float = 0.016
    draped_ratio: float = 0.2
    draped_local_rms: float = 0.0016
    # A flat seen surface (`solid_flat_share` of its points within `solid_flat_tol` of one plane)
    # with the giver's palm centre more than `solid_palm_depth` behind that plane is the front
    # face of a solid, not a sheet: a hand pinching a sheet has its palm within 2-5 cm of it (a
    # newspaper, a plate, a spoon: 1.3-3.5 cm; a 2.8 cm book: 2.2-5.6), one holding a box
    # face-on from behind has it at the box's depth plus the palm's half thickness (the plastic
    # container, lid to the camera: 6-10 cm). As a sheet, the container was pinched at its edge,
    # the far pad closed on the tub's back and the container shot out at the release. The back
    # is then the seen face moved back to `solid_palm_skin` in front of the palm centre. (The
    # share, not the RMS thickness: the seen half of a 3 cm bottle is 9 mm thick RMS, but only
    # a third of it lies within 5 mm of a plane.)
    solid_flat_share: float = 0.85
    solid_flat_tol: float = 0.005
    solid_palm_depth: float = 0.055
    solid_palm_skin: float = 0.015
    # The extent of the object along a closing axis that points away from the camera is half a
    # guess (the mirrored back): that much more room (m, times |closing axis . view direction|)
    # is required between the object and the open fingers. Closing axes across the view are
    # measured on the silhouette and need none.
    unseen_width_margin: float = 0.012
    # Boxes (`fit_box`): a cloud whose normals fall into two or three clusters at right angles,
    # with `box_near` of its points within `box_face_tol` of the fitted box's faces and `box_agree` of
    # their normals within `box_normal_deg` of a face's, is
    # completed with the box's unseen faces in place of the mirrored back, and a pinch whose
    # closing axis is off the box's axes (a wedge across an edge) scores less (`box_alignment`).
    box_fit: bool = True
    box_normal_deg: float = 15.0
    box_min_face: float = 0.10
    box_face_tol: float = 0.005
    box_near: float = 0.85
    box_agree: float = 0.50
    box_aligned_deg: float = 12.0
    box_wedge_deg: float = 30.0
    box_wedge_floor: float = 0.05
    # Wedges on any object (`turn_gain`): a pinch holds where the object is at its narrowest
    # across the pads; where turning the closing axis about the approach by `turn_deg` would
    # close more than `turn_gain_tol` narrower, the pads sit across a corner or a diagonal and the
    # object squeezes out once the giver lets go (seen: a toothpaste tube, a toothbrush, a bowl
    # and a container shot out of the pads at release). Score times 1 down to `turn_floor` at
    # `turn_gain_full` narrower. Boxes use their axes instead (`box_alignment`).
    turn_deg: tuple[float, ...] = (-25.0, 25.0)
    turn_gain_tol: float = 0.004
    turn_gain_full: float = 0.015
    turn_floor: float = 0.05
    # Pinches that squeeze the object out (`_Geometry.expel`): where the surface at the pads'
    # contacts slopes back toward the palm (the object is wider further out, as a cylinder
    # pinched on a chord in front of its axis), the squeeze pushes the object out along the
    # approach, and friction alone keeps it once the giver lets go (seen: a pump bottle pinched
    # on a 5.9 cm chord of its 7 cm body and a plastic container, out of the pads 0.3 s after the
    # release). Score times 1 up to `expel_deg_tol` of slope, `expel_floor` from `expel_deg_full`.
    # The ends are the points within 3 mm of the extent's ends: at a silhouette where only the
    # seen half of a 7 cm cylinder lies (the mirror leaves out the rim), their mean normal
    # slopes back by 16 degrees with the axis between the pads (`tol` is above that).
    expel_deg_tol: float = 22.0
    expel_deg_full: float = 38.0
    # Score times (1 - narrow_preference * width / the opening): of two pinches that hold, the
    # narrower across the pads (an 8 mm phone across its thickness rather than its 7 cm width, a
    # bowl's wall rather than a chord of its rim). 0 = off.
    narrow_preference: float = 0.0
    expel_floor: float = 0.3
    # Under this width the ends' normals are noise (PCA on a 2 mm-noisy strip of a spoon's or a
    # fork's handle points anywhere; with the slope test on, the spoon's top-10 fell 0.8 -> 0.2)
    expel_min_width: float = 0.02
    box_samples: int = 48           # `box_pinches` per sampling call
    # object_margin for a fitted box: its faces are measured planes (medians of their points),
    # not a silhouette (the plastic container fits the opening with 6 mm to spare a side)
    box_object_margin: float = 0.004
    box_tilt: float = 0.4           # rad, approach tilt about the closing axis
    # hand-frame z of the box face the fingers reach over (the palm's front is at 0.0584; the
    # box margin keeps it 4 mm further): the pads overlap the box by 11..4.8 cm - this
    box_grasp_depth: tuple[float, float] = (0.066, 0.08)


@dataclass(frozen=True)
class Frame:
    """One cloud, prepared once: subsampled points, normals and the preferred approach."""

    points: np.ndarray       # (N, 3) object points, base frame (with the mirrored back side)
    normals: np.ndarray      # (N, 3) unit, outward
    hand: np.ndarray         # (H, 3) hand points, base frame
    centroid: np.ndarray     # (3,)
    preferred_approach: np.ndarray  # (3,) unit vector the approach axis z should align with
    raw: np.ndarray          # (M, 3) the observed object points only (what a learned model sees)
    observed: np.ndarray     # (N,) bool: points[i] was seen (False: mirrored back-side guess)
    sheet: bool = False      # the seen surface is a thin sheet (`is_sheet`): no back guessed
    # (C, 3) seen object points near the crop sphere's surface: the object may go on past them
    cut: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    box: Box | None = None   # the seen surface is a box (`fit_box`): its unseen faces are in points
    # the unseen back in points is a fitted box's faces or the face moved back to the palm
    # (`solid_behind_face`), not the mirrored guess of `complete_back`
    back_measured: bool = False


def _subsample(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    if len(points) <= n:
        return points
    return points[rng.choice(len(points), n, replace=False)]


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """One point (the mean) per occupied voxel: the same surface gives nearly the same points
    frame after frame, where a random subset would make every score flicker."""
    if len(points) == 0 or voxel <= 0:
        return points
    keys = np.floor(points / voxel).astype(np.int64)
    _, inv, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    out = np.zeros((len(counts), 3))
    np.add.at(out, inv, points)
    return out / counts[:, None]


def estimate_normals(points: np.ndarray, k: int = 12, tree: cKDTree | None = None) -> np.ndarray:
    """Unit normals by PCA of the k nearest neighbours (smallest-eigenvalue direction),
    oriented away from the cloud's centroid (held objects are seen as one blob)."""
    n = len(points)
    if n < 3:
        return np.tile([0.0, 0.0, 1.0], (n, 1))
    tree = tree or cKDTree(points)
    k = min(k, n)
    _, idx = tree.query(points, k=k)
    nb = points[idx]                                  # (N, k, 3)
    d = nb - nb.mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", d, d)
    _, vecs = np.linalg.eigh(cov)                     # ascending eigenvalues
    normals = vecs[:, :, 0]
    out = points - points.mean(axis=0)
    flip = np.einsum("ni,ni->n", normals, out) < 0
    normals[flip] *= -1
    return normals


def preferred_approach(centroid: np.ndarray, hand: np.ndarray, palm_T: np.ndarray | None,
                       params: AnalyticParams) -> np.ndarray:
    """Unit approach direction (gripper travel direction): from the robot towards the object,
    and from the object's free side towards the hand (so the gripper is not behind the hand)."""
    v = params.prefer_robot_side * _unit(centroid - np.asarray(params.robot_origin))
    hand_ref = palm_T[:3, 3] if palm_T is not None else (hand.mean(axis=0) if len(hand) else None)
    if hand_ref is not None:
        v = v + params.prefer_away_from_hand * _unit(hand_ref - centroid)
    if np.linalg.norm(v) < 1e-9:
        return _unit(centroid - np.asarray(params.robot_origin))
    return _unit(v)


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(n, 1e-12)


def prepare_frame(object_points: np.ndarray, hand_points: np.ndarray, palm_T: np.ndarray | None,
                  params: AnalyticParams, rng: np.random.Generator, crop_radius_m: float | None = None) -> Frame:
    obj = np.asarray(object_points, np.float64).reshape(-1, 3)
    hand = _subsample(np.asarray(hand_points, np.float64).reshape(-1, 3), params.max_hand_points, rng)
    obj = voxel_downsample(obj, params.voxel)
    raw = _subsample(np.asarray(object_points, np.float64).reshape(-1, 3), params.max_object_points, rng)
    if params.viewpoint is None or len(raw) < 3:
        pts = voxel_downsample(raw, params.voxel) if len(raw) >= 3 else raw
        normals = estimate_normals(pts, params.normal_k)
        observed = np.ones(len(pts), bool)
        sheet = is_sheet(pts, params) or is_draped_sheet(pts, params)
        box, back_measured = None, False
    else:
        eye = np.asarray(params.viewpoint, float)
        # the visible surface faces the camera: that orients the normals of a partial cloud
        # better than "away from the centroid" (which lies on a face seen head-on)
        pts = _subsample(obj, int(params.max_object_points * 0.6), rng)
        normals = estimate_normals(pts, params.normal_k)
        flip = np.einsum("ni,ni->n", normals, eye - pts) < 0
        normals[flip] *= -1
        observed = np.ones(len(pts), bool)
        solid = solid_behind_face(pts, palm_T, eye, params)
        sheet = solid is None and (is_sheet(pts, params) or is_draped_sheet(pts, params))
        back_measured = False
        box = fit_box(pts, normals, params) if params.box_fit and not sheet else None
        if box is not None:
            normals = snap_normals(box, pts, normals, params)
        if params.complete_back and not sheet:
            back_measured = box is not None or solid is not None
            if box is not None:  # two or three faces seen: the box's own unseen faces
                back, back_n = box_back(box, eye, len(pts))
            elif solid is not None:  # one face, the palm far behind: a slab as deep as the hand says
                back, back_n = slab_back(pts, *solid)
            else:
                back, back_n = complete_back(pts, normals, eye)
            pts, normals = np.concatenate([pts, back]), np.concatenate([normals, back_n])
            observed = np.r_[observed, np.zeros(len(back), bool)]
    c = pts[observed].mean(axis=0) if len(pts) else np.zeros(3)
    cut = np.zeros((0, 3))
    if crop_radius_m is not None and palm_T is not None and len(obj):
        r = np.linalg.norm(obj - np.asarray(palm_T, float)[:3, 3], axis=1)
        cut = obj[r >= crop_radius_m - params.crop_band]
    return Frame(pts, normals, hand, c, preferred_approach(c, hand, palm_T, params), raw, observed, sheet,
                 cut, box, back_measured)


# --- candidates --------------------------------------------------------------------------------


def _antipodal_contacts(frame: Frame, rng: np.random.Generator, params: AnalyticParams):
    pts, nrm = frame.points, frame.normals
    n = len(pts)
    seeds = rng.choice(n, min(params.pair_samples, n), replace=False)
    ps, ns = pts[seeds], nrm[seeds]
    # distances and direction cosines from seed s to partner n without an (S, N, 3) array
    dist = np.sqrt(np.maximum(
        (ps**2).sum(1)[:, None] + (pts**2).sum(1)[None, :] - 2 * ps @ pts.T, 0.0))
    inv = 1.0 / np.maximum(dist, 1e-9)
    cos_cone = np.cos(np.radians(params.friction_cone_deg))
    # outward normals: the partner lies against the seed's normal, and its normal points along u
    c_seed = -(ns @ pts.T - (ns * ps).sum(1)[:, None]) * inv
    c_part = ((pts * nrm).sum(1)[None, :] - ps @ nrm.T) * inv
    ok = (dist > 0.004) & (dist < gr.MAX_WIDTH - 0.005) & (c_seed > cos_cone) & (c_part > cos_cone)
    quality = np.where(ok, c_seed + c_part, -np.inf)
    best = np.argmax(quality, axis=1)
    has = np.isfinite(quality[np.arange(len(seeds)), best])
    i, j = seeds[has], best[has]
    centres = 0.5 * (pts[i] + pts[j])
    axes = _unit(pts[j] - pts[i])
    return centres, axes, -nrm[i]


def _tangent_contacts(frame: Frame, rng: np.random.Generator, params: AnalyticParams):
    pts, nrm = frame.points, frame.normals
    n = len(pts)
    seeds = rng.choice(n, min(params.tangent_samples, n), replace=False)
    nn = nrm[seeds]
    # a random unit direction in each seed's tangent plane
    r = rng.normal(size=(len(seeds), 3))
    a = _unit(r - np.einsum("si,si->s", r, nn)[:, None] * nn)
    b = np.cross(nn, a)
    ps = pts[seeds]
    # coordinates of every point along a, b, n of each seed (S, N), as plain matrix products
    t = a @ pts.T - (a * ps).sum(1)[:, None]
    tb = b @ pts.T - (b * ps).sum(1)[:, None]
    tn = nn @ pts.T - (nn * ps).sum(1)[:, None]
    slab = (np.abs(tb) < 0.01) & (np.abs(tn) < 0.03)
    tmin = np.where(slab, t, np.inf).min(axis=1)
    tmax = np.where(slab, t, -np.inf).max(axis=1)
    width = tmax - tmin
    ok = np.isfinite(width) & (width > 0.004) & (width < gr.MAX_WIDTH - 0.01)
    centres = pts[seeds] + a * (0.5 * (tmin + tmax))[:, None]
    # the contact line runs a little under the visible surface
    centres = centres - 0.01 * nn
    return centres[ok], a[ok], -nn[ok]


def edge_pinches(frame: Frame, rng: np.random.Generator, params: AnalyticParams) -> np.ndarray:
    """Hand poses (E, 4, 4) pinching the seen surface at its edge: y along the surface normal, z
    in the surface's plane pointing inward (from outside the edge), the contact centre
    `edge_inset` inside the edge. A seed is on an edge when its neighbours' centroid, in its
    tangent plane, lies well off the seed (inside the surface, the neighbours surround it)."""
    obs = np.flatnonzero(frame.observed)
    if len(obs) < params.edge_k + 1:
        return np.zeros((0, 4, 4))
    pts, nrm = frame.points[obs], frame.normals[obs]
    tree = cKDTree(pts)
    seeds = rng.choice(len(pts), min(params.edge_samples, len(pts)), replace=False)
    dist, idx = tree.query(pts[seeds], k=params.edge_k + 1)
    p, n = pts[seeds], nrm[seeds]
    off = pts[idx[:, 1:]].mean(axis=1) - p
    off = off - np.einsum("si,si->s", off, n)[:, None] * n
    radius = dist[:, 1:].mean(axis=1)
    on_edge = np.linalg.norm(off, axis=1) > 0.35 * np.maximum(radius, 1e-6)
    if not on_edge.any():
        return np.zeros((0, 4, 4))
    p, n, inward = p[on_edge], n[on_edge], _unit(off[on_edge])
    inset = rng.uniform(*params.edge_inset, size=len(p))
    # the finger pads straddle the sheet: the contact line lies half a sheet under the surface
    centre = p + inset[:, None] * inward - 0.002 * n
    y, z = n, inward
    x = np.cross(y, z)
    T = np.zeros((len(p), 4, 4))
    T[:, :3, 0], T[:, :3, 1], T[:, :3, 2] = x, y, z
    T[:, :3, 3] = centre - params.contact_depth * z
    T[:, 3, 3] = 1.0
    return T


def _frames_around(centres: np.ndarray, axes: np.ndarray, pref: np.ndarray, n_approach: int,
                   contact_depth: np.ndarray) -> np.ndarray:
    """Hand poses (C * n_approach, 4, 4): y = closing axis, z = approach directions around it,
    the first one the preferred approach projected onto the plane normal to y."""
    y = axes
    z0 = pref[None, :] - np.einsum("ci,i->c", y, pref)[:, None] * y
    degenerate = np.linalg.norm(z0, axis=1) < 1e-6
    if degenerate.any():
        alt = np.where(np.abs(y[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
        z0[degenerate] = (alt - np.einsum("ci,ci->c", y, alt)[:, None] * y)[degenerate]
    z0 = _unit(z0)
    x0 = np.cross(y, z0)
    # preferred first, then alternating either side of it
    steps = [0.0]
    for k in range(1, n_approach):
        steps.append(((k + 1) // 2) * (2 * np.pi / n_approach) * (1 if k % 2 else -1))
    out = []
    for th in steps:
        z = np.cos(th) * z0 + np.sin(th) * x0
        x = np.cross(y, z)
        T = np.zeros((len(y), 4, 4))
        T[:, :3, 0], T[:, :3, 1], T[:, :3, 2] = x, y, z
        T[:, :3, 3] = centres - np.asarray(contact_depth).reshape(-1, 1) * z
        T[:, 3, 3] = 1.0
        out.append(T)
    return np.stack(out, axis=1).reshape(-1, 4, 4)


def candidate_poses(frame: Frame, rng: np.random.Generator, params: AnalyticParams) -> np.ndarray:
    if len(frame.points) < params.min_points_in_region:
        return np.zeros((0, 4, 4))
    c1, a1, _ = _antipodal_contacts(frame, rng, params)
    c2, a2, _ = _tangent_contacts(frame, rng, params)
    centres, axes = np.concatenate([c1, c2]), np.concatenate([a1, a2])
    edges = edge_pinches(frame, rng, params) if params.edge_samples and frame.sheet else np.zeros((0, 4, 4))
    if frame.box is not None:
        edges = np.concatenate([edges, box_pinches(frame.box, rng, params)])
    if not len(centres):
        return edges
    # a little depth variety: the refinement only moves grasps by a few centimetres
    depth = params.contact_depth + rng.uniform(-0.01, 0.01, size=len(centres))
    return np.concatenate([_frames_around(centres, axes, frame.preferred_approach, params.n_approach, depth),
                           edges])


# --- evaluation ----------------------------------------------------------------------------------


def _in_box(local: np.ndarray, center: np.ndarray, half: np.ndarray) -> np.ndarray:
    c = center.astype(np.float32)
    h = half.astype(np.float32)
    return ((np.abs(local[..., 0] - c[0]) <= h[0]) & (np.abs(local[..., 1] - c[1]) <= h[1])
            & (np.abs(local[..., 2] - c[2]) <= h[2]))


def closing_mask(local: np.ndarray, width: float = gr.MAX_WIDTH) -> np.ndarray:
    """(G, N) points between the fingers (gripper.closing_region) for hand-frame points."""
    box = gr.closing_region(width)
    return _in_box(local, box.center, box.half_extents)


def swept_gripper_mask(local: np.ndarray, width: float, margin: float, corridor: float) -> np.ndarray:
    """(G, N) points in the palm or a finger (gripper.gripper_boxes grown by margin) at the grasp
    pose or anywhere on the straight approach from `corridor` metres back along -z."""
    hit = np.zeros(local.shape[:-1], bool)
    for box in gr.gripper_boxes(width):
        center = box.center - np.array([0.0, 0.0, corridor / 2])
        half = box.half_extents + margin + np.array([0.0, 0.0, corridor / 2])
        hit |= _in_box(local, center, half)
    return hit


def reaches_past_crop(frame: Frame, poses: np.ndarray, params: AnalyticParams) -> np.ndarray:
    """(G,) True where the gripper's footprint (palm and fingers seen along z, from the approach
    corridor up to the fingertips) holds more than ``object_collision_tolerance`` points where
    the crop cut the object: the object goes on there, unseen, toward the palm."""
    if not len(frame.cut) or not len(poses):
        return np.zeros(len(poses), bool)
    local = hand_frame_points(poses, frame.cut)
    tip = gr.FINGER_BASE_Z + gr.FINGER_LENGTH
    foot = (gr.in_palm_footprint(local, params.object_margin)
            & (local[..., 2] >= -params.approach_corridor) & (local[..., 2] <= tip))
    return foot.sum(axis=1) > params.object_collision_tolerance


def blocked(frame: Frame, poses: np.ndarray, params: AnalyticParams) -> np.ndarray:
    """(G,) the grasps the set drops whatever their score: `hand_collision` (the paper's filter)
    or `reaches_past_crop`."""
    return hand_collision(frame, poses, params) | reaches_past_crop(frame, poses, params)


def hand_collision(frame: Frame, poses: np.ndarray, params: AnalyticParams) -> np.ndarray:
    """(G,) True where the open gripper, or its straight approach from the standoff, comes within
    hand_margin of a hand point, or where the pads would close on the hand (`gripper.pinches`
    with hand_margin: the planner's closing check at its safety level; services/grasping/README.md,
    "Hand filter")."""
    if not len(frame.hand) or not len(poses):
        return np.zeros(len(poses), bool)
    local = hand_frame_points(poses, frame.hand)
    swept = swept_gripper_mask(local, gr.MAX_WIDTH, params.hand_margin, params.approach_corridor).any(axis=1)
    return swept | np.asarray(gr.pinches(poses, frame.hand, margin=params.hand_margin), bool).reshape(-1)


@dataclass(frozen=True)
class _Geometry:
    """Per-grasp facts about the object points around each gripper (all (G,) arrays)."""

    collide: np.ndarray   # more stray points in the gripper (and corridor) than tolerated
    n_in: np.ndarray      # observed points between the fingers
    width: np.ndarray     # extent of every point (observed or mirrored) between the fingers, along y
    xc: np.ndarray        # centroid of the observed points between the fingers (hand frame)
    yc: np.ndarray        # middle of their extent along y
    zc: np.ndarray
    antipodal: np.ndarray  # mean |n . y| of the points at either end of the pinch
    # mean over the pinch's two ends of max(0, -n . z): the sine of the angle by which the
    # surface there slopes back toward the palm (every point, the mirrored back too: the far
    # end along a closing axis that looks along the view is only there)
    expel: np.ndarray
    local: np.ndarray | None = None  # (G, N, 3) the frame's points in each grasp's hand frame


def _group_mean(g: np.ndarray, v: np.ndarray, sel: np.ndarray, G: int) -> np.ndarray:
    """Per-group mean of v over the entries where sel holds (0 for a group with none)."""
    return np.bincount(g[sel], weights=v[sel], minlength=G) / np.maximum(np.bincount(g[sel], minlength=G), 1)


def _geometry(frame: Frame, poses: np.ndarray, params: AnalyticParams) -> _Geometry:
    G = len(poses)
    local = hand_frame_points(poses, frame.points)                              # (G, N, 3)
    # a fitted box's faces are measured planes, not a silhouette: less margin (`box_object_margin`)
    m = params.object_margin if frame.box is None else params.box_object_margin
    corr = params.approach_corridor
    # collisions on the full (G, N) grid, then everything else on the few points that lie
    # between the fingers (sparse)
    box = gr.closing_region(gr.MAX_WIDTH)
    inside_grid = _in_box(local, box.center, box.half_extents)
    hit = swept_gripper_mask(local, gr.MAX_WIDTH, m, corr) & ~inside_grid
    collide = hit.sum(axis=1) > params.object_collision_tolerance
    if params.object_core_tolerance is not None:
        # the few hits again without the margin (sparse): seen points inside the gripper itself
        hg, hn = np.nonzero(hit & frame.observed)
        core = swept_gripper_mask(local[hg, hn][None], gr.MAX_WIDTH, 0.0, corr)[0]
        collide |= np.bincount(hg[core], minlength=G) > params.object_core_tolerance
    gi, ni = np.nonzero(inside_grid)
    pts = local[gi, ni]                                              # (S, 3)
    inside_all = np.ones(len(gi), bool)
    ly = pts[:, 1]
    w_lo, w_hi = group_min_max(gi, ly, G)
    # what the fingers hold must have been seen: mirrored points only block and widen
    ins = inside_all & frame.observed[ni]
    g_in = gi[ins]
    n_in = np.bincount(g_in, minlength=G)
    ymin, ymax = group_min_max(g_in, ly[ins], G)
    has = n_in > 0
    cnt = np.maximum(n_in, 1)
    xc = np.bincount(g_in, weights=pts[ins, 0], minlength=G) / cnt
    zc = np.bincount(g_in, weights=pts[ins, 2], minlength=G) / cnt
    yc = np.where(has, 0.5 * (np.where(has, ymin, 0.0) + np.where(has, ymax, 0.0)), 0.0)
    if frame.back_measured:
        # centred on the whole extent between the pads, the box's or slab's back included:
        # closing along an axis that points away from the camera, the seen face lies at one pad
        # only (3-3.5 cm off centre across a 6.5 cm cereal box), and the seen points alone
        # scored such pinches about 0 (the cereal box held flat was handed over on one scored
        # 0.000). A mirrored back is a guess: there the seen points decide.
        span = has & np.isfinite(w_lo) & np.isfinite(w_hi)
        yc = np.where(span, 0.5 * (np.where(span, w_lo, 0.0) + np.where(span, w_hi, 0.0)), yc)
    width = np.where(has & np.isfinite(w_lo), w_hi - w_lo, 0.0)
    ny = np.abs(np.einsum("si,si->s", frame.normals[ni[ins]], poses[g_in, :3, 1]))
    lo = ly[ins] < ymin[g_in] + 0.004
    hi = ly[ins] > ymax[g_in] - 0.004
    a_lo, a_hi = _group_mean(g_in, ny, lo, G), _group_mean(g_in, ny, hi, G)
    # the slope at each end of the full extent (observed or mirrored)
    nz = np.einsum("si,si->s", frame.normals[ni], poses[gi, :3, 2])
    e_lo, e_hi = ly < w_lo[gi] + 0.003, ly > w_hi[gi] - 0.003
    z_lo, z_hi = _group_mean(gi, nz, e_lo, G), _group_mean(gi, nz, e_hi, G)
    expel = 0.5 * (np.clip(-z_lo, 0.0, 1.0) + np.clip(-z_hi, 0.0, 1.0))
    expel = np.where(width >= params.expel_min_width, expel, 0.0)
    return _Geometry(collide, n_in, width, xc, yc, zc, 0.5 * (a_lo + a_hi), expel, local)


def _width_needed(frame: Frame, poses: np.ndarray, g: _Geometry, params: AnalyticParams) -> np.ndarray:
    """(G,) the opening a grasp needs: the measured width, plus `unseen_width_margin` in
    proportion to how much the closing axis looks along the camera's view (that extent is
    partly the mirrored guess). A sheet has no guessed back, and a box seen on two faces has
    every extent measured (each seen face spans two of its axes)."""
    if params.viewpoint is None or frame.sheet or frame.box is not None or not params.unseen_width_margin:
        return g.width
    view = _unit(frame.centroid - np.asarray(params.viewpoint, float))
    return g.width + params.unseen_width_margin * np.abs(poses[:, :3, 1] @ view)


def score(frame: Frame, poses: np.ndarray, params: AnalyticParams) -> tuple[np.ndarray, np.ndarray]:
    """f(g) in [0, 1] for each pose on this frame's object cloud (0 = collides or holds nothing),
    and the width the gripper would close to. Hand collisions are not scored here
    (`hand_collision` is the separate filter the paper applies after refinement)."""
    G = len(poses)
    if not G or not len(frame.points):
        return np.zeros(G), np.zeros(G)
    g = _geometry(frame, poses, params)
    fill = 1.0 - np.exp(-g.n_in / 15.0)
    centring = (np.exp(-((g.yc / 0.012) ** 2)) * np.exp(-((g.xc / 0.006) ** 2))
                * np.exp(-(((g.zc - params.contact_depth) / 0.015) ** 2)))
    pref = 0.5 + 0.25 * (1.0 + poses[:, :3, 2] @ frame.preferred_approach)
    # room between the object and each open finger: depth noise and a slightly wrong guess of
    # the unseen back make a grasp that fills the opening collide
    need = _width_needed(frame, poses, g, params)
    room = np.clip((gr.MAX_WIDTH - need - 0.004) / 0.016, 0.0, 1.0)
    s = (0.2 + 0.8 * g.antipodal) * fill * centring * pref * (0.3 + 0.7 * room)
    if frame.box is not None:
        s = s * box_alignment(frame.box, poses[:, :3, 1], params)
    elif params.turn_deg:
        s = s * turn_factor(turn_gain(frame, poses, params, g.local), params)
    if params.expel_deg_full:
        s = s * expel_factor(g.expel, params)
    if params.narrow_preference:
        s = s * (1.0 - params.narrow_preference * np.clip(g.width / gr.MAX_WIDTH, 0.0, 1.0))
    ok = (~g.collide) & (g.n_in >= params.min_points_in_region) & (need < gr.MAX_WIDTH - 0.004)
    return np.where(ok, s, 0.0), np.clip(g.width, 0.0, gr.MAX_WIDTH)


def object_gate(frame: Frame, poses: np.ndarray, params: AnalyticParams) -> tuple[np.ndarray, np.ndarray]:
    """(G,) 1.0 where the open gripper (and its approach) is free of object points and object
    points lie between the fingers within the opening, else 0.0; and the closing widths. The
    geometric part of `score`, used to gate a learned evaluator."""
    G = len(poses)
    if not G or not len(frame.points):
        return np.zeros(G), np.zeros(G)
    g = _geometry(frame, poses, params)
    need = _width_needed(frame, poses, g, params)
    ok = (~g.collide) & (g.n_in >= params.min_points_in_region) & (need < gr.MAX_WIDTH - 0.004)
    return ok.astype(np.float64), np.clip(g.width, 0.0, gr.MAX_WIDTH)


def sample(frame: Frame, n: int, rng: np.random.Generator, params: AnalyticParams,
           rounds: int = 3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Up to n hand-free grasps with positive score, best first."""
    keep_p, keep_s, keep_w = [], [], []
    total = 0
    for _ in range(rounds):
        cand = candidate_poses(frame, rng, params)
        if not len(cand):
            break
        s, w = score(frame, cand, params)
        good = s > 0
        good[good] &= ~blocked(frame, cand[good], params)
        keep_p.append(cand[good]); keep_s.append(s[good]); keep_w.append(w[good])
        total += int(good.sum())
        if total >= n:
            break
    if not total:
        return np.zeros((0, 4, 4)), np.zeros(0), np.zeros(0)
    p, s, w = np.concatenate(keep_p), np.concatenate(keep_s), np.concatenate(keep_w)
    order = np.argsort(-s)[:n]
    return p[order], s[order], w[order]
