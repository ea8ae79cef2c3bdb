"""`handover grasping ...`: GraspNet data, training and evaluation.

    handover grasping dataset --out data/grasping/train.npz --shapes 64 --grasps 100
    handover grasping train --data data/grasping/train.npz --out services/grasping/models/graspnet.pt
    handover grasping eval --data data/grasping/val.npz

`dataset` builds procedural shapes (never the benchmark objects), renders partial clouds and
labels grasps with the MuJoCo physics test (services/grasping/dataset.py); `train` fits the VAE
sampler and both evaluators (services/grasping/graspnet.py) with a progress bar; `eval` reports
the evaluators' accuracy and average precision on a held-out file, beside the analytic score.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time


def _dataset(args: argparse.Namespace) -> int:
    from services.grasping.dataset import DatasetArgs, generate

    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    t0 = time.time()
    summary = generate(DatasetArgs(shapes=args.shapes, grasps=args.grasps, views=args.views,
                                   points=args.points, seed=args.seed), args.out, progress=not args.quiet)
    summary["seconds"] = round(time.time() - t0, 1)
    summary["out"] = args.out
    print(json.dumps(summary))
    return 0


def _train(args: argparse.Namespace) -> int:
    from services.grasping.graspnet import TrainArgs, train

    summary = train(TrainArgs(data=args.data, out=args.out, steps=args.steps, batch_clouds=args.batch_clouds,
                              grasps_per_cloud=args.grasps_per_cloud, lr=args.lr, seed=args.seed,
                              threads=args.threads, full_steps=args.full_steps, size=args.size,
                              device=args.device),
                    progress=not args.quiet)
    print(json.dumps(summary))
    return 0


def _eval(args: argparse.Namespace) -> int:
    from services.grasping.graspnet import evaluate_checkpoint

    print(json.dumps(evaluate_checkpoint(args.data, args.checkpoint, device=args.device,
                                         max_clouds=args.max_clouds, threads=args.threads)))
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="handover grasping", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)

    d = sub.add_parser("dataset", help="procedural shapes, partial clouds, physics-labelled grasps -> .npz")
    d.add_argument("--out", required=True, help="output .npz")
    d.add_argument("--shapes", type=int, default=64, help="number of random shapes (cycled over the kinds)")
    d.add_argument("--grasps", type=int, default=100, help="grasps labelled per shape")
    d.add_argument("--views", type=int, default=8, help="partial clouds rendered per shape")
    d.add_argument("--points", type=int, default=1024, help="points per cloud")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--quiet", action="store_true", help="no progress bar")
    d.set_defaults(fn=_dataset)

    t = sub.add_parser("train", help="train the VAE sampler and the evaluators on a dataset")
    t.add_argument("--data", required=True, help="a .npz from `handover grasping dataset`")
    t.add_argument("--out", required=True, help="checkpoint to write (.pt)")
    t.add_argument("--steps", type=int, default=1500, help="optimiser steps of the shared-encoder models")
    t.add_argument("--full-steps", type=int, default=300,
                   help="optimiser steps of the paper's per-grasp evaluator (0 = skip it)")
    t.add_argument("--batch-clouds", type=int, default=8, help="clouds per batch")
    t.add_argument("--grasps-per-cloud", type=int, default=32, help="grasps per cloud per batch")
    t.add_argument("--lr", type=float, default=1e-3)
    t.add_argument("--size", choices=("paper", "small"), default="paper",
                   help="paper: REFERENCES.md's layer sizes; small: a quarter of the widths")
    t.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    t.add_argument("--device", default="cpu", help="cpu | cuda[:N] | auto")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    t.set_defaults(fn=_train)

    e = sub.add_parser("eval", help="evaluator accuracy / average precision on a held-out dataset")
    e.add_argument("--data", required=True)
    e.add_argument("--checkpoint", default=None, help="default: the shipped checkpoint")
    e.add_argument("--max-clouds", type=int, default=64)
    e.add_argument("--threads", type=int, default=2)
    e.add_argument("--device", default="cpu")
    e.set_defaults(fn=_eval)

    args = p.parse_args(argv)
    return int(args.fn(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
