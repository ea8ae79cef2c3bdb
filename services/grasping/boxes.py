"""Boxes in a partial cloud: the fit, the unseen faces, the pinches across them, the wedge test.

Where it sits: `analytic.prepare_frame` calls `fit_box` on each cloud's seen points; a fitted
box replaces the mirrored back (`backs.complete_back`) with its unseen faces (`box_back`),
gives the seen points their face's normal (`snap_normals`), adds candidates
(`box_pinches`, from `analytic.candidate_poses`) and weighs every grasp's score by how well its
closing axis lies along a box axis (`box_alignment`, in `analytic.score`). The thresholds are
AnalyticParams' ``box_*`` fields. Why: a box seen across a corner shows two faces, each
spanning two of its three axes, so the whole box is known; mirroring it doubled its depth
along the view, and grasps across its edges (wedges) turned out of the pads at release.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from common.robot import gripper as gr

if TYPE_CHECKING:
    from services.grasping.analytic import AnalyticParams


@dataclass(frozen=True)
class Box:
    """A box fitted to a partial cloud (`fit_box`): axes R (columns, base frame) and the extent
    lo..hi of the object along each, in coordinates (p - origin) @ R."""

    R: np.ndarray        # (3, 3) orthonormal columns: the box's face normals
    origin: np.ndarray   # (3,)
    lo: np.ndarray       # (3,)
    hi: np.ndarray       # (3,)
    faces: int           # distinct face directions seen (2 or 3)

    def local(self, points: np.ndarray) -> np.ndarray:
        return (points - self.origin) @ self.R


def _dominant_direction(normals: np.ndarray, cos_tol: float, rng: np.random.Generator,
                        trials: int = 48) -> tuple[np.ndarray, np.ndarray]:
    """The unit direction most normals lie within acos(cos_tol) of (tried at a few of the
    normals themselves), refined as their mean, and the mask of those normals."""
    cand = normals[rng.choice(len(normals), min(trials, len(normals)), replace=False)]
    counts = ((normals @ cand.T) > cos_tol).sum(axis=0)
    best = cand[int(np.argmax(counts))]
    inl = normals @ best > cos_tol
    d = normals[inl].mean(axis=0)
    d /= max(float(np.linalg.norm(d)), 1e-12)
    return d, normals @ d > cos_tol


def fit_box(points: np.ndarray, normals: np.ndarray, params: AnalyticParams) -> Box | None:
    """A box that explains the seen surface, or None. Seen from one camera, a box shows one to
    three faces; their normals fall into as many tight clusters at right angles. With at least
    two faces seen, the seen points span all three of the box's extents, so the whole box is
    known, where mirroring the seen surface (`backs.complete_back`) would double its depth along the
    view when it is seen across a corner. Accepted when `box_near` of the points lie within
    `box_face_tol` of a face of the fitted box and `box_agree` have their normal near that
    face's."""
    n = len(points)
    if n < 60:
        return None
    # its own fixed generator: the same cloud gives the same box, and the caller's random
    # stream (the grasp samples) does not depend on whether a box was tried
    rng = np.random.default_rng(0)
    cos_tol = np.cos(np.radians(params.box_normal_deg))
    n1, in1 = _dominant_direction(normals, cos_tol, rng)
    if in1.mean() < params.box_min_face:
        return None
    perp = np.abs(normals @ n1) < np.sin(np.radians(params.box_normal_deg))
    if perp.sum() < params.box_min_face * n:
        return None
    n2, in2 = _dominant_direction(normals[perp], cos_tol, rng)
    n2 = n2 - (n2 @ n1) * n1
    n2 /= max(float(np.linalg.norm(n2)), 1e-12)
    if (np.abs(normals @ n2) > cos_tol).mean() < params.box_min_face:
        return None
    R = np.stack([n1, n2, np.cross(n1, n2)], axis=1)
    origin = points.mean(axis=0)
    loc = (points - origin) @ R
    # the extents from the points that lie within the bulk's box: a few hand points labelled
    # object on the box's far side (seen: the giver's fingers) would make it 2-3 cm thicker
    lo, hi = np.percentile(loc, 2.0, axis=0), np.percentile(loc, 98.0, axis=0)
    grow = params.box_face_tol + 0.03 * (hi - lo)  # what the 2% trimmed off a uniform face, and noise
    bulk = np.all((loc >= lo - grow) & (loc <= hi + grow), axis=1)
    lo, hi = np.percentile(loc[bulk], 0.5, axis=0), np.percentile(loc[bulk], 99.5, axis=0)
    # a seen face's plane is the median of its points: the extreme percentile sits a couple
    # of noise sigmas (along the camera ray) outside it
    for k in range(3):
        on_face = np.abs(normals @ R[:, k]) > cos_tol
        if on_face.mean() >= params.box_min_face:
            m = np.median(loc[on_face, k])
            if abs(m - lo[k]) < abs(m - hi[k]):
                lo[k] = m
            else:
                hi[k] = m
    # distance to the nearest face plane (within the box), and whether the normal agrees
    d_face = np.minimum(np.abs(loc - lo), np.abs(loc - hi))          # (N, 3)
    k = np.argmin(d_face, axis=1)
    near = d_face[np.arange(n), k] < params.box_face_tol
    agree = np.abs(np.einsum("ni,ni->n", normals, R[:, k].T)) > cos_tol
    # a cylinder's seen half lies near its bounding box's faces too where it is thin, but its
    # normals turn steadily; a box's agree with its faces except within a few millimetres of
    # its edges (where the PCA normals bend, a large share on a thin box)
    if near.mean() < params.box_near or agree.mean() < params.box_agree:
        return None
    if np.any(hi - lo < 0.005):
        return None
    faces = 2 + int((np.abs(normals @ R[:, 2]) > cos_tol).mean() >= params.box_min_face)
    return Box(R, origin, lo, hi, faces)


def box_back(box: Box, viewpoint: np.ndarray, n_points: int) -> tuple[np.ndarray, np.ndarray]:
    """Points and outward normals on the faces of `box` that look away from the viewpoint (the
    unseen ones), about n_points in all, spread evenly over their area."""
    size = box.hi - box.lo
    centre = 0.5 * (box.lo + box.hi)
    faces = []
    for k in range(3):
        for side in (-1.0, 1.0):
            normal = side * box.R[:, k]
            at = centre.copy()
            at[k] = box.hi[k] if side > 0 else box.lo[k]
            fc = box.origin + box.R @ at
            if normal @ (fc - viewpoint) > 0:
                u, w = [j for j in range(3) if j != k]
                faces.append((k, at[k], u, w, normal, size[u] * size[w]))
    if not faces:
        return np.zeros((0, 3)), np.zeros((0, 3))
    area = sum(f[5] for f in faces)
    spacing = max(np.sqrt(area / max(n_points, 1)), 0.003)
    pts, nrm = [], []
    for k, at_k, u, w, normal, _ in faces:
        gu = np.arange(box.lo[u] + spacing / 2, box.hi[u], spacing)
        gw = np.arange(box.lo[w] + spacing / 2, box.hi[w], spacing)
        uu, ww = np.meshgrid(gu, gw, indexing="ij")
        loc = np.zeros((uu.size, 3))
        loc[:, k], loc[:, u], loc[:, w] = at_k, uu.ravel(), ww.ravel()
        pts.append(box.origin + loc @ box.R.T)
        nrm.append(np.tile(normal, (len(loc), 1)))
    return np.concatenate(pts), np.concatenate(nrm)


def snap_normals(box: Box, points: np.ndarray, normals: np.ndarray, params: AnalyticParams) -> np.ndarray:
    """Normals of the seen points replaced by their box face's where the point lies on it: a
    PCA normal at a box's edge bends toward the neighbouring face, the face's is exact."""
    loc = box.local(points)
    d_lo, d_hi = np.abs(loc - box.lo), np.abs(loc - box.hi)
    d_face = np.minimum(d_lo, d_hi)
    k = np.argmin(d_face, axis=1)
    idx = np.arange(len(points))
    on = d_face[idx, k] < params.box_face_tol
    side = np.where(d_hi[idx, k] < d_lo[idx, k], 1.0, -1.0)
    out = normals.copy()
    out[on] = (side[:, None] * box.R[:, k].T)[on]
    return out


def box_alignment(box: Box, axes: np.ndarray, params: AnalyticParams) -> np.ndarray:
    """(G,) in [box_wedge_floor, 1]: 1 where the closing axis lies within box_aligned_deg of a
    box axis (the pads press on two parallel faces), falling to the floor at box_wedge_deg. A
    pinch across an edge or a corner is a wedge: both faces meet the closing axis at an angle
    and the squeeze pushes the box out of the pads (seen: the cereal box across a corner turned
    out of the pads as soon as the giver let go)."""
    align = np.clip(np.abs(axes @ box.R).max(axis=1), 0.0, 1.0)
    angle = np.degrees(np.arccos(align))
    t = np.clip((angle - params.box_aligned_deg) / (params.box_wedge_deg - params.box_aligned_deg), 0.0, 1.0)
    return 1.0 - (1.0 - params.box_wedge_floor) * t


def box_pinches(box: Box, rng: np.random.Generator, params: AnalyticParams) -> np.ndarray:
    """Hand poses (E, 4, 4) across a fitted box: the closing axis along a box axis
    short enough to fit the opening, the approach from one of the four side faces around that
    axis (tilted a little at random in the plane of the pinch), the face `box_grasp_depth` deep
    into the fingers. Antipodal pairs on a box mostly pick centres in the middle of its faces,
    where the palm would be inside the box: the graspable pinches are along its edges."""
    if not params.box_samples:
        return np.zeros((0, 4, 4))
    size = box.hi - box.lo
    mid = 0.5 * (box.lo + box.hi)
    out = []
    axes = [k for k in range(3) if size[k] < gr.MAX_WIDTH - 0.006]
    per = max(params.box_samples // max(4 * len(axes), 1), 1)
    for k in axes:
        for u in (j for j in range(3) if j != k):
            w = 3 - k - u
            margin = min(gr.FINGER_WIDTH / 2 + 0.004, size[w] / 2)
            for side in (-1.0, 1.0):
                e = np.tile(mid, (per, 1))
                e[:, u] = box.hi[u] if side > 0 else box.lo[u]
                e[:, w] = box.lo[w] + margin + rng.uniform(0.0, 1.0, per) * max(size[w] - 2 * margin, 0.0)
                inward = -side * box.R[:, u]
                tilt = rng.uniform(-params.box_tilt, params.box_tilt, per)
                z = np.cos(tilt)[:, None] * inward + np.sin(tilt)[:, None] * box.R[:, w]
                y = np.tile(box.R[:, k] * rng.choice([-1.0, 1.0]), (per, 1))
                depth = rng.uniform(*params.box_grasp_depth, per)
                T = np.zeros((per, 4, 4))
                T[:, :3, 0], T[:, :3, 1], T[:, :3, 2] = np.cross(y, z), y, z
                T[:, :3, 3] = box.origin + e @ box.R.T - depth[:, None] * z
                T[:, 3, 3] = 1.0
                out.append(T)
    return np.concatenate(out) if out else np.zeros((0, 4, 4))
