"""The unseen back of a partial object cloud: what lies behind the surface the camera sees.

Where it sits: `analytic.prepare_frame` completes each cloud before grasps are sampled and
scored, choosing one of: nothing (a sheet: `is_sheet`, or a folded cloth: `is_draped_sheet`; its
back is right behind it), a slab (one flat face with the giver's palm far behind it:
`solid_behind_face`, `slab_back`), a fitted box's unseen faces (`boxes.box_back`), or else the
mirror of the seen surface (`complete_back`).
Mirrored and slab points block the gripper and widen a pinch; what the fingers hold must have
been seen (`analytic._geometry`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial import cKDTree

if TYPE_CHECKING:
    from services.grasping.analytic import AnalyticParams


def complete_back(points: np.ndarray, normals: np.ndarray, viewpoint: np.ndarray,
                  percentile: float = 99.5) -> tuple[np.ndarray, np.ndarray]:
    """The unseen back of the object, guessed by mirroring the visible points through the plane
    normal to the viewing direction at the depth of the deepest visible points (the silhouette
    of a convex object lies there). Conservative for collision checks, and it gives the
    antipodal partners a single view never sees."""
    v = points.mean(axis=0) - viewpoint
    v = v / max(float(np.linalg.norm(v)), 1e-12)
    depth = (points - viewpoint) @ v
    plane = np.percentile(depth, percentile)
    front = depth < plane - 0.003
    mirrored = points[front] + (2.0 * (plane - depth[front]))[:, None] * v
    m_normals = normals[front] - 2.0 * (normals[front] @ v)[:, None] * v
    return mirrored, m_normals


def _spread(points: np.ndarray) -> np.ndarray:
    """The RMS extents of the points along their three principal axes, largest first."""
    return np.linalg.svd(points - points.mean(axis=0), compute_uv=False) / np.sqrt(len(points))


def is_sheet(points: np.ndarray, params: AnalyticParams) -> bool:
    """True when the points lie on a thin, wide surface (see AnalyticParams.sheet_thickness)."""
    if len(points) < 10:
        return False
    sv = _spread(points)
    return bool(sv[2] < params.sheet_thickness and sv[2] < params.sheet_ratio * sv[1])


def is_draped_sheet(points: np.ndarray, params: AnalyticParams, k: int = 20) -> bool:
    """True when the points lie on a wide surface that is folded or bent but flat wherever one
    looks closely: a cloth hanging from the hand (see AnalyticParams.draped_min_extent). The
    local test (a plane fitted to each point's `k` nearest neighbours) runs only when the global
    extents pass, so it costs nothing on most clouds."""
    if params.draped_min_extent <= 0 or len(points) <= k:
        return False
    sv = _spread(points)
    if sv[1] < params.draped_min_extent or sv[2] > params.draped_thickness or sv[2] > params.draped_ratio * sv[1]:
        return False
    _, idx = cKDTree(points).query(points, k=k)
    nb = points[idx] - points[idx].mean(axis=1, keepdims=True)
    smallest = np.linalg.eigvalsh(np.einsum("nki,nkj->nij", nb, nb) / k)[:, 0]
    return bool(np.median(np.sqrt(np.maximum(smallest, 0.0))) <= params.draped_local_rms)


def solid_behind_face(points: np.ndarray, palm_T: np.ndarray | None, viewpoint: np.ndarray,
                      params: AnalyticParams) -> tuple[np.ndarray, float] | None:
    """(n, depth) when the seen surface is one flat face (`solid_flat_share`) and the giver's palm
    lies more than `solid_palm_depth` behind its plane: the face is the front of a solid whose
    back lies `depth` behind the points along -n (n: the face's unit normal, toward the camera).
    None when it is not flat, the palm is near (a sheet), or no palm is tracked."""
    if palm_T is None or len(points) < 10:
        return None
    c = points.mean(axis=0)
    n = np.linalg.svd(points - c, full_matrices=False)[2][2]
    if n @ (np.asarray(viewpoint, float) - c) < 0:
        n = -n
    d = (points - c) @ n
    plane = float(np.median(d))
    if np.mean(np.abs(d - plane) < params.solid_flat_tol) < params.solid_flat_share:
        return None
    behind = plane - float((np.asarray(palm_T, float)[:3, 3] - c) @ n)
    if behind <= params.solid_palm_depth:
        return None
    return n, behind - params.solid_palm_skin


def slab_back(points: np.ndarray, n: np.ndarray, depth: float) -> tuple[np.ndarray, np.ndarray]:
    """The back of `solid_behind_face`'s solid: the seen face moved `depth` back along -n, its
    normals -n (the slab's points and normals, like `complete_back`'s)."""
    return points - depth * np.asarray(n, float), np.broadcast_to(-np.asarray(n, float), points.shape).copy()
