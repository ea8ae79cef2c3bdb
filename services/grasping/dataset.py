"""Training data for 6-DOF GraspNet: procedural shapes, physics-labelled grasps, partial clouds.

Where it sits: `handover grasping dataset` (services/grasping/cli.py) writes one .npz with this
module; `graspnet.py`'s trainer reads it. Never the 28 benchmark objects (services/sim/objects.py):
the shapes here are random boxes, cylinders, ellipsoids, tori, thin plates, handles (a half ring
on a body) and compositions of two or three primitives, at graspable household sizes.

Per shape:
  - the shape is built as MuJoCo primitives on a free body `object` next to the floating hand of
    `physics.py` (the robot's own hand from common/robot/panda.xml);
  - partial clouds from `views` random viewpoints 0.5-1.0 m away (ray casting with
    mujoco.mj_multiRay, i.e. a depth render without GL), each resampled to `points` points;
  - grasp candidates: the analytic sampler on the union of the views (good grasps, mostly), the
    same grasps perturbed by 1-3 cm and 10-30 degrees (hard negatives) and a few random poses
    near the surface (easy negatives);
  - labels: the physics test (close, then lift and shake under gravity) of every candidate.
Everything is in the shape's rest frame; the trainer centres and rotates at random.

File layout (npz): clouds (S, V, P, 3) float32, grasps (S, G, 4, 4) float32, labels (S, G) uint8,
kinds (S,) str, plus `meta` (a JSON string with the arguments).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import mujoco
import numpy as np

from services.grasping import analytic
from services.grasping.physics import GraspPhysics, new_spec, object_cloud

KINDS = ("box", "cylinder", "ellipsoid", "torus", "plate", "handle", "composition")
G = mujoco.mjtGeom


@dataclass(frozen=True)
class Part:
    kind: int                 # mujoco.mjtGeom value
    size: tuple[float, ...]
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)


def _quat_z_to(d: np.ndarray) -> tuple[float, float, float, float]:
    """Quaternion turning +z onto direction d."""
    d = d / np.linalg.norm(d)
    z = np.array([0.0, 0.0, 1.0])
    c = float(z @ d)
    if c < -0.999999:
        return (0.0, 1.0, 0.0, 0.0)
    axis = np.cross(z, d)
    w = 1.0 + c
    q = np.array([w, *axis])
    q /= np.linalg.norm(q)
    return tuple(float(v) for v in q)


def _random_quat(rng: np.random.Generator) -> tuple[float, float, float, float]:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    return tuple(float(v) for v in q)


def _ring(R: float, r: float, n: int, a0: float, a1: float, center=(0.0, 0.0, 0.0), plane="xy") -> list[Part]:
    """Capsules along an arc of radius R (a torus, or a handle for a half arc)."""
    parts = []
    angles = np.linspace(a0, a1, n + 1)
    c = np.asarray(center, float)
    for t0, t1 in zip(angles[:-1], angles[1:]):
        if plane == "xy":
            p0 = c + R * np.array([np.cos(t0), np.sin(t0), 0.0])
            p1 = c + R * np.array([np.cos(t1), np.sin(t1), 0.0])
        else:  # xz
            p0 = c + R * np.array([np.cos(t0), 0.0, np.sin(t0)])
            p1 = c + R * np.array([np.cos(t1), 0.0, np.sin(t1)])
        mid, d = (p0 + p1) / 2, p1 - p0
        parts.append(Part(G.mjGEOM_CAPSULE, (r, np.linalg.norm(d) / 2), tuple(mid), _quat_z_to(d)))
    return parts


def _primitive(rng: np.random.Generator, scale: float = 1.0) -> Part:
    k = rng.integers(4)
    if k == 0:
        half = rng.uniform(0.012, 0.05, 3) * scale
        half[rng.integers(3)] = rng.uniform(0.01, 0.03)
        return Part(G.mjGEOM_BOX, tuple(half))
    if k == 1:
        return Part(G.mjGEOM_CYLINDER, (rng.uniform(0.012, 0.035), rng.uniform(0.02, 0.07) * scale))
    if k == 2:
        ax = rng.uniform(0.015, 0.05, 3) * scale
        ax[rng.integers(3)] = rng.uniform(0.012, 0.03)
        return Part(G.mjGEOM_ELLIPSOID, tuple(ax))
    return Part(G.mjGEOM_CAPSULE, (rng.uniform(0.01, 0.03), rng.uniform(0.02, 0.06) * scale))


def random_shape(kind: str, rng: np.random.Generator) -> list[Part]:
    """Geometric parts (in the shape frame) of a random shape of `kind`."""
    if kind == "box":
        half = rng.uniform(0.015, 0.08, 3)
        half[rng.integers(3)] = rng.uniform(0.01, 0.035)
        return [Part(G.mjGEOM_BOX, tuple(half))]
    if kind == "cylinder":
        return [Part(G.mjGEOM_CYLINDER, (rng.uniform(0.012, 0.04), rng.uniform(0.03, 0.1)))]
    if kind == "ellipsoid":
        ax = rng.uniform(0.02, 0.07, 3)
        ax[rng.integers(3)] = rng.uniform(0.015, 0.035)
        return [Part(G.mjGEOM_ELLIPSOID, tuple(ax))]
    if kind == "torus":
        return _ring(rng.uniform(0.03, 0.06), rng.uniform(0.006, 0.015), 12, 0.0, 2 * np.pi)
    if kind == "plate":
        return [Part(G.mjGEOM_BOX, (rng.uniform(0.04, 0.1), rng.uniform(0.04, 0.1), rng.uniform(0.002, 0.006)))]
    if kind == "handle":
        body_r = rng.uniform(0.025, 0.045)
        body_h = rng.uniform(0.04, 0.07)
        R = rng.uniform(0.025, 0.04)
        base = (Part(G.mjGEOM_CYLINDER, (body_r, body_h)) if rng.random() < 0.6
                else Part(G.mjGEOM_BOX, (body_r, rng.uniform(0.015, 0.04), body_h)))
        handle = _ring(R, rng.uniform(0.005, 0.01), 6, -np.pi / 2, np.pi / 2, center=(body_r, 0.0, 0.0), plane="xz")
        return [base] + handle
    if kind == "composition":
        parts = [_primitive(rng)]
        for _ in range(rng.integers(1, 3)):
            p = _primitive(rng, 0.8)
            off = rng.uniform(-0.05, 0.05, 3)
            parts.append(Part(p.kind, p.size, tuple(off), _random_quat(rng)))
        return parts
    raise ValueError(f"unknown shape kind {kind!r}; choose from {KINDS}")


def build_world(parts: list[Part], mass: float, friction: float) -> mujoco.MjModel:
    """The floating hand plus the shape as a free body `object` (geoms object/g<k>)."""
    spec = new_spec()
    body = spec.worldbody.add_body(name="object")
    body.add_freejoint(name="object/free")
    vols = np.array([_volume(p) for p in parts])
    for k, p in enumerate(parts):
        size = list(p.size) + [0.0] * (3 - len(p.size))
        g = body.add_geom(name=f"object/g{k}", type=p.kind, size=size, pos=list(p.pos), quat=list(p.quat))
        g.mass = float(mass * vols[k] / vols.sum())
        g.friction = [friction, 0.005, 0.0001]
    return spec.compile()


def _volume(p: Part) -> float:
    s = p.size
    if p.kind == G.mjGEOM_BOX:
        return 8 * s[0] * s[1] * s[2]
    if p.kind == G.mjGEOM_CYLINDER:
        return np.pi * s[0] ** 2 * 2 * s[1]
    if p.kind == G.mjGEOM_ELLIPSOID:
        return 4 / 3 * np.pi * s[0] * s[1] * s[2]
    if p.kind == G.mjGEOM_CAPSULE:
        return np.pi * s[0] ** 2 * 2 * s[1] + 4 / 3 * np.pi * s[0] ** 3
    return 1e-6


def render_views(phys: GraspPhysics, n_views: int, n_points: int, rng: np.random.Generator,
                 rays: int = 96) -> np.ndarray:
    """(V', n_points, 3) partial clouds from random viewpoints (views with < 64 hits dropped)."""
    m, d = phys.m, phys.d
    mujoco.mj_resetData(m, d)
    d.qpos[phys.obj_joint_qpos:phys.obj_joint_qpos + 7] = [0, 0, 0, 1, 0, 0, 0]
    d.qpos[phys.hand_qpos:phys.hand_qpos + 3] = [10.0, 10.0, 10.0]  # out of sight
    mujoco.mj_forward(m, d)
    out = []
    for _ in range(n_views * 2):
        v = rng.normal(size=3)
        eye = v / np.linalg.norm(v) * rng.uniform(0.5, 1.0)
        target = rng.normal(0.0, 0.01, 3)
        pts = object_cloud(m, d, phys.obj_geoms, eye, target, rays, rays, fov_deg=22.0)
        if len(pts) < 64:
            continue
        idx = rng.choice(len(pts), n_points, replace=len(pts) < n_points)
        pts = pts[idx] + rng.normal(0.0, 0.001, (n_points, 3)).astype(np.float32)  # depth noise
        out.append(pts)
        if len(out) == n_views:
            break
    return np.asarray(out, np.float32).reshape(-1, n_points, 3)


def _rot_noise(rng: np.random.Generator, max_deg: float, n: int) -> np.ndarray:
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    ang = np.radians(rng.uniform(0, max_deg, n))
    K = np.zeros((n, 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    K = K - K.transpose(0, 2, 1)
    s, c = np.sin(ang)[:, None, None], np.cos(ang)[:, None, None]
    return np.eye(3) + s * K + (1 - c) * K @ K


def candidate_grasps(full_cloud: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 4, 4) grasps to label: half analytic, a third perturbed analytic, the rest random."""
    params = analytic.AnalyticParams(max_object_points=1500, pair_samples=160, tangent_samples=120,
                                     prefer_robot_side=0.0, prefer_away_from_hand=0.0, n_approach=8,
                                     viewpoint=None)
    frame = analytic.prepare_frame(full_cloud, np.zeros((0, 3)), None, params, rng)
    good, _, _ = analytic.sample(frame, n, rng, params)
    n_good = min(len(good), n // 2)
    if n_good:
        good = good[rng.permutation(len(good))[:n_good]]
    n_pert = min(n // 3, max(n_good, 1)) if n_good else 0
    out = [good[:n_good]]
    if n_pert:
        base = good[rng.integers(n_good, size=n_pert)].copy()
        base[:, :3, :3] = base[:, :3, :3] @ _rot_noise(rng, 30.0, n_pert)
        base[:, :3, 3] += rng.uniform(-0.03, 0.03, (n_pert, 3))
        out.append(base)
    n_rand = n - n_good - n_pert
    if n_rand:
        pts = full_cloud[rng.integers(len(full_cloud), size=n_rand)]
        R = _rot_noise(rng, 180.0, n_rand)
        T = np.tile(np.eye(4), (n_rand, 1, 1))
        T[:, :3, :3] = R
        T[:, :3, 3] = pts - 0.0854 * R[:, :, 2] + rng.normal(0, 0.01, (n_rand, 3))
        out.append(T)
    return np.concatenate(out)


@dataclass(frozen=True)
class DatasetArgs:
    shapes: int = 48
    grasps: int = 120
    views: int = 8
    points: int = 1024
    seed: int = 0


def generate(args: DatasetArgs, out_path: str | Path, progress: bool = True) -> dict:
    """Write the dataset to out_path (.npz); returns a summary (positives share per kind)."""
    from tqdm import tqdm

    rng = np.random.default_rng(args.seed)
    clouds, grasps, labels, kinds = [], [], [], []
    bar = tqdm(total=args.shapes * args.grasps, desc="physics tests", disable=not progress, unit="grasp")
    s = 0
    while len(kinds) < args.shapes:
        kind = KINDS[s % len(KINDS)]
        s += 1
        parts = random_shape(kind, rng)
        model = build_world(parts, float(rng.uniform(0.05, 0.4)), float(rng.uniform(0.6, 1.0)))
        phys = GraspPhysics(model)
        views = render_views(phys, args.views, args.points, rng)
        if len(views) < args.views:
            continue
        full = views.reshape(-1, 3)
        cand = candidate_grasps(full, args.grasps, rng)
        ok = phys.test_many(cand, progress=bar.update)
        clouds.append(views)
        grasps.append(cand.astype(np.float32))
        labels.append(ok.astype(np.uint8))
        kinds.append(kind)
        bar.set_postfix(shape=kind, positives=f"{ok.mean():.2f}")
    bar.close()
    np.savez_compressed(out_path, clouds=np.stack(clouds), grasps=np.stack(grasps), labels=np.stack(labels),
                        kinds=np.array(kinds), meta=json.dumps(asdict(args)))
    lab = np.stack(labels)
    return {"shapes": len(kinds), "grasps": int(lab.size), "positives": float(lab.mean()),
            "per_kind": {k: float(lab[np.array(kinds) == k].mean()) for k in sorted(set(kinds))}}
