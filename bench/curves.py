"""Tracing time against detection time (issue 16: tracing adds at most 15 % to detect).

    python bench/curves.py [--sizes 100000] [--shapes 5,3,7] [--repeats 5]

Per size and generated part (``mslcore.synthetic``, uniformly sampled, shape seeds ``--shapes``),
in one process after a warm-up: the median over ``--repeats`` runs of ``detect`` (full
resolution), of ``trace_curves`` on its detection, and of a cKDTree k=7 query of the same points
(the machine-independent floor the other benchmarks quote). Prints a markdown table and, per
part, the sharp-point count and the curves traced.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
from scipy.spatial import cKDTree


def timed(function, repeats: int):
    runs, answer = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        answer = function()
        runs.append(time.perf_counter() - start)
    return statistics.median(runs), answer


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--sizes", default="100000")
    parser.add_argument("--shapes", default="5,3,7")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()

    from mslcore.curves import trace_curves
    from mslcore.model import load_model
    from mslcore.pipeline import detect
    from mslcore.synthetic import make_mesh

    model = load_model()
    warm = np.random.default_rng(0).random((3000, 3)) * [1, 1, 0.01]
    trace_curves(warm, detect(warm, model=model))  # compiles and loads everything once
    print("| points | shape | sharp | curves | detect s | trace s | trace / detect | k=7 kNN s |")
    print("|---|---|---|---|---|---|---|---|")
    for n in (int(s) for s in args.sizes.split(",")):
        for shape in (int(s) for s in args.shapes.split(",")):
            mesh, _ = make_mesh(shape)
            points = np.asarray(mesh.sample(n, seed=shape), dtype=np.float64)
            detect_s, detection = timed(lambda: detect(points, model=model), args.repeats)
            trace_s, curves = timed(lambda: trace_curves(points, detection), args.repeats)
            knn_s, _ = timed(lambda: cKDTree(points).query(points, k=7, workers=-1), args.repeats)
            print(
                f"| {n:,} | {shape} | {detection.n_sharp:,} | {len(curves)} | {detect_s:.3f} | "
                f"{trace_s:.3f} | {100 * trace_s / detect_s:.1f} % | {knn_s:.3f} |"
            )


if __name__ == "__main__":
    main()
