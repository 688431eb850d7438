"""Tracing time against detection time (issue 16: tracing adds at most 15 % to detect).

    python bench/curves.py [--sizes 100000] [--shapes 5,3,7] [--repeats 5]
                           [--truth-sizes 2000000,5000000]

Per size and generated part (``mslcore.training.synthetic``, uniformly sampled, shape seeds ``--shapes``),
in one process after a warm-up: the median over ``--repeats`` runs of ``detect`` (full
resolution), of ``trace_curves`` on its detection, and of a cKDTree k=7 query of the same points
(the machine-independent floor the other benchmarks quote). Prints a markdown table and, per
part, the sharp-point count and the curves traced. ``--truth-sizes``: clouds of millions of
points traced from their ground-truth labels (the BENCHMARK rule, true face normals, sharpness
1) instead of a detection, to time the tracing alone where detecting would take minutes; peak
memory is this process's.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
from scipy.spatial import cKDTree


def timed(repeats: int, function, *arguments, **options):
    """(median seconds over ``repeats`` calls, the last answer)."""
    runs, answer = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        answer = function(*arguments, **options)
        runs.append(time.perf_counter() - start)
    return statistics.median(runs), answer


def _knn(points):
    return cKDTree(points).query(points, k=7, workers=-1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--sizes", default="100000")
    parser.add_argument("--shapes", default="5,3,7")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--truth-sizes", default="")
    args = parser.parse_args()

    from mslcore.curves import trace_curves
    from mslcore.model import load_model
    from mslcore.pipeline import detect
    from mslcore.training.synthetic import make_mesh

    model = load_model()
    warm = np.random.default_rng(0).random((3000, 3)) * [1, 1, 0.01]
    trace_curves(warm, detect(warm, model=model))  # compiles and loads everything once
    print("| points | shape | sharp | curves | detect s | trace s | trace / detect | k=7 kNN s |")
    print("|---|---|---|---|---|---|---|---|")
    for n in (int(s) for s in args.sizes.split(",")):
        for shape in (int(s) for s in args.shapes.split(",")):
            mesh, _ = make_mesh(shape)
            points = np.asarray(mesh.sample(n, seed=shape), dtype=np.float64)
            detect_s, detection = timed(args.repeats, detect, points, model=model)
            trace_s, curves = timed(args.repeats, trace_curves, points, detection)
            knn_s, _ = timed(args.repeats, _knn, points)
            print(
                f"| {n:,} | {shape} | {detection.n_sharp:,} | {len(curves)} | {detect_s:.3f} | "
                f"{trace_s:.3f} | {100 * trace_s / detect_s:.1f} % | {knn_s:.3f} |"
            )
    if args.truth_sizes:
        truth(args.truth_sizes, int(args.shapes.split(",")[0]))


def truth(sizes: str, shape: int) -> None:
    import resource

    from mslcore.curves import trace_curves
    from mslcore.result import Detection
    from mslcore.training.synthetic import make_mesh, sample_cloud

    print("\n| points | sharp (truth) | curves | trace s | k=7 kNN s | peak MB |")
    print("|---|---|---|---|---|---|")
    mesh, segments = make_mesh(shape)
    for n in (int(s) for s in sizes.split(",")):
        cloud = sample_cloud(mesh, segments, n, seed=shape)
        detection = Detection(
            points=cloud.points,
            normals=cloud.normals,
            sharpness=cloud.labels.astype(np.float32),
            labels=cloud.labels,
            threshold=0.5,
            spacing=cloud.spacing,
        )
        start = time.perf_counter()
        curves = trace_curves(cloud.points, detection)
        trace_s = time.perf_counter() - start
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        start = time.perf_counter()
        cKDTree(cloud.points).query(cloud.points, k=7, workers=-1)
        knn_s = time.perf_counter() - start
        print(
            f"| {n:,} | {int(cloud.labels.sum()):,} | {len(curves)} | {trace_s:.2f} | "
            f"{knn_s:.2f} | {peak:,.0f} |"
        )
        del cloud, detection, curves


if __name__ == "__main__":
    main()
