"""Hand segmenters: the ROI of a frame in, a boolean hand mask of the ROI out.

`pipeline.py` labels each cropped point hand or object by the mask at its pixel (the paper's
step (d) -> (e)). Three segmenters behind one interface, chosen by ``segmenter`` in the config:

- `NetSegmenter` (``net``): the trained FCN of `net.py` on the ROI resized to a fixed square
  (160x160), so its cost does not depend on the camera resolution. The default when a
  checkpoint is present, as `UnionSegmenter`: the net's mask, gated to the skeleton's
  neighbourhood, OR the skeleton's capsules, less the object surface the capsules take.
- `DepthSegmenter` (``depth``): a non-learned FALLBACK. Points within a few centimetres of the
  tracked hand skeleton (forearm -> wrist -> palm -> hand tip, palm -> thumb) are hand. It needs
  no training and errs on the safe side (object points near the fingers become hand, so fewer
  grasps, not grasps into fingers), but it is only as good as the body tracker's keypoints.
- `ColorSegmenter` (``color``): a non-learned FALLBACK. Skin-coloured pixels (YCrCb box) that are
  also near the tracked skeleton. Fails for gloves, sleeves and skin-coloured objects.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial import cKDTree

from common.errors import ConfigError
from services.perception.cloud import CameraModel, Roi

SKELETON = (("wrist", "palm"), ("palm", "hand_tip"), ("palm", "thumb"), ("wrist", "thumb"))


@dataclass(frozen=True)
class SegInput:
    """What a segmenter sees of one frame: the ROI's colour and depth, and the keypoints."""

    color: np.ndarray  # (h, w, 3) uint8 RGB of the ROI
    depth_m: np.ndarray  # (h, w) float32 metres, 0 = none
    roi: Roi
    cam: CameraModel
    keypoints: dict[str, np.ndarray]  # camera frame; at least "palm"


class Segmenter(ABC):
    name: str = "?"

    @abstractmethod
    def mask(self, inp: SegInput) -> np.ndarray:
        """(h, w) bool hand mask of the ROI."""


def _valid_points(inp: SegInput) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rows, cols, (N, 3) camera-frame points) of the ROI cells with depth."""
    rows, cols = np.nonzero(inp.depth_m > 0)
    z = inp.depth_m[rows, cols]
    r, cam = inp.roi, inp.cam
    x = (cols * r.step + r.x0 - cam.cx).astype(np.float32) * z / np.float32(cam.fx)
    y = (rows * r.step + r.y0 - cam.cy).astype(np.float32) * z / np.float32(cam.fy)
    return rows, cols, np.stack([x, y, z], axis=1)


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    t = np.clip(((p - a) @ ab) / max(float(ab @ ab), 1e-12), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[..., None] * ab), axis=-1)


def skeleton_distance(points: np.ndarray, kp: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Distances of (..., 3) points to the palm and to the finger segments of the skeleton."""
    palm = np.asarray(kp["palm"], dtype=np.float32)
    d_palm = np.linalg.norm(points - palm, axis=-1)
    d_seg = np.full(points.shape[:-1], np.inf, dtype=np.float32)
    for a, b in SKELETON:
        if a in kp and b in kp:
            d_seg = np.minimum(d_seg, _segment_distance(points, np.asarray(kp[a], np.float32), np.asarray(kp[b], np.float32)))
    return d_palm, d_seg


def in_forearm(points: np.ndarray, kp: dict[str, np.ndarray], length_m: float, wrist_radius_m: float,
               far_radius_m: float, elbow_radius_m: float | None = None) -> np.ndarray:
    """(...,) bool: points inside the forearm, a truncated cone from the wrist back along the
    palm-to-wrist axis for ``length_m``, its radius growing from ``wrist_radius_m`` to
    ``far_radius_m`` (the axis is extrapolated from two noisy keypoints 6 cm apart, so its error
    grows with the distance from the wrist). Where the tracker gives the elbow (at least 10 cm
    behind the wrist) and ``elbow_radius_m`` is set, the axis runs from the wrist to the elbow
    instead, known to a few degrees, and the cone widens only to ``elbow_radius_m``.

    The cone is cut flat at the wrist, with no rounded cap: the object is held in front of the
    wrist, and a ball there as wide as a sleeve took a third of a cereal box's points (seen in
    the sim); the hand in front of the wrist is the palm's and fingers' business."""
    out = np.zeros(points.shape[:-1], dtype=bool)
    if "wrist" not in kp or length_m <= 0:
        return out
    w = np.asarray(kp["wrist"], np.float32)
    axis = w - np.asarray(kp["palm"], np.float32)
    if elbow_radius_m is not None and "elbow" in kp:
        along = np.asarray(kp["elbow"], np.float32) - w
        if float(np.linalg.norm(along)) >= 0.10:
            axis, far_radius_m = along, elbow_radius_m
    n = float(np.linalg.norm(axis))
    if n < 1e-6:
        return out
    axis = axis / n
    rel = points - w
    t = rel @ axis
    radial = np.linalg.norm(rel - t[..., None] * axis, axis=-1)
    radius = wrist_radius_m + (far_radius_m - wrist_radius_m) * np.clip(t / length_m, 0.0, 1.0)
    return (t >= 0.0) & (t <= length_m) & (radial <= radius)


class DepthSegmenter(Segmenter):
    """Fallback: hand = within ``finger_radius_m`` of the finger segments, ``palm_radius_m`` of
    the palm, or inside the forearm cone (`in_forearm`)."""

    name = "depth"

    def __init__(self, finger_radius_m: float = 0.045, palm_radius_m: float = 0.06, forearm_m: float = 0.25,
                 forearm_wrist_radius_m: float = 0.05, forearm_radius_m: float = 0.12,
                 forearm_elbow_radius_m: float | None = None) -> None:
        self.finger_radius_m = finger_radius_m
        self.palm_radius_m = palm_radius_m
        self.forearm_m = forearm_m
        self.forearm_wrist_radius_m = forearm_wrist_radius_m
        self.forearm_radius_m = forearm_radius_m
        self.forearm_elbow_radius_m = forearm_elbow_radius_m

    def mask(self, inp: SegInput) -> np.ndarray:
        rows, cols, pts = _valid_points(inp)
        d_palm, d_seg = skeleton_distance(pts, inp.keypoints)
        arm = in_forearm(pts, inp.keypoints, self.forearm_m, self.forearm_wrist_radius_m, self.forearm_radius_m,
                         self.forearm_elbow_radius_m)
        out = np.zeros(inp.depth_m.shape, dtype=bool)
        out[rows, cols] = (d_palm <= self.palm_radius_m) | (d_seg <= self.finger_radius_m) | arm
        return out


class ColorSegmenter(Segmenter):
    """Fallback: skin-coloured pixels (YCrCb box) within a loose radius of the hand skeleton."""

    name = "color"

    def __init__(self, cr=(135, 180), cb=(85, 135), y_min: int = 40, near_m: float = 0.08, forearm_m: float = 0.25) -> None:
        self.lo = np.array([y_min, cr[0], cb[0]], dtype=np.uint8)
        self.hi = np.array([255, cr[1], cb[1]], dtype=np.uint8)
        self.near_m = near_m
        self.forearm_m = forearm_m

    def mask(self, inp: SegInput) -> np.ndarray:
        ycc = cv2.cvtColor(np.ascontiguousarray(inp.color), cv2.COLOR_RGB2YCrCb)
        skin = cv2.inRange(ycc, self.lo, self.hi) > 0
        skin = cv2.morphologyEx(skin.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8)) > 0
        rows, cols, pts = _valid_points(inp)
        d_palm, d_seg = skeleton_distance(pts, inp.keypoints)
        arm = in_forearm(pts, inp.keypoints, self.forearm_m, self.near_m, self.near_m)
        near = np.zeros(inp.depth_m.shape, dtype=bool)
        near[rows, cols] = (np.minimum(d_palm, d_seg) <= self.near_m) | arm
        return skin & near


class NetSegmenter(Segmenter):
    """The trained FCN on the ROI resized to its fixed square input."""

    name = "net"

    def __init__(self, checkpoint: Path, device: str = "auto", threshold: float = 0.5, threads: int = 1) -> None:
        import torch  # torch only where the net is used: the fallbacks run without it

        from services.perception.net import fold_batchnorm, load_checkpoint, resolve_device

        self._torch = torch
        if threads and torch.get_num_threads() != threads:
            torch.set_num_threads(threads)
        self.device = resolve_device(device)
        model, meta = load_checkpoint(checkpoint, self.device)
        self.model = fold_batchnorm(model)
        self.arch = meta["arch"]
        self.size = meta["input_size"]
        self.logit_threshold = float(np.log(threshold / (1.0 - threshold)))
        self.info = meta["info"]

    def logits(self, images: np.ndarray) -> np.ndarray:
        """(B, S, S, 3) uint8 at the input size -> (B, S, S) float32 logits."""
        torch = self._torch
        x = torch.from_numpy(np.ascontiguousarray(images)).to(self.device).permute(0, 3, 1, 2).float()
        with torch.inference_mode():
            y = self.model(x)[:, 0]
        return y.float().cpu().numpy()

    def mask(self, inp: SegInput) -> np.ndarray:
        h, w = inp.color.shape[:2]
        img = cv2.resize(np.ascontiguousarray(inp.color), (self.size, self.size), interpolation=cv2.INTER_AREA)
        logit = self.logits(img[None])[0]
        # Resize logits, not the binary mask: a smoother boundary at the ROI's resolution.
        full = cv2.resize(logit, (w, h), interpolation=cv2.INTER_LINEAR)
        return full > self.logit_threshold


def on_object_surface(candidates: np.ndarray, others: np.ndarray, radius_m: float, k: int, tol_m: float,
                      max_rms_m: float, passes: int = 1) -> np.ndarray:
    """(N,) bool: the candidate points that continue the surface of the ``others`` around them.

    A candidate counts when its ``k`` nearest ``others`` (all within ``radius_m``) lie on a plane
    (RMS distance under ``max_rms_m``, spread in two directions) and it is within ``tol_m`` of
    that plane. Each pass adds the candidates found to ``others``, so the surface grows in from
    the edge of a candidate region by about ``radius_m`` a pass.

    Where it serves: the skeleton's capsules and forearm cone are as wide as the finger or
    sleeve they stand for, so they also take the object surface under and beside them (a book's
    face under the thumb, a cereal box's side along the sleeve). A finger lies 1-2 cm proud of
    the surface it touches and is not on its plane; the surface itself is.
    """
    cand = np.asarray(candidates, dtype=np.float32).reshape(-1, 3)
    pool = np.asarray(others, dtype=np.float32).reshape(-1, 3)
    found = np.zeros(len(cand), dtype=bool)
    if not len(cand) or len(pool) < k:
        return found
    # only the others that a pass can reach count (the ROI also holds the background behind)
    reach = radius_m * (passes + 1)
    near = np.all((pool >= cand.min(axis=0) - reach) & (pool <= cand.max(axis=0) + reach), axis=1)
    pool = pool[near]
    if len(pool) < k:
        return found
    tree = cKDTree(pool)
    grown = np.zeros((0, 3), dtype=np.float32)  # candidates found so far, a surface of their own
    todo = np.arange(len(cand))
    for _ in range(max(passes, 0)):
        if not len(todo):
            break
        dist, idx = tree.query(cand[todo], k=k, distance_upper_bound=radius_m)
        pts = pool[np.minimum(idx, len(pool) - 1)]
        if len(grown):
            # the nearest k of the others and of the grown surface together (one tree each:
            # rebuilding the others' tree every pass cost more than the rest of the rule)
            d2, i2 = cKDTree(grown).query(cand[todo], k=min(k, len(grown)), distance_upper_bound=radius_m)
            d2, i2 = d2.reshape(len(todo), -1), i2.reshape(len(todo), -1)
            dist = np.concatenate([dist, d2], axis=1)
            pts = np.concatenate([pts, grown[np.minimum(i2, len(grown) - 1)]], axis=1)
            keep = np.argsort(dist, axis=1)[:, :k]
            dist = np.take_along_axis(dist, keep, axis=1)
            pts = np.take_along_axis(pts, keep[:, :, None], axis=1)
        full = np.isfinite(dist).all(axis=1)
        rows = todo[full]
        nb = pts[full]  # (M, k, 3)
        centre = nb.mean(axis=1)
        rel = nb - centre[:, None]
        evals, evecs = np.linalg.eigh(rel.transpose(0, 2, 1) @ rel / k)  # ascending
        flat = (np.sqrt(np.maximum(evals[:, 0], 0.0)) <= max_rms_m) & (evals[:, 1] >= 4.0 * np.maximum(evals[:, 0], 1e-12))
        off = np.abs(np.einsum("mi,mi->m", cand[rows] - centre, evecs[:, :, 0]))
        hit = rows[flat & (off <= tol_m)]
        if not len(hit):
            break
        found[hit] = True
        grown = cand[found]
        # the next pass looks again only where the surface just grew
        rest = np.flatnonzero(~found)
        if not len(rest):
            break
        d_new, _ = cKDTree(cand[hit]).query(cand[rest], k=1, distance_upper_bound=radius_m)
        todo = rest[np.isfinite(d_new)]
    return found


def colour_centres(lab: np.ndarray, k: int, iters: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Deterministic k-means of (N, 3) colours: the centres (k, 3) and the share of N each holds.

    Seeded with the median and then, each in turn, the colour at the 95th percentile of the
    distances to the centres so far (not the farthest: one stray pixel would take a centre);
    a replayed frame gives the same centres."""
    x = np.asarray(lab, dtype=np.float32).reshape(-1, 3)
    c = np.median(x, axis=0)[None]
    q = int(0.95 * (len(x) - 1))
    for _ in range(1, max(k, 1)):
        d = _sq_dist(x, c).min(axis=1)
        c = np.concatenate([c, x[np.argpartition(d, q)[q]][None]])
    for _ in range(iters):
        lbl = np.argmin(_sq_dist(x, c), axis=1)
        count = np.bincount(lbl, minlength=len(c))
        sums = np.stack([np.bincount(lbl, weights=x[:, i], minlength=len(c)) for i in range(3)], axis=1)
        c = np.where(count[:, None] > 0, sums / np.maximum(count, 1)[:, None], c).astype(np.float32)
    lbl = np.argmin(_sq_dist(x, c), axis=1)
    return c, np.bincount(lbl, minlength=len(c)) / max(len(x), 1)


def _sq_dist(x: np.ndarray, c: np.ndarray) -> np.ndarray:
    """(N, K) squared distances of N points to K centres."""
    return (x * x).sum(axis=1)[:, None] - 2.0 * x @ c.T + (c * c).sum(axis=1)[None]


@dataclass(frozen=True)
class ColourRule:
    """Parameters of `off_colour` for `UnionSegmenter` (the defaults are NetConfig's)."""

    clusters: int
    min_share: float
    light_weight: float
    spread: float
    min_dist: float
    min_reference: int
    max_samples: int = 2000

    @classmethod
    def from_config(cls, n) -> "ColourRule":
        """From a `NetConfig`'s ``hand_colour*`` keys."""
        return cls(n.hand_colours, n.hand_colour_min_share, n.hand_colour_light_weight, n.hand_colour_spread,
                   n.hand_colour_min_dist, n.hand_colour_min_reference)


def off_colour(color: np.ndarray, reference: np.ndarray, candidates: np.ndarray, rule: ColourRule) -> np.ndarray:
    """(h, w) bool: the ``candidates`` cells whose colour is none of the hand's own in this frame.

    The hand's colours are those of the ``reference`` cells (where the net and the skeleton's
    capsules both say hand: skin, the sleeve, their lit and shaded sides), as ``rule.clusters``
    k-means centres in CIELAB with lightness weighted by ``rule.light_weight`` (shading changes
    lightness more than hue); centres holding under ``rule.min_share`` of the reference are
    dropped (an object inside the capsules is a small part of them). A candidate is off when it
    lies farther from every centre than ``rule.spread`` times the reference's median distance to
    its centre and ``rule.min_dist``. Fewer than ``rule.min_reference`` reference cells: none is.

    Where it serves: the net, trained on bare hands with pasted objects, calls an object held in
    the fist hand whatever its colour (a cream bottle in a dark hand); the skeleton does not
    reach it, the gate does. Where the object has the hand's colour it finds nothing."""
    off = np.zeros(candidates.shape, dtype=bool)
    n_ref = int(reference.sum())
    if rule.clusters <= 0 or n_ref < rule.min_reference or not candidates.any():
        return off
    lab = cv2.cvtColor(np.ascontiguousarray(color), cv2.COLOR_RGB2LAB).astype(np.float32)
    lab[..., 0] *= rule.light_weight
    ref = lab[reference]
    ref = ref[:: max(1, -(-n_ref // rule.max_samples))]  # every k-th: the k-means' cost stays bounded
    centres, share = colour_centres(ref, rule.clusters)
    centres = centres[share >= rule.min_share]
    spread = float(np.sqrt(np.median(np.maximum(_sq_dist(ref, centres).min(axis=1), 0.0))))
    dist2 = _sq_dist(lab[candidates], centres).min(axis=1)
    off[candidates] = dist2 > max(rule.spread * spread, rule.min_dist) ** 2
    return off


@dataclass(frozen=True)
class SurfaceRule:
    """Parameters of `on_object_surface` for `UnionSegmenter` (the defaults are NetConfig's)."""

    radius_m: float
    k: int
    tol_m: float
    max_rms_m: float
    passes: int
    max_candidates: int

    @classmethod
    def from_config(cls, n) -> "SurfaceRule":
        """From a `NetConfig`'s ``surface_*`` keys."""
        return cls(n.surface_radius_m, n.surface_k, n.surface_tol_m, n.surface_max_rms_m, n.surface_passes,
                   n.surface_max_candidates)


class UnionSegmenter(Segmenter):
    """Hand where either segmenter says hand: the net's mask widened by the skeleton capsules.

    A point wrongly called object is one the robot may try to grasp (a finger); a point wrongly
    called hand only costs grasp candidates. The union trades the second for the first.

    ``gate`` (optional): the first segmenter's hand pixels count only inside the gate's mask
    (a `DepthSegmenter` with wide radii). The net, trained on bare hands, calls skin-coloured
    object surfaces hand (a cereal box's edge); the hand is never far from its skeleton.

    ``surface`` (optional): the cells that only the second segmenter calls hand go back to the
    object where they continue its surface (`on_object_surface`): the capsules are as wide as
    the finger they stand for, and also take what the finger lies on.

    ``colour`` (optional): the first segmenter's hand cells outside the second's (or outside
    ``colour_near``'s, wider capsules) are dropped where their colour is none of the hand's own
    in this frame (`off_colour`): the net calls an object held in the fist hand whatever its
    colour. The wider capsules keep the object's surface next to the fingers hand: the planner's
    clearances were set with it there.

    ``dilate_cells`` (optional, off in the service): the union's hand mask grown by that many
    cells, the grown cells candidates of the surface rule too, unless the grown mask leaves
    under ``dilate_min_kept`` of the object-labelled points within ``crop_radius_m`` of the palm
    (an object seen only between the fingers is all boundary)."""

    def __init__(self, first: Segmenter, second: Segmenter, gate: Segmenter | None = None,
                 surface: SurfaceRule | None = None, dilate_cells: int = 0, dilate_min_kept: float = 0.0,
                 crop_radius_m: float = 0.2, colour: ColourRule | None = None,
                 colour_near: Segmenter | None = None) -> None:
        self.first, self.second, self.gate, self.surface, self.colour = first, second, gate, surface, colour
        self.colour_near = colour_near
        self.dilate_cells, self.dilate_min_kept, self.crop_radius_m = dilate_cells, dilate_min_kept, crop_radius_m
        self.name = f"{first.name}+{second.name}" + ("(gated)" if gate is not None else "")

    def mask(self, inp: SegInput) -> np.ndarray:
        first = self.first.mask(inp)
        if self.gate is not None:
            first &= self.gate.mask(inp)
        second = self.second.mask(inp)
        if self.colour is not None:
            # the net's hand cells beyond the (widened) capsules that are none of the hand's colours
            near = second if self.colour_near is None else self.colour_near.mask(inp)
            first &= ~off_colour(inp.color, first & second, first & ~near, self.colour)
        union = first | second
        s, d = self.surface, self.dilate_cells
        if s is None and d <= 0:
            return union
        rows, cols, pts = _valid_points(inp)
        hand = union[rows, cols]
        grown = hand
        if d > 0:
            size = 2 * d + 1
            grown = cv2.dilate(union.astype(np.uint8), np.ones((size, size), np.uint8)).astype(bool)[rows, cols]
        # the cells that only the skeleton or the dilation call hand: the surface rule's candidates
        cand = (second & ~first)[rows, cols] | (grown & ~hand)
        back = np.zeros(len(pts), dtype=bool)
        if s is not None and cand.any():
            back = self._surface_back(rows, cols, pts, cand, ~grown, s)
        final = grown & ~back
        if d > 0 and self.dilate_min_kept > 0:
            # the dilation must leave most of the object: an object seen only between the
            # fingers (a banana in the fist) is all boundary, and would vanish
            near = np.linalg.norm(pts - np.asarray(inp.keypoints["palm"], np.float32), axis=1) <= self.crop_radius_m
            before = int((near & ~hand).sum())
            if before and int((near & ~final).sum()) < self.dilate_min_kept * before:
                final = hand & ~back
        out = union.copy()  # cells without depth keep the union's label
        out[rows, cols] = final
        return out

    @staticmethod
    def _surface_back(rows: np.ndarray, cols: np.ndarray, pts: np.ndarray, cand: np.ndarray, rest: np.ndarray,
                      s: SurfaceRule) -> np.ndarray:
        """(N,) bool: the candidate points `on_object_surface` gives back. Past ``max_candidates``
        the rule runs on every k-th row and column only (candidates and others alike, the radius
        k times as wide) and each of those cells answers for its k x k block, where the block's
        depth is within twice ``tol_m`` of its own: its cost stays bounded (a frame where the net
        misses most of the hand makes most of the capsules candidates)."""
        stride = 1
        n = int(cand.sum())
        if s.max_candidates and n > s.max_candidates:
            stride = int(np.ceil(np.sqrt(n / s.max_candidates)))
        if stride == 1:
            back = np.zeros(len(pts), dtype=bool)
            back[cand] = on_object_surface(pts[cand], pts[rest], s.radius_m, s.k, s.tol_m, s.max_rms_m, s.passes)
            return back
        grid = (rows % stride == 0) & (cols % stride == 0)
        sub = cand & grid
        # a k-th of the points each way: the same k neighbours span k times the distance
        found = on_object_surface(pts[sub], pts[rest & grid], s.radius_m * stride, s.k, s.tol_m, s.max_rms_m, s.passes)
        shape = (int(rows.max()) // stride + 1, int(cols.max()) // stride + 1)
        block = np.zeros(shape, dtype=bool)
        depth = np.full(shape, np.inf, dtype=np.float32)
        block[rows[sub] // stride, cols[sub] // stride] = found
        depth[rows[sub] // stride, cols[sub] // stride] = pts[sub, 2]
        r, c = rows // stride, cols // stride
        # not across a depth step inside a block (a finger's edge over the face it lies on)
        return cand & block[r, c] & (np.abs(pts[:, 2] - depth[r, c]) <= 2.0 * s.tol_m)


def make_segmenter(cfg) -> Segmenter:
    """The segmenter a `PerceptionConfig` asks for (``auto``: the net if its checkpoint exists)."""
    kind = cfg.segmenter
    if kind == "auto":
        kind = "net" if Path(cfg.net.checkpoint).is_file() else "depth"
    d = cfg.depth_seg
    elbow_r = d.forearm_elbow_radius_m or None
    depth = DepthSegmenter(d.finger_radius_m, d.palm_radius_m, d.forearm_m, d.forearm_wrist_radius_m,
                           d.forearm_radius_m, elbow_r)
    if kind == "net":
        net = NetSegmenter(cfg.net.checkpoint, cfg.net.device, cfg.net.threshold, cfg.net.threads)
        if not cfg.net.union_skeleton:
            return net
        n = cfg.net

        def capsules(finger_m: float, palm_m: float, arm_margin_m: float) -> DepthSegmenter:
            """The skeleton's capsules at these radii, the forearm cone widened by the margin."""
            return DepthSegmenter(finger_m, palm_m, d.forearm_m, d.forearm_wrist_radius_m + arm_margin_m,
                                  d.forearm_radius_m + arm_margin_m, None if elbow_r is None else elbow_r + arm_margin_m)

        gate = capsules(n.gate_radius_m, n.gate_radius_m, n.gate_arm_margin_m) if n.gate_radius_m > 0 else None
        surface = SurfaceRule.from_config(n) if n.surface_tol_m > 0 else None
        colour = ColourRule.from_config(n) if n.hand_colours > 0 else None
        m = n.hand_colour_margin_m
        near = capsules(n.union_finger_radius_m + m, n.union_palm_radius_m + m, m) if colour and m > 0 else None
        return UnionSegmenter(net, capsules(n.union_finger_radius_m, n.union_palm_radius_m, 0.0),
                              gate, surface, n.dilate_cells, n.dilate_min_kept, cfg.crop.radius_m, colour, near)
    if kind == "depth":
        return depth
    if kind == "color":
        c = cfg.color
        return ColorSegmenter((c.cr_min, c.cr_max), (c.cb_min, c.cb_max), c.y_min, forearm_m=cfg.depth_seg.forearm_m)
    raise ConfigError(f"unknown segmenter {kind!r}: use auto, net, depth or color")
