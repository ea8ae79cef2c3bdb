"""The simulated RGB-D camera: MuJoCo offscreen rendering plus an Azure Kinect-like depth model.

Sits between the world (services/sim/world.py) and the camera/rgbd publisher of the sim
service. One `mjr_render` gives colour and depth together (depth is registered to colour by
construction: same camera); `kinect_depth` then turns the ideal depth into what the paper's
Azure Kinect delivered, because the paper's perception failures came from exactly these errors:

- random error growing with range and a per-episode systematic offset (Microsoft's spec:
  random std <= 17 mm, systematic < 11 mm + 0.1% of distance);
- flying pixels at depth discontinuities (mixed foreground/background returns);
- missing depth on the surfaces the object table marks dark (low IR return) or shiny
  (specular: lost in patches); a luminance rule (`dark_luminance`) can add every dark pixel,
  off by default because visible darkness is not IR darkness (dark skin reflects IR well);
- no returns outside the working range.

Frames: MuJoCo cameras look along -z with y up; the optical frame of the bus (DESIGN.md) looks
along +z with x right and y down, so T_base_optical = T_base_mjcam @ diag(1, -1, -1).
Pixel convention is OpenCV's: pixel (u, v) has its centre at integer coordinates, so
cx = (W - 1) / 2 and cy = (H - 1) / 2 for MuJoCo's centred frustum, fx = fy = (H / 2) / tan(fovy / 2).

Rendering needs an OpenGL context (MUJOCO_GL=egl, set before mujoco is imported; the sim
service sets it). A `CameraRenderer` must be created and used in one thread: the service gives
it a thread of its own so physics keeps stepping while llvmpipe rasterises (MuJoCo releases the
GIL during mjr_render).
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "1")

from dataclasses import dataclass  # noqa: E402

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from common import messages as m  # noqa: E402
from services.sim.config import DepthNoiseConfig  # noqa: E402

MJ_TO_OPTICAL = np.diag([1.0, -1.0, -1.0])


def intrinsics_from_fovy(width: int, height: int, fovy_deg: float) -> m.Intrinsics:
    f = (height / 2.0) / np.tan(np.deg2rad(fovy_deg) / 2.0)
    return m.Intrinsics(width=width, height=height, fx=float(f), fy=float(f),
                        cx=(width - 1) / 2.0, cy=(height - 1) / 2.0)


def look_at_mj_rotation(position: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Rotation (columns = MuJoCo camera axes in world) of a camera at `position` looking at `target`."""
    fwd = np.asarray(target, float) - np.asarray(position, float)
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    if np.linalg.norm(right) < 1e-6:  # looking straight down/up: any right vector will do
        right = np.array([1.0, 0.0, 0.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    return np.stack([right, up, -fwd], axis=1)


def camera_optical_pose(model: mujoco.MjModel, data: mujoco.MjData, cam_id: int) -> np.ndarray:
    """(4, 4) pose of the camera's optical frame in the world (= base) frame."""
    T = np.eye(4)
    T[:3, :3] = data.cam_xmat[cam_id].reshape(3, 3) @ MJ_TO_OPTICAL
    T[:3, 3] = data.cam_xpos[cam_id]
    return T


def project(points_cam: np.ndarray, K: m.Intrinsics) -> np.ndarray:
    """(N, 3) optical-frame points -> (N, 2) pixel coordinates (u right, v down)."""
    z = points_cam[:, 2]
    return np.stack([K.fx * points_cam[:, 0] / z + K.cx, K.fy * points_cam[:, 1] / z + K.cy], axis=1)


@dataclass(frozen=True)
class DepthBias:
    """The per-episode systematic part of the depth error (drawn once from the seed)."""

    offset_m: float
    scale: float

    @classmethod
    def sample(cls, cfg: DepthNoiseConfig, rng: np.random.Generator) -> "DepthBias":
        return cls(float(rng.uniform(-cfg.systematic_max_m, cfg.systematic_max_m)),
                   float(rng.uniform(-cfg.systematic_scale, cfg.systematic_scale)))


class NoiseBank:
    """Pre-drawn noise fields, served as randomly offset windows.

    Drawing 230k Gaussian samples costs ~3.5 ms a frame on this machine; windows at a random
    offset into a few larger pre-drawn fields cost nothing and are still a fresh-looking field
    each frame (the offset comes from the episode's rng, so runs stay reproducible).
    """

    PAD = 61

    def __init__(self, rng: np.random.Generator, height: int, width: int, fields: int = 3):
        shape = (fields, height + self.PAD, width + self.PAD)
        self.rng = rng
        self.height, self.width = height, width
        self._normal = rng.standard_normal(shape, dtype=np.float32)
        self._uniform = rng.random(shape, dtype=np.float32)

    def _window(self, bank: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
        if shape != (self.height, self.width):
            raise ValueError(f"noise bank is for {self.height}x{self.width}, not {shape}")
        k, dy, dx = self.rng.integers(0, (bank.shape[0], self.PAD, self.PAD))
        win = bank[k, dy:dy + shape[0], dx:dx + shape[1]]
        # flip some windows too, so the same samples rarely sit at the same pixel twice
        return win[::-1] if (dy + dx) & 1 else win

    def normal(self, shape: tuple[int, int]) -> np.ndarray:
        return self._window(self._normal, shape)

    def uniform(self, shape: tuple[int, int]) -> np.ndarray:
        return self._window(self._uniform, shape)


def _edges(z: np.ndarray, jump: float) -> tuple[np.ndarray, np.ndarray]:
    """Pixels next to a depth step larger than `jump`, and the farther depth across the step."""
    edge = np.zeros(z.shape, bool)
    other = np.zeros_like(z)
    # Horizontal and vertical neighbours; the nearer pixel of a step takes the farther depth
    # and the farther one the nearer, so both sides of a silhouette can fly.
    for a, b in ((np.s_[:, 1:], np.s_[:, :-1]), (np.s_[1:, :], np.s_[:-1, :])):
        za, zb = z[a], z[b]
        step = np.abs(za - zb) > jump
        if not step.any():
            continue
        ea, eb = edge[a], edge[b]
        oa, ob = other[a], other[b]
        np.copyto(oa, zb, where=step & ~ea)
        np.copyto(ob, za, where=step & ~eb)
        ea |= step
        eb |= step
    return edge, other


def kinect_depth(
    depth_m: np.ndarray,
    color: np.ndarray,
    cfg: DepthNoiseConfig,
    bias: DepthBias,
    rng: np.random.Generator,
    invalid_mask: np.ndarray | None = None,
    shiny_mask: np.ndarray | None = None,
    min_depth_m: float = 0.25,
    max_depth_m: float = 2.21,
    bank: NoiseBank | None = None,
) -> np.ndarray:
    """Ideal z-depth (m, float) -> uint16 millimetres as an Azure Kinect would return it.

    `invalid_mask` marks pixels of surfaces flagged dark (always eligible for dropout) and
    `shiny_mask` those flagged shiny; both come from a segmentation pass when the scene has
    such surfaces (else None). 0 means no depth. `bank` (optional) serves the per-pixel noise
    from pre-drawn fields instead of drawing it anew (the sim service's fast path).
    """
    z = depth_m.astype(np.float32, copy=True)
    if cfg.enabled:
        h, w = z.shape
        edge, other = _edges(z, cfg.edge_jump_m)
        ei = np.flatnonzero(edge)
        zf = z.reshape(-1)
        drop = np.zeros(z.size, bool)
        if len(ei):
            # Flying pixels: a mix of the two surfaces across the step, or no return at all.
            u = rng.random(len(ei), dtype=np.float32)
            fly = u < cfg.flying_pixel_prob
            mix = rng.random(len(ei), dtype=np.float32)
            fi = ei[fly]
            zf[fi] = mix[fly] * zf[fi] + (1.0 - mix[fly]) * other.reshape(-1)[fi]
            drop[ei[~fly & (u > 0.5 * (1.0 + cfg.flying_pixel_prob))]] = True
        # Random error growing with range (std scales as 1 + growth (z - 1)), then the
        # episode's systematic offset and scale error.
        std = cfg.random_std_m * np.maximum(1.0 + cfg.random_std_growth * (z - 1.0), 0.25)
        gauss = bank.normal(z.shape) if bank is not None else rng.standard_normal(z.shape, dtype=np.float32)
        z += std * gauss
        z *= np.float32(1.0 + bias.scale)
        z += np.float32(bias.offset_m)
        # Dark surfaces (low IR return): the flagged ones, and optionally any pixel whose
        # rendered luminance is low.
        if cfg.dark_luminance > 0:
            lum = (color[..., 0].astype(np.uint16) * 77 + color[..., 1].astype(np.uint16) * 150
                   + color[..., 2].astype(np.uint16) * 29) >> 8
        drop_p = np.full(z.shape, cfg.random_dropout, np.float32)
        if cfg.dark_luminance > 0:
            drop_p[lum < int(cfg.dark_luminance * 255)] = cfg.dark_dropout
        if invalid_mask is not None:
            drop_p[invalid_mask] = max(cfg.dark_dropout, cfg.random_dropout)
        if shiny_mask is not None and shiny_mask.any():
            # Shiny surfaces fail in patches (specular highlights), not salt and pepper: modulate
            # the rate with a coarse random field so that whole patches vanish.
            coarse = rng.random(((h + 15) // 16, (w + 15) // 16), dtype=np.float32)
            blob = np.repeat(np.repeat(coarse, 16, axis=0), 16, axis=1)[:h, :w]
            drop_p = np.where(shiny_mask, np.maximum(drop_p, cfg.shiny_dropout * 2.0 * blob), drop_p)
        uni = bank.uniform(z.shape) if bank is not None else rng.random(z.shape, dtype=np.float32)
        drop |= (uni < drop_p).reshape(-1)
        z.reshape(-1)[drop] = 0.0
    valid = (z >= min_depth_m) & (z <= max_depth_m)
    out = np.zeros(z.shape, np.uint16)
    out[valid] = np.rint(z[valid] * 1000.0).astype(np.uint16)
    return out


@dataclass(frozen=True)
class RenderedFrame:
    """One camera capture before noise: colour (H, W, 3) uint8, ideal depth (H, W) metres, labels."""

    stamp_ns: int
    color: np.ndarray
    depth_m: np.ndarray
    labels: np.ndarray | None  # (H, W) uint8 GroundTruth labels, when segmentation was rendered
    dark: np.ndarray | None  # (H, W) bool, surfaces flagged dark
    shiny: np.ndarray | None  # (H, W) bool, surfaces flagged shiny
    camera_pose: np.ndarray  # (4, 4) optical frame in base


class CameraRenderer:
    """Offscreen renderer of one MuJoCo camera. Create and use it in ONE thread.

    `label_of_geom`: (ngeom,) uint8 GroundTruth label per geom (0 background, 1 hand, 2 object,
    3 robot); `flags_of_geom`: (ngeom,) uint8 bit 1 = dark, bit 2 = shiny. Segmentation is
    rendered only when truth is asked for or some geom is flagged.
    """

    def __init__(self, model: mujoco.MjModel, camera: str, width: int, height: int,
                 label_of_geom: np.ndarray, flags_of_geom: np.ndarray, max_geom: int = 2000):
        self.model = model
        self.width, self.height = width, height
        self.cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if self.cam_id < 0:
            raise ValueError(f"model has no camera {camera!r}")
        if width > model.vis.global_.offwidth or height > model.vis.global_.offheight:
            raise ValueError(f"{width}x{height} exceeds the model's offscreen buffer "
                             f"{model.vis.global_.offwidth}x{model.vis.global_.offheight}")
        self._gl = mujoco.GLContext(width, height)
        self._gl.make_current()
        self._ctx = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._ctx)
        self._rect = mujoco.MjrRect(0, 0, width, height)
        self._rgb = np.empty((height, width, 3), np.uint8)
        self._depth = np.empty((height, width), np.float32)
        self.label_of_geom = label_of_geom.astype(np.uint8)
        self.flags_of_geom = flags_of_geom.astype(np.uint8)
        self.any_flagged = bool(np.any(self.flags_of_geom))
        extent = model.stat.extent
        self._near = float(model.vis.map.znear * extent)
        self._far = float(model.vis.map.zfar * extent)
        self._zero_near = self._ctx.readDepthMap == mujoco.mjtDepthMap.mjDEPTH_ZERONEAR
        self.scenes = [mujoco.MjvScene(model, max_geom), mujoco.MjvScene(model, max_geom)]
        self._opt = mujoco.MjvOption()
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._cam.fixedcamid = self.cam_id

    def update_scene(self, data: mujoco.MjData, scene: mujoco.MjvScene) -> None:
        """Capture the world's state into `scene` (fast; call from the physics thread)."""
        mujoco.mjv_updateScene(self.model, data, self._opt, None, self._cam,
                               mujoco.mjtCatBit.mjCAT_ALL, scene)

    def render_scene(self, scene: mujoco.MjvScene, stamp_ns: int, camera_pose: np.ndarray,
                     segmentation: bool) -> RenderedFrame:
        """Rasterise a captured scene (slow; call from the renderer's thread)."""
        self._gl.make_current()
        mujoco.mjr_render(self._rect, scene, self._ctx)
        mujoco.mjr_readPixels(self._rgb, self._depth, self._rect, self._ctx)
        color = np.ascontiguousarray(self._rgb[::-1])
        zbuf = self._depth[::-1].astype(np.float64)
        n, f = self._near, self._far
        # Undo the perspective depth mapping of the z-buffer (0 at the near plane by default,
        # 0 at the far plane when the context reads reversed Z).
        if self._zero_near:
            depth = (n * f / (f - zbuf * (f - n))).astype(np.float32)
        else:
            depth = (n * f / (n + zbuf * (f - n))).astype(np.float32)
        labels = dark = shiny = None
        if segmentation or self.any_flagged:
            # Truth wants full-resolution labels; the dark/shiny masks alone make do with a
            # half-resolution pass (a quarter of the pixels), upsampled: a pixel at most off.
            half = not segmentation
            geom_ids = self._segment(scene, half)
            if half:
                geom_ids = np.repeat(np.repeat(geom_ids, 2, axis=0), 2, axis=1)[:self.height, :self.width]
            known = geom_ids >= 0
            gid = np.where(known, geom_ids, 0)
            if segmentation:
                labels = np.where(known, self.label_of_geom[gid], 0).astype(np.uint8)
            if self.any_flagged:
                fl = np.where(known, self.flags_of_geom[gid], 0)
                dark, shiny = (fl & 1).astype(bool), (fl & 2).astype(bool)
        return RenderedFrame(stamp_ns, color, depth, labels, dark, shiny, camera_pose)

    def _segment(self, scene: mujoco.MjvScene, half: bool = False) -> np.ndarray:
        """(H, W) int32 geom id per pixel (-1 where no geom); (ceil(H/2), ceil(W/2)) when half."""
        seg_flag, id_flag = mujoco.mjtRndFlag.mjRND_SEGMENT, mujoco.mjtRndFlag.mjRND_IDCOLOR
        old = scene.flags[seg_flag], scene.flags[id_flag]
        scene.flags[seg_flag] = scene.flags[id_flag] = 1
        w, h = ((self.width + 1) // 2, (self.height + 1) // 2) if half else (self.width, self.height)
        rect = mujoco.MjrRect(0, 0, w, h)
        buf = self._rgb if not half else np.empty((h, w, 3), np.uint8)
        try:
            mujoco.mjr_render(rect, scene, self._ctx)
            mujoco.mjr_readPixels(buf, None, rect, self._ctx)
        finally:
            scene.flags[seg_flag], scene.flags[id_flag] = old
        img = buf[::-1].astype(np.int32)
        segid = img[..., 0] + (img[..., 1] << 8) + (img[..., 2] << 16)
        n = scene.ngeom
        lut = np.full(n + 1, -1, np.int32)
        for i in range(n):
            g = scene.geoms[i]
            if g.segid >= 0 and g.objtype == mujoco.mjtObj.mjOBJ_GEOM:
                lut[g.segid + 1] = g.objid
        return lut[np.clip(segid, 0, n)]

    def close(self) -> None:
        try:
            self._ctx.free()
        finally:
            self._gl.free()
