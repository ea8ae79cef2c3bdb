"""Where does a handover fail: in perception, or in grasping and the planner's checks?

    .venv/bin/python bench/truth_feasibility.py RECORDING.mcap [--every 8] [--frames 24]

RECORDING is an episode recorded with the sim's ground truth (`handover sim --truth` beside
`handover record`, as for bench/perception.py). Each sampled frame is turned into clouds twice:
by the perception service's default segmenter, and by the sim's truth labels (everything else
in the pipeline the same: crop, flying pixels, the robot self-filter). Each stream of clouds goes
through its own grasping pipeline, refined frame after frame as the service does, and every
frame's grasp set through the planner's feasibility oracle (bench/planner.py: every candidate,
IK from four seeds, no tick budget) on the robot configuration recorded then.

Prints one JSON object: per source (``default``, ``truth``), the frames with clouds, with grasps,
and with a feasible grasp, the median object points, and the oracle's rejections (its first
search) summed over the infeasible frames (a candidate is counted once per frame, under the
first check it fails). When ``truth``
finds no feasible grasp either, the segmentation is not what stops the episode.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from common import codec  # noqa: E402
from common import messages as m  # noqa: E402

OBJECT = 2  # sim/truth label (common.messages.GroundTruth)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("recording", type=Path, help="MCAP recorded with sim/truth")
    ap.add_argument("--every", type=int, default=8, help="use every k-th frame with truth (default 8)")
    ap.add_argument("--frames", type=int, default=24, help="at most this many frames (default 24)")
    ap.add_argument("--crop", action="append", default=[], metavar="KEY=VALUE",
                    help="perception crop setting for both sources, e.g. --crop hole_fill=false (repeatable)")
    args = ap.parse_args(argv)

    import torch

    torch.set_num_threads(1)
    import perception as perception_bench
    import planner as planner_bench
    from services.grasping.config import GraspingConfig
    from services.grasping.pipeline import pipeline_from_config
    from services.perception.config import PerceptionConfig
    from services.perception.pipeline import Extractor, TipFilter
    from services.perception.segment import Segmenter, make_segmenter
    from services.perception.service import robot_distance_model
    from services.planner.config import PlannerConfig
    from services.planner.planner import Planner

    class TruthSegmenter(Segmenter):
        """The sim's labels of the crop's region, at the crop's resolution: everything but the
        object is hand (a depth reading at a silhouette can be labelled background; before the
        hole filling's fix, 21 Dec, a ring of them round the hand was a third of the object
        cloud here, and "truth" fed grasping points that were not on the object)."""

        name = "truth"
        labels: np.ndarray | None = None

        def mask(self, inp):
            t = self.labels[inp.roi.slices]
            h, w = inp.depth_m.shape
            if t.shape != (h, w):
                t = cv2.resize(t.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST)
            return t != OBJECT

    frames = perception_bench.recording_frames(args.recording, args.frames, args.every)
    if not frames:
        print(f"{args.recording}: no frames with sim/truth (record with `handover sim --truth`)", file=sys.stderr)
        return 2
    cfg = PerceptionConfig()
    if args.crop:
        sets = dict(kv.split("=", 1) for kv in args.crop)
        cfg = cfg.model_copy(update={"crop": cfg.crop.model_validate({**cfg.crop.model_dump(), **sets})})
    truth = TruthSegmenter()
    dist = robot_distance_model()
    sources = {
        "default": Extractor(make_segmenter(cfg), cfg.crop, cfg.self_filter, dist,
                             TipFilter(cfg.crop.fingertip_smoothing, cfg.crop.fingertip_reset_m)),
        "truth": Extractor(truth, cfg.crop, cfg.self_filter, dist, None),
    }
    grasping = {k: pipeline_from_config(GraspingConfig()) for k in sources}
    planner = Planner(PlannerConfig())
    rng = np.random.default_rng(0)
    out = {k: {"frames": 0, "with_clouds": 0, "with_grasps": 0, "feasible": 0, "object_points": [],
               "rejected": {}} for k in sources}
    for data, body, labels, q in frames:
        frame = codec.decode(data, m.RgbdFrame)
        truth.labels = labels
        for name, ex in sources.items():
            row = out[name]
            row["frames"] += 1
            res = ex.process(frame, body, q)
            if res.reason:
                continue
            row["with_clouds"] += 1
            row["object_points"].append(len(res.object_points))
            st = grasping[name].process(res.object_points, res.hand_points, res.palm_base,
                                        cfg.crop.radius_m).state
            if not len(st.poses) or q is None:
                continue
            row["with_grasps"] += 1
            n = min(len(st.poses), 100)
            stamp = m.Header(stamp_ns=frame.header.stamp_ns)
            gs = m.GraspSet(header=stamp, poses=st.poses[:n], scores=st.scores[:n].astype(np.float32),
                            ids=st.ids[:n], widths=st.widths[:n].astype(np.float32))
            cl = res.message(stamp, cfg.crop.radius_m)
            if planner_bench.oracle_feasible(planner, gs, cl, q, rng, rejected=row["rejected"]):
                row["feasible"] += 1
    for row in out.values():
        pts = row.pop("object_points")
        row["object_points_p50"] = int(np.median(pts)) if pts else 0
    print(json.dumps({"recording": str(args.recording), **out}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
