"""How long do grasps live on real handover clouds? Replays recorded clouds through grasping.

    .venv/bin/python bench/grasp_lifetimes.py runs/eval-*/ours/eval.mcap
    .venv/bin/python bench/grasp_lifetimes.py REC.mcap --set hand_frames_to_drop=1 --set low_frames_to_drop=2

bench/grasping.py measures the refinement on the sim's objects held by a still, clean hand; this
measures it on what the perception service really published during a recorded evaluation
(`handover eval ... --record`): the hand cloud's edge flickering with the segmentation, the
giver's tremor, the robot's arm coming into view. Every episode's `perception/clouds` go, in
order, through a fresh pipeline built from `GraspingConfig` (with the `--set` overrides), as the
service would refine them, and the published set (the best `publish_best` of the grasps clear of
the hand) is followed from cloud to cloud.

Prints one JSON object: ``clouds`` replayed, ``retention`` (share of the previous cloud's
published ids published again), ``best_kept`` (the best grasp's id the same as on the previous
cloud), ``published_median`` and ``empty_share`` (clouds with no grasp published),
``top_score_median``, and ``lifetime_s`` (median, p75, p90: first to last cloud an id was
published in, per id), overall and per scenario.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from common.geometry import pose_to_matrix  # noqa: E402
from common.recording import read_messages  # noqa: E402
from services.grasping.config import GraspingConfig  # noqa: E402
from services.grasping.pipeline import check_cloud, pipeline_from_config  # noqa: E402


class Tally:
    """Cloud-to-cloud bookkeeping of one group of episodes."""

    def __init__(self) -> None:
        self.retained: list[float] = []
        self.best_kept: list[bool] = []
        self.published: list[int] = []
        self.top: list[float] = []
        self.lifetimes: list[float] = []

    def summary(self) -> dict:
        life = np.array(self.lifetimes) if self.lifetimes else np.zeros(1)
        pub = np.array(self.published) if self.published else np.zeros(1)
        return {
            "clouds": len(self.published),
            "retention": round(float(np.mean(self.retained)), 3) if self.retained else None,
            "best_kept": round(float(np.mean(self.best_kept)), 3) if self.best_kept else None,
            "published_median": float(np.median(pub)),
            "empty_share": round(float(np.mean(pub == 0)), 3),
            "top_score_median": round(float(np.median(self.top)), 3) if self.top else None,
            "lifetime_s": [round(float(np.percentile(life, q)), 3) for q in (50, 75, 90)],
        }


def replay(paths: list[Path], cfg: GraspingConfig) -> dict:
    total, per = Tally(), {}
    for path in paths:
        pl, scen, seen, prev, prev_best = None, None, {}, set(), None
        for r in read_messages(path, keys=["sim/episode", "perception/clouds"]):
            msg = r.decode()
            if r.key.endswith("sim/episode"):
                if msg.event == "start":
                    pl, scen, seen, prev, prev_best = pipeline_from_config(cfg), msg.scenario, {}, set(), None
                elif msg.event == "end" and pl is not None:
                    life = [t1 - t0 for t0, t1 in seen.values()]
                    total.lifetimes += life
                    per.setdefault(scen, Tally()).lifetimes += life
                    pl = None
                continue
            if pl is None:
                continue
            obj, hand = np.asarray(msg.object_points), np.asarray(msg.hand_points)
            if check_cloud(obj, hand, pl.params) is not None:
                continue  # the service rejects it too
            res = pl.process(obj, hand, pose_to_matrix(msg.palm), msg.crop_radius_m)
            ids = res.state.ids[: cfg.publish_best].tolist()
            t = msg.header.stamp_ns * 1e-9
            for g in ids:
                seen[g] = (seen.get(g, (t, t))[0], t)
            cur = set(ids)
            for tally in (total, per.setdefault(scen, Tally())):
                if prev:
                    tally.retained.append(len(cur & prev) / len(prev))
                if ids:
                    if prev_best is not None:
                        tally.best_kept.append(ids[0] == prev_best)
                    tally.top.append(float(res.state.scores[0]))
                tally.published.append(len(ids))
            if ids:
                prev_best = ids[0]
            prev = cur
    return {**total.summary(), "per_scenario": {k: v.summary() for k, v in sorted(per.items())}}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("recordings", type=Path, nargs="+", help="MCAPs of `handover eval --record` or `handover demo`")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="GraspingConfig override, e.g. --set hand_frames_to_drop=1 (repeatable)")
    args = ap.parse_args(argv)
    missing = [str(p) for p in args.recordings if not p.is_file()]
    if missing:
        ap.error(f"no such recording: {', '.join(missing)}")
    sets = dict(kv.split("=", 1) for kv in args.set)
    cfg = GraspingConfig.model_validate({**GraspingConfig().model_dump(), **sets})
    out = {"recordings": [str(p) for p in args.recordings], "overrides": sets, **replay(args.recordings, cfg)}
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
