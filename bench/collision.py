"""Collision-sphere benchmark: robot clearance from a 5000-point cloud, one and 200 configurations.

    .venv/bin/python bench/collision.py [--points 5000] [--batch 200] [--repeats 50]

The cloud is spread over the workspace in front of the robot (where the hand and object clouds
of a handover live). The k-d tree over it (PointIndex) is built once per cloud, as the planner
and control do (a cloud arrives at camera rate and is queried many times), and its build time is
reported on its own. Times are medians over `repeats`. Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

from common.robot.collision import PointIndex, SphereModel


def _median_ms(fn, repeats: int) -> float:
    fn()  # warm-up
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - start)
    return round(1e3 * float(np.median(samples)), 4)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=5000)
    parser.add_argument("--batch", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=50)
    args = parser.parse_args()

    model = SphereModel()
    rng = np.random.default_rng(0)
    points = rng.uniform([0.2, -0.5, 0.0], [0.9, 0.5, 0.8], (args.points, 3))
    Q = model.kin.random_configurations(args.batch, rng)
    index = PointIndex(points)
    q = Q[0]

    load = os.getloadavg()[0]
    print(json.dumps({
        "load_avg_1min": round(load, 2),
        "spheres": model.num_spheres,
        "points": args.points,
        "batch": args.batch,
        "one_q_5000_points_ms": _median_ms(lambda: model.signed_distance(q, index), args.repeats),
        "batch200_5000_points_ms": _median_ms(lambda: model.signed_distance_batch(Q, index), args.repeats),
        "batch200_5000_points_2_workers_ms": _median_ms(
            lambda: model.signed_distance_batch(Q, index, workers=2), args.repeats),
        "index_build_5000_points_ms": _median_ms(lambda: PointIndex(points), args.repeats),
        "one_q_per_sphere_distance_ms": _median_ms(lambda: model.per_sphere_distance(q, index), args.repeats),
        "self_collision_batch200_ms": _median_ms(lambda: model.self_collision_batch(Q), args.repeats),
    }))


if __name__ == "__main__":
    main()
