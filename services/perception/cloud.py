"""Point-cloud cores of perception: depth to points, the palm crop, projection, labelling.

The paper's segmentation stage (section "Hand and Object Segmentation"): crop the point cloud
within ``r`` (20 cm) of the tracked palm, label each cropped point hand or object by the hand
mask at its pixel, and hand both clouds to grasping in the robot base frame. Everything here is
numpy over arrays and knows nothing of the bus; `pipeline.py` strings it together per frame.

Cost does not grow with camera resolution: `sphere_roi` bounds the pixels the crop sphere can
project to, and every later step works on that region of interest (ROI) only.

Conventions: depth is uint16 millimetres (0 = no reading), points are float32 metres in the
camera optical frame (x right, y down, z forward) until `transform_points` moves them to base.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from common import messages as m


@dataclass(frozen=True)
class Roi:
    """A pixel rectangle [x0, x1) x [y0, y1) of the full image, read every ``step`` pixels.

    ``step`` > 1 bounds the work on a high-resolution image: ROI cell (r, c) is image pixel
    (y0 + r * step, x0 + c * step). ``width`` and ``height`` count cells, not pixels.
    """

    x0: int
    y0: int
    x1: int
    y1: int
    step: int = 1

    @property
    def width(self) -> int:
        return len(range(self.x0, self.x1, self.step))

    @property
    def height(self) -> int:
        return len(range(self.y0, self.y1, self.step))

    @property
    def slices(self) -> tuple[slice, slice]:
        return slice(self.y0, self.y1, self.step), slice(self.x0, self.x1, self.step)

    def to_image(self, pixels: np.ndarray) -> np.ndarray:
        """(N, 2) (row, col) ROI cells -> (N, 2) (row, col) image pixels."""
        return pixels * self.step + np.array([self.y0, self.x0])


@dataclass(frozen=True)
class CameraModel:
    """Pinhole intrinsics of a frame (no distortion: the drivers deliver rectified images)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @classmethod
    def from_msg(cls, intr: m.Intrinsics) -> "CameraModel":
        return cls(intr.width, intr.height, intr.fx, intr.fy, intr.cx, intr.cy)


def sphere_roi(
    center: np.ndarray, radius: float, cam: CameraModel, near: float = 0.05, max_side: int | None = None
) -> Roi | None:
    """The pixel rectangle that contains the image of the sphere (camera frame), or None.

    Projects the corners of the sphere's bounding cube (its near face clipped to ``near`` metres):
    the image of a convex body in front of the camera lies in the convex hull of its vertices'
    images, so the rectangle is conservative. None when the sphere is wholly behind the camera or
    off the image. ``max_side`` picks the smallest step that keeps both sides at most that many
    cells, so the work per frame is bounded whatever the camera resolution.
    """
    c = np.asarray(center, dtype=np.float64)
    if not np.isfinite(c).all() or c[2] + radius <= near:
        return None
    zs = np.array([max(c[2] - radius, near), c[2] + radius])
    xs = np.array([c[0] - radius, c[0] + radius])
    ys = np.array([c[1] - radius, c[1] + radius])
    u = cam.fx * xs[:, None] / zs[None, :] + cam.cx
    v = cam.fy * ys[:, None] / zs[None, :] + cam.cy
    x0 = max(int(np.floor(u.min())), 0)
    x1 = min(int(np.ceil(u.max())) + 1, cam.width)
    y0 = max(int(np.floor(v.min())), 0)
    y1 = min(int(np.ceil(v.max())) + 1, cam.height)
    if x1 <= x0 or y1 <= y0:
        return None
    step = 1 if not max_side else max(1, -(-max(x1 - x0, y1 - y0) // max_side))
    return Roi(x0, y0, x1, y1, step)


def depth_to_meters(depth_mm: np.ndarray, min_m: float = 0.0, max_m: float = np.inf) -> np.ndarray:
    """uint16 mm -> float32 m; readings outside [min_m, max_m] (and 0) become 0 (invalid)."""
    d = depth_mm.astype(np.float32) * np.float32(1e-3)
    d[(d < min_m) | (d > max_m)] = 0.0
    return d


def backproject(depth_m: np.ndarray, cam: CameraModel, roi: Roi | None = None) -> np.ndarray:
    """(h, w) depth in metres of the ROI (or full image) -> (h, w, 3) float32 camera-frame points."""
    h, w = depth_m.shape
    x0, y0, step = (roi.x0, roi.y0, roi.step) if roi is not None else (0, 0, 1)
    u = (x0 + step * np.arange(w)).astype(np.float32)
    v = (y0 + step * np.arange(h)).astype(np.float32)
    x = (u[None, :] - np.float32(cam.cx)) * np.float32(1.0 / cam.fx) * depth_m
    y = (v[:, None] - np.float32(cam.cy)) * np.float32(1.0 / cam.fy) * depth_m
    return np.stack([x, y, depth_m.astype(np.float32, copy=False)], axis=-1)


def project(points: np.ndarray, cam: CameraModel) -> np.ndarray:
    """(N, 3) camera-frame points -> (N, 2) float pixel coordinates (u, v); z must be > 0."""
    p = np.asarray(points, dtype=np.float64)
    z = p[:, 2]
    return np.stack([cam.fx * p[:, 0] / z + cam.cx, cam.fy * p[:, 1] / z + cam.cy], axis=1)


def flying_pixels(depth_m: np.ndarray, jump_m: float, rel: float) -> np.ndarray:
    """Boolean mask of flying pixels: depth readings that float between two surfaces.

    Time-of-flight and stereo cameras mix foreground and background at depth edges into points in
    mid-air. Such a pixel differs from BOTH of its neighbours along some direction (horizontal,
    vertical or a diagonal) by more than ``max(jump_m, rel * depth)``; a genuine edge pixel of the
    foreground still has a neighbour on its own surface, so it is kept. Missing neighbours count
    as different (an isolated reading is flying too).
    """
    d = depth_m
    h, w = d.shape
    if h < 3 or w < 3:
        return np.zeros_like(d, dtype=bool)
    p = np.pad(d, 1, mode="edge")  # the image border is not a missing neighbour
    thr = np.maximum(np.float32(jump_m), np.float32(rel) * d)

    def differs(n: np.ndarray) -> np.ndarray:
        return (n <= 0.0) | (np.abs(n - d) > thr)

    out = np.zeros((h, w), dtype=bool)
    for dy, dx in _LINES:
        out |= differs(_shifted(p, 1, dy, dx, (h, w))) & differs(_shifted(p, 1, -dy, -dx, (h, w)))
    return out & (d > 0.0)


# the four lines through a pixel (row, column, both diagonals), as one step along each
_LINES = ((0, 1), (1, 0), (1, 1), (1, -1))


def _shifted(padded: np.ndarray, pad: int, dy: int, dx: int, shape: tuple[int, int]) -> np.ndarray:
    """The image (``shape``) seen ``dy`` rows and ``dx`` columns away, from its copy padded by
    ``pad`` cells (|dy|, |dx| <= pad)."""
    h, w = shape
    return padded[pad + dy:pad + dy + h, pad + dx:pad + dx + w]


def _between_readings(valid: np.ndarray, reach: int) -> np.ndarray:
    """(h, w) True where a valid reading lies within ``reach`` cells on both sides of the pixel
    along one of the four lines through it (the row, the column or a diagonal)."""
    shape = valid.shape
    pad = np.pad(valid, reach)
    out = np.zeros(shape, dtype=bool)
    for dy, dx in _LINES:
        fwd = np.zeros(shape, dtype=bool)
        back = np.zeros(shape, dtype=bool)
        for k in range(1, reach + 1):
            fwd |= _shifted(pad, reach, k * dy, k * dx, shape)
            back |= _shifted(pad, reach, -k * dy, -k * dx, shape)
        out |= fwd & back
    return out


def fill_holes(depth_m: np.ndarray, missing: np.ndarray, window: int, min_valid: int, max_std_m: float) -> np.ndarray:
    """Depth with the missing readings of sparsely seen surfaces filled in; the input is unchanged.

    Dark surfaces return little infrared, so the camera keeps only a scattered few of their
    readings (the paper's first failure case: a black mug or pen gives no object points). A
    missing pixel (``missing``: the camera gave no reading, not "out of the crop's range") takes
    the mean depth of the valid readings in the ``window`` x ``window`` cells around it when
    there are at least ``min_valid`` of them and their standard deviation is at most
    ``max_std_m``: one surface seen through holes, and when valid readings lie on both sides of
    it, within the window's width along its row, its column or a diagonal (`_between_readings`).
    Where the window spans two surfaces (the object's edge against the hand) the spread is large,
    and where the pixel lies outside a silhouette (against the background, which reads as missing
    past the camera's range) the surface is on one side only: nothing is filled, so no point is
    invented beside or between surfaces. Box filters and shifts: O(pixels x window)."""
    d = depth_m.astype(np.float32, copy=True)
    valid = (d > 0.0).astype(np.float32)
    if window < 2 or not missing.any() or not valid.any():
        return d
    k = (int(window), int(window))
    n = cv2.boxFilter(valid, -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)
    s1 = cv2.boxFilter(d, -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)
    s2 = cv2.boxFilter(d * d, -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)
    cnt = np.maximum(n, 1.0)
    mean = s1 / cnt
    var = np.maximum(s2 / cnt - mean * mean, 0.0)
    fill = missing & (n >= min_valid) & (var <= np.float32(max_std_m) ** 2)
    # ... and only between readings: a missing pixel outside a silhouette (the background past
    # the camera's range reads as missing too) has its surface on one side only. Filled, such
    # pixels ringed the hand and the object with points at their depth whose colour shows the
    # background: 37-57 % of the object cloud of the banana and mayo bottle episodes, 9 % over
    # the held-out set (services/perception/README.md, "Hole filling"). The reach is the whole
    # window, not half: a dark mug keeps scattered readings a few cells apart (half the window
    # kept a quarter of its points, the window three quarters).
    if fill.any():
        fill &= _between_readings(valid > 0.0, int(window))
    d[fill] = mean[fill]
    return d


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(4, 4) transform applied to (N, 3) points, float32 out."""
    R = T[:3, :3].astype(np.float32)
    t = T[:3, 3].astype(np.float32)
    return (points.astype(np.float32, copy=False) @ R.T + t).astype(np.float32, copy=False)


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """One point per occupied voxel (the mean of its points); ``voxel <= 0`` returns the input."""
    if voxel <= 0 or len(points) == 0:
        return points
    keys = np.floor(points / voxel).astype(np.int64)
    keys -= keys.min(axis=0)
    dims = keys.max(axis=0) + 1
    flat = (keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2]
    _, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)
    out = np.empty((len(counts), 3), dtype=np.float64)
    for k in range(3):
        out[:, k] = np.bincount(inverse, weights=points[:, k], minlength=len(counts))
    return (out / counts[:, None]).astype(np.float32)


@dataclass(frozen=True)
class Crop:
    """The cropped points of one frame, camera frame, and where they sit in the ROI."""

    roi: Roi
    points: np.ndarray  # (N, 3) float32, camera frame
    pixels: np.ndarray  # (N, 2) int (row, col) inside the ROI
    valid_in_roi: int  # valid depth readings in the ROI (before the sphere test)
    flying: int  # readings dropped as flying pixels
    depth_m: np.ndarray  # (h, w) float32 depth of the ROI, 0 where invalid, flying or out of range
    filled: int = 0  # missing readings filled by `fill_holes` (before the flying-pixel test)
    filled_mask: np.ndarray | None = None  # (h, w) bool: the ROI cells `fill_holes` filled


@dataclass(frozen=True)
class HoleFill:
    """`fill_holes`' parameters (window and count in ROI cells)."""

    window: int = 7
    min_valid: int = 4
    max_std_m: float = 0.004


def crop_sphere(
    depth_mm: np.ndarray,
    cam: CameraModel,
    center: np.ndarray,
    radius: float,
    *,
    min_depth_m: float = 0.0,
    max_depth_m: float = np.inf,
    flying_jump_m: float | None = None,
    flying_rel: float = 0.0,
    max_side: int | None = None,
    hole_fill: HoleFill | None = None,
) -> Crop | None:
    """Points of the depth image within ``radius`` of ``center`` (camera frame); None off-image.

    Only the ROI of the sphere is read (every ``roi.step`` pixels, see `sphere_roi`). Holes of
    sparsely seen surfaces are filled first when ``hole_fill`` is given (`fill_holes`), then
    flying pixels are removed when ``flying_jump_m`` is given.
    """
    roi = sphere_roi(center, radius, cam, max_side=max_side)
    if roi is None:
        return None
    c = np.asarray(center, dtype=np.float32)
    # Depth outside the sphere's z-range can never be inside it: mask it before backprojecting.
    raw = depth_mm[roi.slices]
    d = depth_to_meters(raw, max(min_depth_m, float(c[2]) - radius - 0.05), min(max_depth_m, float(c[2]) + radius + 0.05))
    n_filled, filled_mask = 0, None
    if hole_fill is not None:
        before = d > 0.0
        d = fill_holes(d, raw == 0, hole_fill.window, hole_fill.min_valid, hole_fill.max_std_m)
        filled_mask = (d > 0.0) & ~before
        n_filled = int(filled_mask.sum())
    valid = d > 0.0
    n_flying = 0
    if flying_jump_m is not None:
        fly = flying_pixels(d, flying_jump_m, flying_rel)
        n_flying = int(fly.sum())
        valid &= ~fly
        d[fly] = 0.0
    rows, cols = np.nonzero(valid)
    z = d[rows, cols]
    x = (cols.astype(np.float32) * roi.step + np.float32(roi.x0 - cam.cx)) * z * np.float32(1.0 / cam.fx)
    y = (rows.astype(np.float32) * roi.step + np.float32(roi.y0 - cam.cy)) * z * np.float32(1.0 / cam.fy)
    pts = np.stack([x, y, z], axis=1)
    inside = np.einsum("ij,ij->i", pts - c, pts - c) <= np.float32(radius * radius)
    return Crop(
        roi=roi,
        points=pts[inside],
        pixels=np.stack([rows[inside], cols[inside]], axis=1),
        valid_in_roi=int(valid.sum()),
        flying=n_flying,
        depth_m=d,
        filled=n_filled,
        filled_mask=filled_mask,
    )


def label_points(mask: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """Hand labels of points from a boolean (h, w) mask and their (row, col) pixels in it."""
    return mask[pixels[:, 0], pixels[:, 1]].astype(bool)


def filled_labels(pixels: np.ndarray, is_hand: np.ndarray, filled_mask: np.ndarray, window: int) -> np.ndarray:
    """Hand labels with each filled point (`fill_holes`) labelled as most of the real readings
    in its ``window`` are: a filled depth is their surface's, whatever its pixel shows.

    A reading filled between readings of the hand (in a concave corner of its silhouette, in a
    narrow gap between fingers) lies at the hand's depth while its colour may show what is behind
    the hand, so the segmenter calls it "not hand" and it would go to the object cloud beside the
    fingers. With this, 0.2 % of the object cloud of the held-out set is background (9 % before
    the two hole-filling fixes, services/perception/README.md, "Hole filling").
    """
    rows, cols = pixels[:, 0], pixels[:, 1]
    filled = filled_mask[rows, cols]
    if not filled.any():
        return is_hand
    real = ~filled
    votes = np.zeros(filled_mask.shape, np.float32)
    count = np.zeros(filled_mask.shape, np.float32)
    votes[rows[real & is_hand], cols[real & is_hand]] = 1.0
    count[rows[real], cols[real]] = 1.0
    k = (int(window), int(window))
    votes = cv2.boxFilter(votes, -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)
    count = cv2.boxFilter(count, -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)
    out = is_hand.copy()
    f = np.flatnonzero(filled)
    out[f] = 2.0 * votes[rows[f], cols[f]] > count[rows[f], cols[f]]
    return out


def small_fragments(points: np.ndarray, voxel_m: float, min_voxels: int, max_share: float = 1.0,
                    min_largest: int = 0) -> np.ndarray:
    """(N,) bool: the points of every connected piece (``voxel_m`` cubes, 26-connected) with
    fewer than ``min_voxels`` occupied voxels and fewer than ``max_share`` times the largest
    piece's; the largest piece is never small, and nothing is when the largest piece has fewer
    than ``min_largest`` voxels (an object seen edge-on or between fingers comes in small
    pieces only: without this, the banana held at 90 degrees lost its cloud).

    Used on the points labelled object: the held object is one piece (or a few large ones where
    fingers cross it), while the hand's points the segmenter misses come in small islands on
    the fingers, the thumb and the forearm, often centimetres from the object (half of the
    held-out set's hand points called object lie more than 2 cm from any object point). The
    share spares an object seen in pieces of similar size (a banana edge-on between fingers)."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    out = np.zeros(len(pts), dtype=bool)
    if len(pts) == 0 or min_voxels <= 1 or voxel_m <= 0:
        return out
    from scipy.sparse import coo_matrix  # scipy comes with the perception extra (through robot)
    from scipy.sparse.csgraph import connected_components

    # Occupied voxels only (a dense grid over a 40 cm crop costs milliseconds): each voxel is
    # joined to those of its 26 neighbours that are occupied, found by key in the sorted keys.
    idx = np.floor((pts - pts.min(axis=0)) / voxel_m).astype(np.int64) + 1
    dims = idx.max(axis=0) + 2
    keys = (idx[:, 0] * dims[1] + idx[:, 1]) * dims[2] + idx[:, 2]
    vox, point_vox = np.unique(keys, return_inverse=True)
    rows, cols = [], []
    for dx, dy, dz in _HALF_NEIGHBOURS:
        want = vox + (dx * dims[1] + dy) * dims[2] + dz
        at = np.minimum(np.searchsorted(vox, want), len(vox) - 1)
        hit = vox[at] == want
        rows.append(np.flatnonzero(hit))
        cols.append(at[hit])
    r, c = np.concatenate(rows), np.concatenate(cols)
    graph = coo_matrix((np.ones(len(r), dtype=np.int8), (r, c)), shape=(len(vox), len(vox)))
    n, piece = connected_components(graph, directed=False)
    if n <= 1:
        return out
    sizes = np.bincount(piece, minlength=n)
    if sizes.max() < min_largest:
        return out
    small = (sizes < min_voxels) & (sizes < max_share * sizes.max())
    small[int(np.argmax(sizes))] = False
    return small[piece[point_vox.reshape(-1)]]


# 13 of the 26 neighbour offsets, one of each opposite pair (the graph is undirected)
_HALF_NEIGHBOURS = tuple((dx, dy, dz) for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1)
                         if (dx, dy, dz) > (0, 0, 0))


def points_to_mask(pixels: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Boolean mask of the given (row, col) pixels (the label-free training masks start here)."""
    out = np.zeros(shape, dtype=bool)
    out[pixels[:, 0], pixels[:, 1]] = True
    return out


def palm_frame(keypoints: dict[str, np.ndarray], palm: np.ndarray) -> np.ndarray:
    """A 4x4 palm pose from hand keypoints (camera frame): origin at the palm.

    x points from the wrist to the palm keypoint (the hand's long axis, the forearm's line: the
    forearm lies along -x), z is the palm normal (x crossed with the wrist-to-thumb direction),
    y completes the frame. Not wrist to hand tip: fingers curled round an object point their tips
    anywhere (45 degrees off the forearm in the sim's rotated grips). Missing or degenerate
    keypoints give the identity rotation.
    """
    T = np.eye(4)
    T[:3, 3] = palm
    w, th = keypoints.get("wrist"), keypoints.get("thumb")
    if w is None or th is None:
        return T
    x = np.asarray(palm, float) - np.asarray(w, float)
    s = np.asarray(th, float) - np.asarray(w, float)
    z = np.cross(x, s)
    if np.linalg.norm(x) < 1e-6 or np.linalg.norm(z) < 1e-9:
        return T
    x /= np.linalg.norm(x)
    z /= np.linalg.norm(z)
    T[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    return T
