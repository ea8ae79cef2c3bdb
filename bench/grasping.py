"""Benchmark of the grasping stage on the sim's 28 paper objects held in front of the robot.

    .venv/bin/python bench/grasping.py                 # everything (a few minutes on 2 cores)
    .venv/bin/python bench/grasping.py --objects 6 --no-bus

Scene per object (services/sim/objects.py builds it; the physics test is services/grasping/
physics.py): the object in a seeded "held" pose in the handover zone (0.6 m in front of the
robot, 0.4 m up, random yaw, tilt up to 30 degrees); its partial cloud ray-cast from the sim's
camera position (0.30, -0.85, 0.50) with 2 mm depth noise and a fresh noise draw each frame; a
palm-sized slab of hand points pressed against the object's far side (+x, where the giver
stands), with the palm pose at its centre. The giver's fingers do not occlude the object here
(no human model): a lighter scene than the full sim, so the numbers isolate the grasping stage.

`--scene crop` (the default since 22 Dec) gives grasping what the perception service gives it:
the palm pressed against the object's real far side (ray-cast from the giver's side), and the
object cloud cropped to the 20 cm sphere about it, with that radius in the message, from a
camera wide enough that only the sphere cuts the object. `--scene window` is the scene of the
figures before: the palm 2 cm past the farthest *seen* point (inside a box seen on one face, far
behind a tilted sheet), and the cloud cut by an 18-degree camera window, which the grasping
stage is never told about (large objects: towel, pillow, T-shirt, newspaper).

Fields (one JSON object):
- top10_success_<method>: share of the 10 best grasps after 6 refined frames that hold the
  object in the physics test (close, lift, shake), mean over objects; analytic, graspnet (VAE
  sampler + fast evaluator), graspnet_analytic (analytic sampler + fast evaluator);
- hand_collisions: grasps published (best 100 per frame, every frame) whose open gripper touches
  a hand point, default method; hand_collisions_by_method likewise per method;
- jitter_cm, jitter_deg: mean motion of the best grasp between consecutive frames, object
  still (so base = object frame), default method; jitter_cm_resample / jitter_deg_resample: the
  same when the set is sampled anew every frame (no refinement: the paper's motivation);
- hz_200: refinement steps per second (1 / median step time) of the default configuration with
  200 grasps; hz_200_graspnet_fast: the fast GraspNet evaluator; hz_200_graspnet: the paper's
  per-grasp PointNet++ evaluator (hz_200_graspnet_cuda where CUDA exists);
- p50_ms / p99_ms: cloud in to grasps out through a real handover-grasping process on zenoh
  loopback (publish perception/clouds, receive grasping/grasps with that source stamp).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from common.geometry import make_transform, matrix_to_pose, rotation_angle  # noqa: E402
from common.robot import gripper as gr  # noqa: E402
from services.grasping import physics  # noqa: E402
from services.grasping.config import GraspingConfig  # noqa: E402
from services.grasping.pipeline import PipelineParams, check_cloud, pipeline_from_config  # noqa: E402
from services.perception.config import CropConfig  # noqa: E402

CAMERA = np.array([0.30, -0.85, 0.50])
ZONE = np.array([0.60, 0.0, 0.40])
GIVER = ZONE + np.array([0.90, 0.0, 0.0])  # a second view from the giver's side finds the far side
CROP_RADIUS = CropConfig().radius_m  # the perception service's crop sphere (20 cm, the paper's)
SCENES = {"crop": (36.0, 320), "window": (18.0, 160)}  # camera field of view (deg) and pixels
DEFAULT = "analytic"


def _rot(axis, ang):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(ang) * K + (1 - np.cos(ang)) * K @ K


class Scene:
    """One sim object in its held pose: physics world, clouds, hand slab."""

    def __init__(self, name: str, rng: np.random.Generator, scene: str = "crop"):
        from services.sim import objects

        self.name = name
        self.fov_deg, self.pixels = SCENES[scene]
        self.crop_radius = CROP_RADIUS if scene == "crop" else None
        spec = physics.new_spec()
        self.handle = objects.add_object(spec, spec.worldbody, objects.get_object(name), name="object")
        self.model = spec.compile()
        self.phys = physics.GraspPhysics(self.model)
        yaw = rng.uniform(-np.pi, np.pi)
        tilt = np.radians(rng.uniform(0, 30))
        R = _rot([0, 0, 1], yaw) @ _rot([1, 0, 0], tilt)
        self.pose = make_transform(R, ZONE)
        self.rng = rng
        self.palm = None
        clean = self._cast(noise=0.0)
        if len(clean) >= 40:
            # a palm slab against the far side (+x) of the object, at its middle height
            c = np.array([clean[:, 0].max() + 0.02, clean[:, 1].mean(), clean[:, 2].mean() - 0.02])
            if self.crop_radius is not None:
                # ... on the object's own far side, seen from the giver: the point there nearest
                # the line through the seen middle, 2 cm out from it
                far = self._cast(noise=0.0, eye=GIVER)
                if len(far):
                    k = np.argmin(np.linalg.norm(far[:, 1:] - c[1:], axis=1))
                    c = far[k] + np.array([0.02, 0.0, 0.0])
            g = np.stack(np.meshgrid(np.linspace(-0.01, 0.01, 3), np.linspace(-0.04, 0.04, 12),
                                     np.linspace(-0.045, 0.045, 14), indexing="ij"), -1).reshape(-1, 3)
            self.hand = (g + c).astype(np.float32)
            self.palm = make_transform(np.eye(3), c)
            clean = self._crop(clean)
        self.ok = len(clean) >= 40

    def _place(self) -> None:
        """Object at its held pose, the test hand out of sight (physics tests move both)."""
        m, d = self.model, self.phys.d
        mujoco.mj_resetData(m, d)
        d.qpos[self.phys.obj_joint_qpos:self.phys.obj_joint_qpos + 3] = self.pose[:3, 3]
        d.qpos[self.phys.obj_joint_qpos + 3:self.phys.obj_joint_qpos + 7] = physics.matrix_to_quat(self.pose[:3, :3])
        d.qpos[self.phys.hand_qpos:self.phys.hand_qpos + 3] = [10.0, 10.0, 10.0]
        mujoco.mj_forward(m, d)

    def _cast(self, noise: float, eye: np.ndarray = CAMERA) -> np.ndarray:
        self._place()
        eye = eye + (self.rng.normal(0, 0.002, 3) if noise else 0.0)
        pts = physics.object_cloud(self.model, self.phys.d, self.phys.obj_geoms, eye, ZONE, self.pixels,
                                   self.pixels, fov_deg=self.fov_deg)
        if noise and len(pts):
            ray = pts - eye
            ray /= np.linalg.norm(ray, axis=1, keepdims=True)
            pts = pts + ray * self.rng.normal(0, noise, (len(pts), 1))
        return pts.astype(np.float32)

    def _crop(self, pts: np.ndarray) -> np.ndarray:
        """What perception publishes: the points within the crop sphere about the palm."""
        if self.crop_radius is None or self.palm is None:
            return pts
        return pts[np.linalg.norm(pts - self.palm[:3, 3], axis=1) < self.crop_radius]

    def cloud(self) -> np.ndarray:
        """A fresh noisy view; re-cast (rarely needed) until the service would accept it."""
        for _ in range(5):
            pts = self._crop(self._cast(noise=0.002))
            if check_cloud(pts, self.hand, PipelineParams()) is None:
                return pts
        return self._crop(self._cast(noise=0.0))

    def process(self, pl, cloud: np.ndarray):
        """One frame through the pipeline, as the service calls it (crop radius included)."""
        return pl.process(cloud, self.hand, self.palm, self.crop_radius)

    def success(self, grasps: np.ndarray) -> np.ndarray:
        return self.phys.test_many(grasps, object_pose=self.pose)


# `--set` overrides of the grasping config (GraspingConfig fields), applied to every method
OVERRIDES: dict = {}


def _cfg(method: str, device: str = "cpu", **kw) -> GraspingConfig:
    sampler, evaluator = {"analytic": ("analytic", "analytic"), "graspnet": ("graspnet", "graspnet"),
                          "graspnet_analytic": ("analytic", "graspnet"),
                          "graspnet_full": ("analytic", "graspnet_full")}[method]
    return GraspingConfig(**dict(OVERRIDES, sampler=sampler, evaluator=evaluator, device=device, **kw))


def run_method(scenes: list[Scene], method: str, frames: int = 6) -> dict:
    succ, hand_hits, steps = [], 0, []
    for k, sc in enumerate(scenes):
        pl = pipeline_from_config(_cfg(method, seed=k))
        res = None
        for f in range(frames):
            cloud = sc.cloud()
            t0 = time.perf_counter()
            res = sc.process(pl, cloud)
            if f:
                steps.append(time.perf_counter() - t0)
            top = res.state.poses[:100]
            if len(top):
                hand_hits += int(gr.gripper_collision(top, sc.hand).sum())
        top10 = res.state.poses[:10]
        succ.append(float(sc.success(top10).mean()) if len(top10) else 0.0)
    return {"top10_success": float(np.mean(succ)), "hand_collisions": hand_hits,
            "per_object": [round(s, 2) for s in succ], "step_ms_median": 1e3 * float(np.median(steps))}


def jitter(scenes: list[Scene], method: str, resample: bool, frames: int = 12) -> tuple[float, float]:
    cms, degs = [], []
    for k, sc in enumerate(scenes):
        pl = pipeline_from_config(_cfg(method, seed=100 + k))
        if resample:
            pl.params = type(pl.params)(**{**pl.params.__dict__, "resample_every_frame": True})
        prev = None
        for _ in range(frames):
            st = sc.process(pl, sc.cloud()).state
            if not len(st):
                prev = None
                continue
            best = st.poses[0]
            if prev is not None:
                cms.append(100 * np.linalg.norm(best[:3, 3] - prev[:3, 3]))
                # the hand is symmetric: a grasp and its 180-degree flip are the same grasp
                degs.append(np.degrees(min(rotation_angle(best[:3, :3], prev[:3, :3]),
                                           rotation_angle(gr.flip_about_z(best)[:3, :3], prev[:3, :3]))))
            prev = best
    return float(np.mean(cms)), float(np.mean(degs))


def rate(scene: Scene, method: str, steps: int, device: str = "cpu") -> tuple[float, int]:
    """Refinement steps per second with a full set of 200 grasps (resampling off while timed)."""
    from dataclasses import replace

    pl = pipeline_from_config(_cfg(method, device=device, n_grasps=200))
    pl.params = replace(pl.params, refine=replace(pl.params.refine, n_grasps=200, resample_below=200))
    for _ in range(8):  # top the set up to 200 (a sampling call may return fewer)
        if len(scene.process(pl, scene.cloud()).state) >= 200:
            break
    pl.params = replace(pl.params, refine=replace(pl.params.refine, resample_below=0, min_score=0.0))
    n = len(pl.state)
    if 0 < n < 200:
        # the sampler found fewer distinct grasps on this object: replicate them (5 mm apart) so
        # that 200 are refined; the cost per grasp is the same
        from services.grasping.refine import GraspState

        k = np.arange(200) % n
        poses = pl.state.poses[k].copy()
        poses[n:, :3, 3] += pl.rng.normal(0, 0.005, (200 - n, 3))
        pl.state = GraspState(poses, pl.state.scores[k], pl.state.widths[k], np.arange(200))
        pl.next_id = 200
        pl.best_id = None
        pl._smoothed = {}
    times = []
    for _ in range(steps):
        c = scene.cloud()
        t0 = time.perf_counter()
        scene.process(pl, c)
        times.append(time.perf_counter() - t0)
    return 1.0 / float(np.median(times)), len(pl.state)


def bus_latency(scene: Scene, n: int = 40) -> tuple[float, float]:
    from common import messages as m
    from common.bus import Bus, local_config
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    conf = Path(tempfile.mkdtemp()) / "z.json5"
    conf.write_text(json.dumps(local_config(port)))
    cell = f"bench{os.getpid()}"
    proc = subprocess.Popen([sys.executable, "-m", "services.grasping.service", "--zenoh-config", str(conf),
                             "--cell", cell, "--set", "rate_hz=500"], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    lat = []
    try:
        with Bus.open(conf, cell) as bus:
            sub = bus.subscribe("grasping/grasps", m.GraspSet, queue=8)
            pub = bus.publisher("perception/clouds", m.HandObjectClouds)
            deadline = time.time() + 30
            while "grasping" not in bus.live_services(0.5) and time.time() < deadline:
                time.sleep(0.2)
            for k in range(n + 3):
                stamp = time.time_ns()
                msg = m.HandObjectClouds(header=m.Header(stamp_ns=stamp, source_stamp_ns=stamp),
                                         hand_points=scene.hand, object_points=scene.cloud(),
                                         palm=matrix_to_pose(scene.palm), crop_radius_m=scene.crop_radius)
                t0 = time.perf_counter()
                pub.put(msg)
                while True:
                    g = sub.wait(2.0)
                    if g is None or g.header.source_stamp_ns == stamp:
                        break
                if g is not None and k >= 3:
                    lat.append(1e3 * (time.perf_counter() - t0))
                time.sleep(0.05)
    finally:
        proc.terminate()
        proc.wait(10)
    return float(np.percentile(lat, 50)), float(np.percentile(lat, 99))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--objects", type=int, default=28, help="how many of the 28 paper objects")
    ap.add_argument("--no-bus", action="store_true", help="skip the p50_ms measurement through a process")
    ap.add_argument("--no-graspnet", action="store_true", help="analytic only")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scene", choices=sorted(SCENES), default="crop",
                    help="crop: the service's input (20 cm crop about a palm on the far side); window: the scene before 22 Dec")
    ap.add_argument("--rates-only", action="store_true", help="only hz_200* and p50_ms (first object)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="grasping config override for every method, e.g. narrow_preference=0.3")
    args = ap.parse_args(argv)
    if args.set:
        from common.service import load_service_config

        base = load_service_config(GraspingConfig, None, args.set)
        OVERRIDES.update({k: getattr(base, k) for k in base.model_fields_set})
    import torch

    torch.set_num_threads(1)
    from services.sim.objects import PAPER_OBJECTS
    from services.grasping import graspnet

    rng = np.random.default_rng(args.seed)
    names = list(PAPER_OBJECTS[: args.objects])
    if args.rates_only:
        names = ["mayo_bottle"]
    scenes = [Scene(n, rng, args.scene) for n in names]
    skipped = [s.name for s in scenes if not s.ok]
    scenes = [s for s in scenes if s.ok]
    out: dict = {"scene": args.scene, "objects": len(scenes), "skipped_objects": skipped, "default": DEFAULT,
                 "overrides": args.set}
    have_gn = graspnet.DEFAULT_CHECKPOINT.is_file() and not args.no_graspnet
    methods = ["analytic"] + (["graspnet", "graspnet_analytic"] if have_gn else [])
    by = {}
    for meth in ([] if args.rates_only else methods):
        by[meth] = run_method(scenes, meth)
        out[f"top10_success_{meth}"] = by[meth]["top10_success"]
        print(meth, json.dumps(by[meth]), file=sys.stderr, flush=True)
    if not have_gn:
        out["top10_success_graspnet"] = None
    if by:
        out["hand_collisions"] = by[DEFAULT]["hand_collisions"]
        out["hand_collisions_by_method"] = {k: v["hand_collisions"] for k, v in by.items()}
        names = [s.name for s in scenes]
        out["per_object"] = {k: dict(zip(names, v["per_object"])) for k, v in by.items()}
    # rates and latency on an object the default sampler fills the set for (a bottle), so that
    # 200 grasps are really refined (a flat newspaper may give none)
    timed = next((sc for sc in scenes if sc.name == "mayo_bottle"), scenes[0])
    out["timed_object"] = timed.name
    if not args.rates_only:
        out["jitter_cm"], out["jitter_deg"] = jitter(scenes, DEFAULT, resample=False)
        out["jitter_cm_resample"], out["jitter_deg_resample"] = jitter(scenes, DEFAULT, resample=True)
    out["hz_200"], out["grasps_timed"] = rate(timed, DEFAULT, 15)
    if have_gn:
        out["hz_200_graspnet_fast"], _ = rate(timed, "graspnet_analytic", 10)
        out["hz_200_graspnet"], _ = rate(timed, "graspnet_full", 2)
        out["hz_200_graspnet_cuda"] = rate(timed, "graspnet_full", 5, "cuda")[0] if torch.cuda.is_available() else None
    if not args.no_bus:
        out["p50_ms"], out["p99_ms"] = bus_latency(timed)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
