"""Pinch stability: score factors for two-finger pinches that hold while the giver holds the
object but not once it lets go, and the hand-frame helpers they share with `analytic`.

Where it sits: `analytic.score` multiplies a grasp's geometric score by these factors
(`turn_factor` of `turn_gain` for a pinch across a corner or a diagonal, `expel_factor` of
`_Geometry.expel` for a pinch whose contacts slope back toward the palm); a fitted box uses
`boxes.box_alignment` instead of `turn_gain`. All functions take batches of grasp poses (G, 4, 4)
in the hand frame of common/robot/gripper.py and return (G,) arrays.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from common.robot import gripper as gr

if TYPE_CHECKING:
    from services.grasping.analytic import AnalyticParams, Frame


def hand_frame_points(poses: np.ndarray, points: np.ndarray) -> np.ndarray:
    """points (N, 3) in base -> (G, N, 3) float32 in each grasp's hand frame."""
    R = poses[:, :3, :3].astype(np.float32)
    t = poses[:, :3, 3].astype(np.float32)
    # (P - t) R = P R - t R: one batched matmul over a shared point set
    return np.matmul(points.astype(np.float32), R) - np.einsum("gj,gjk->gk", t, R)[:, None, :]


def group_min_max(g: np.ndarray, v: np.ndarray, G: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-group min and max of v for sorted group ids g (np.nonzero's row order)."""
    lo, hi = np.full(G, np.inf), np.full(G, -np.inf)
    if len(g):
        starts = np.flatnonzero(np.r_[True, g[1:] != g[:-1]])
        lo[g[starts]] = np.minimum.reduceat(v, starts)
        hi[g[starts]] = np.maximum.reduceat(v, starts)
    return lo, hi


def turn_gain(frame: Frame, poses: np.ndarray, params: AnalyticParams,
              local: np.ndarray | None = None) -> np.ndarray:
    """(G,) how much narrower (m) the object is across the pads with the closing axis turned
    about the approach by one of `turn_deg`, than as the grasp closes (0 where no turn helps).

    The pads' strip (the closing region's x extent, its depth along z) turns with the fingers;
    across it the extent of the seen points is taken (the mirrored back is a guess, and a
    turned strip reaches other parts of it). A stable two-finger pinch closes along a
    direction of locally least width; one that spans a corner or a diagonal does not."""
    G = len(poses)
    if not G or not frame.observed.any() or not params.turn_deg:
        return np.zeros(G)
    box = gr.closing_region(gr.MAX_WIDTH)
    hx, hy, hz = (float(v) for v in box.half_extents)
    reach = hx + hy * float(np.sin(np.radians(max(abs(a) for a in params.turn_deg))))
    if local is None:  # (G, N, 3) frame.points in each grasp's hand frame (`score` has them)
        local = hand_frame_points(poses, frame.points)
    near = ((np.abs(local[..., 2] - box.center[2]) <= hz) & (np.abs(local[..., 0]) <= reach)
            & (np.abs(local[..., 1]) <= hy + reach) & frame.observed[None, :])
    gi, ni = np.nonzero(near)
    pts = local[gi, ni]

    def across(deg: float) -> np.ndarray:
        c, s_ = np.cos(np.radians(deg)), np.sin(np.radians(deg))
        xr = c * pts[:, 0] + s_ * pts[:, 1]
        yr = -s_ * pts[:, 0] + c * pts[:, 1]
        strip = (np.abs(xr) <= hx) & (np.abs(yr) <= hy)
        lo, hi = group_min_max(gi[strip], yr[strip], G)
        n = np.bincount(gi[strip], minlength=G)
        return np.where(n >= params.min_points_in_region, hi - lo, np.nan)

    now = across(0.0)
    turned = np.stack([across(d) for d in params.turn_deg])
    best = np.where(np.isnan(turned), np.inf, turned).min(axis=0)
    gain = np.where(np.isfinite(now) & np.isfinite(best), now - best, 0.0)
    return np.clip(gain, 0.0, None)


def _ramp(gain: np.ndarray, tol: float, full: float, floor: float) -> np.ndarray:
    """1 up to `tol`, falling linearly to `floor` at `full` and beyond."""
    u = np.clip((np.asarray(gain) - tol) / max(full - tol, 1e-9), 0.0, 1.0)
    return 1.0 - (1.0 - floor) * u


def turn_factor(gain: np.ndarray, params: AnalyticParams) -> np.ndarray:
    """Score factor of `turn_gain`: 1 up to `turn_gain_tol`, `turn_floor` from `turn_gain_full`."""
    return _ramp(gain, params.turn_gain_tol, params.turn_gain_full, params.turn_floor)


def expel_factor(expel: np.ndarray, params: AnalyticParams) -> np.ndarray:
    """Score factor of `_Geometry.expel`: 1 up to `expel_deg_tol`, `expel_floor` from `expel_deg_full`."""
    return _ramp(expel, np.sin(np.radians(params.expel_deg_tol)), np.sin(np.radians(params.expel_deg_full)),
                 params.expel_floor)
