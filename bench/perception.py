"""Benchmark of the perception stage: segmentation quality on frames with ground truth, and
speed from decoding the RGBD frame to encoding the clouds (what the service does per frame,
without the zenoh transport, which bench/bus.py measures).

    .venv/bin/python bench/perception.py                         # synthetic frames (no sim needed)
    .venv/bin/python bench/perception.py --recording a.mcap b.mcap   # held-out sim episodes recorded with --truth

Prints one JSON object. Per segmenter (the light and ResNet-50 FCNs; the light one, gated to
the skeleton's neighbourhood, OR'd with the skeleton capsules: the service default, also shown
ungated; and the non-learned depth fallback): ``hand_iou`` (hand points, crop-level),
``hand_as_object`` (share of true hand points labelled object), ``object_kept`` (share of true
object points published as object), ``object_cloud_background`` (share of the published object
cloud's points that the sim's truth labels background: depth read where neither hand nor object
is, e.g. round a silhouette), ``fps_360p`` / ``fps_720p`` and ``p50_ms`` (360p). A network
without a trained checkpoint is timed with random weights and its quality fields are null.
Top-level fields repeat the service's default segmenter (the light net when its checkpoint
exists, else the fallback).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from common import codec  # noqa: E402
from common import messages as m  # noqa: E402
from common.service import load_service_config  # noqa: E402
from services.perception import synthetic as syn  # noqa: E402
from services.perception.config import DEFAULT_MODEL, NetConfig, PerceptionConfig  # noqa: E402
from services.perception.pipeline import Extractor  # noqa: E402
from services.perception.segment import DepthSegmenter, NetSegmenter, UnionSegmenter, make_segmenter  # noqa: E402

BACKGROUND, HAND, OBJECT, ROBOT = 0, 1, 2, 3  # sim/truth labels (common.messages.GroundTruth)


def synthetic_frames(width: int, height: int, n: int, seed: int):
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        scene = syn.random_hand_scene(rng, with_object=True)
        frame, body, lab = syn.frame_messages(scene, width, height, stamp_ns=(k + 1) * 10**8)
        out.append((codec.encode(frame), body, lab, None))
    return out


def recording_frames(path: Path, limit: int, every: int = 1):
    """(encoded rgbd, body, truth labels, robot q or None) of a recording with sim/truth."""
    from services.perception.labels import paired_frames, read_recording, read_robot_states

    states = read_robot_states(path)
    bodies, stream = read_recording(path)
    out = []
    for k, (frame, body, truth) in enumerate(paired_frames(stream, bodies)):
        if truth is None or k % every:
            continue
        out.append((codec.encode(frame), body, truth, states.q_at(frame.header.stamp_ns)))
        if len(out) >= limit:
            break
    return out


def quality(ex: Extractor, frames) -> dict:
    tp = fp = fn = 0
    hand_total = hand_as_obj = obj_total = obj_kept = 0
    reasons: dict[str, int] = {}
    robot_total = robot_kept = 0
    cloud_total = cloud_background = 0
    for data, body, truth, q in frames:
        frame = codec.decode(data, m.RgbdFrame)
        res = ex.process(frame, body, q)
        reasons[res.reason or "published"] = reasons.get(res.reason or "published", 0) + 1
        if res.pixels is None:
            continue
        rows, cols = res.roi.to_image(res.pixels).T
        t = truth[rows, cols]
        pred_hand = res.is_hand
        tp += int((pred_hand & (t == HAND)).sum())
        fp += int((pred_hand & (t != HAND)).sum())
        fn += int((~pred_hand & (t == HAND)).sum())
        hand_total += int((t == HAND).sum())
        hand_as_obj += int((~pred_hand & res.kept & (t == HAND)).sum())
        obj_total += int((t == OBJECT).sum())
        obj_kept += int((~pred_hand & res.kept & (t == OBJECT)).sum())
        robot_total += int((t == ROBOT).sum())
        in_cloud = ~pred_hand & res.kept
        cloud_total += int(in_cloud.sum())
        cloud_background += int((in_cloud & (t == BACKGROUND)).sum())
        robot_kept += int((~pred_hand & res.kept & (t == ROBOT)).sum())
    return {
        "hand_iou": tp / max(tp + fp + fn, 1),
        "hand_as_object": hand_as_obj / max(hand_total, 1),
        "object_kept": obj_kept / max(obj_total, 1),
        "robot_as_object": robot_kept / max(robot_total, 1) if robot_total else None,
        "object_cloud_background": cloud_background / max(cloud_total, 1),
        "frames": reasons,
    }


def speed(ex: Extractor, frames, repeats: int) -> dict:
    """Decode -> process -> build and encode the clouds message, per frame."""
    times = []
    for r in range(repeats):
        for data, body, _, q in frames:
            t0 = time.perf_counter()
            frame = codec.decode(data, m.RgbdFrame)
            res = ex.process(frame, body, q)
            if res.reason is None:
                codec.encode(res.message(m.Header(stamp_ns=frame.header.stamp_ns,
                                                  source_stamp_ns=frame.header.stamp_ns), None))
            times.append(time.perf_counter() - t0)
    t = np.array(times[len(frames):] if repeats > 1 else times)  # first pass warms up
    return {"fps": float(1.0 / t.mean()), "p50_ms": float(np.median(t) * 1e3), "p99_ms": float(np.percentile(t, 99) * 1e3)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--recording", type=Path, nargs="+",
                    help="held-out MCAP file(s) with camera/rgbd, camera/body and sim/truth (and robot/state)")
    ap.add_argument("--light", type=Path, default=DEFAULT_MODEL, help="light checkpoint")
    ap.add_argument("--resnet50", type=Path, default=DEFAULT_MODEL.with_name("hand_resnet50.pt"))
    ap.add_argument("--frames", type=int, default=12, help="frames per recording (or synthetic frames)")
    ap.add_argument("--every", type=int, default=1, help="use every N-th frame of the recording")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads (the service's net.threads)")
    ap.add_argument("--skip-resnet50", action="store_true")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="perception config override for the segmenters built from the config (the depth fallback "
                         "and the service default), e.g. depth_seg.forearm_elbow_radius_m=0.07")
    ap.add_argument("--union", nargs="*", default=[], metavar="FINGER,PALM",
                    help="also score the light net OR'd with skeleton capsules of these radii (m), e.g. 0.025,0.045")
    args = ap.parse_args(argv)

    import torch

    torch.set_num_threads(args.threads)
    from services.perception.net import HandSegNet, save_checkpoint

    if args.recording:
        qual_frames = [f for r in args.recording for f in recording_frames(r, args.frames, args.every)]
        source = "held-out sim recordings: " + ", ".join(str(r) for r in args.recording)
    else:
        qual_frames = synthetic_frames(640, 360, args.frames, seed=100)
        source = "synthetic ray-cast frames (services/perception/synthetic.py); no sim episodes"
    speed_frames = {"360p": synthetic_frames(640, 360, 4, seed=200) if args.recording is None else qual_frames[:8],
                    # 720p from the synthetic renderer in both cases (a 720p sim recording can be passed as --recording)
                    "720p": synthetic_frames(1280, 720, 4, seed=300)}
    base = load_service_config(PerceptionConfig, None, args.set)
    crop = base.crop
    robot_distance = None
    if any(f[3] is not None for f in qual_frames):
        from common.robot.collision import SphereModel
        from services.perception.pipeline import sphere_robot_distance

        robot_distance = sphere_robot_distance(SphereModel().spheres)
    tmp = Path(tempfile.mkdtemp(prefix="bench_perception_"))
    segmenters = {"depth_fallback": (make_segmenter(base.model_copy(update={"segmenter": "depth"})), True)}
    for arch, path in (("light", args.light), ("fpn_resnet50", args.resnet50)):
        if arch == "fpn_resnet50" and args.skip_resnet50:
            continue
        trained = Path(path).is_file()
        if not trained:
            path = tmp / f"{arch}_random.pt"
            save_checkpoint(path, HandSegNet(arch), 160, {"note": "random weights, timing only"})
        segmenters[arch] = (NetSegmenter(path, "cpu", threads=args.threads), trained)
        if arch == "light":  # the service's default: the net's mask, gated, OR the skeleton capsules
            nc = NetConfig()
            net_cfg = base.net.model_copy(update={"checkpoint": path, "device": "cpu", "threads": args.threads})
            segmenters["light+skeleton"] = (make_segmenter(base.model_copy(update={"segmenter": "net", "net": net_cfg})),
                                            trained)
            segmenters["light+skeleton(ungated)"] = (UnionSegmenter(segmenters[arch][0], DepthSegmenter(
                nc.union_finger_radius_m, nc.union_palm_radius_m)), trained)
            for radii in args.union:  # candidate radii for the service's union (config net.union_*)
                f, p = (float(x) for x in radii.split(","))
                segmenters[f"light+skeleton({f:g},{p:g})"] = (UnionSegmenter(segmenters[arch][0], DepthSegmenter(f, p)),
                                                           trained)
    out: dict = {"source": source, "threads": args.threads, "cpu_count": os.cpu_count(), "overrides": args.set,
                 "segmenters": {}}
    for name, (seg, trained) in segmenters.items():
        ex = Extractor(seg, crop, robot_distance=robot_distance)
        row: dict = {"trained": trained}
        q = quality(ex, qual_frames) if trained else {"hand_iou": None, "hand_as_object": None, "object_kept": None,
                                                      "object_cloud_background": None}
        row["frames_used"] = len(qual_frames)
        row.update(q)
        for res_name, frames in speed_frames.items():
            sp = speed(ex, frames, args.repeats)
            row[f"fps_{res_name}"] = sp["fps"]
            row[f"p50_ms_{res_name}"] = sp["p50_ms"]
        row["p50_ms"] = row["p50_ms_360p"]
        if torch.cuda.is_available() and name in ("light", "fpn_resnet50"):
            ckpt = args.light if name == "light" else args.resnet50
            if not Path(ckpt).is_file():
                ckpt = tmp / f"{name}_random.pt"
            exc = Extractor(NetSegmenter(ckpt, "cuda"), crop, robot_distance=robot_distance)
            row["fps_720p_cuda"] = speed(exc, speed_frames["720p"], args.repeats)["fps"]
        out["segmenters"][name] = row
    default = "light+skeleton" if segmenters.get("light", (None, False))[1] else "depth_fallback"
    out["default_segmenter"] = default
    for k in ("hand_iou", "hand_as_object", "object_kept", "object_cloud_background", "fps_360p", "fps_720p", "p50_ms"):
        out[k] = out["segmenters"][default][k]
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
