"""Stray points against the generator's truth, and what flagging them costs.

    python bench/outliers.py [--shapes 8] [--ratio 2.0] [--sizes 100000,1000000] [--repeats 3]

Accuracy: generated validation parts (``mslcore.training.synthetic.VALIDATION_SEEDS``, never the test
seeds) of each condition, each with 0.5 % stray points added: half isolated anywhere in the
bounding box grown by a tenth, half in floating groups of 3-8 points 4-10 h off the surface
along its normal (h: the nominal spacing), none within 3 h of the surface. Reports the share
of stray points flagged (recall) and of surface points flagged, mean and worst over parts.
Scans, with their own stray points, are in ``bench/scan_outliers.py`` beside the simple tests.

Cost: on a generated part of each ``--sizes`` points, the median over ``--repeats`` of
``find_outliers`` and of a cKDTree k=7 query of the same points (build included) in the same
process, and their ratio.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
from scipy.spatial import cKDTree

CONDITIONS = (("uniform", 20_000, 0.0), ("uniform", 20_000, 0.003), ("nonuniform", 20_000, 0.0))


def with_strays(cloud, share: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The cloud's points followed by ``share`` of stray points; (points, is_stray)."""
    rng = np.random.default_rng([seed, 77])
    h, n = cloud.spacing, int(round(share * len(cloud.points)))
    low, high = cloud.points.min(axis=0), cloud.points.max(axis=0)
    isolated = rng.uniform(low - 0.1 * (high - low), high + 0.1 * (high - low), (n // 2, 3))
    groups, have = [], 0
    while have < n - n // 2:
        i, size = rng.integers(len(cloud.points)), rng.integers(3, 9)
        centre = cloud.clean_points[i] + cloud.normals[i] * rng.uniform(4, 10) * h
        groups.append(centre + rng.normal(scale=0.5 * h, size=(size, 3)))
        have += size
    strays = np.concatenate([isolated, *groups])
    strays = strays[cKDTree(cloud.clean_points).query(strays)[0] > 3 * h]
    points = np.concatenate([cloud.points, strays])
    return points, np.arange(len(points)) >= len(cloud.points)


def score(flagged: np.ndarray, stray: np.ndarray) -> tuple[float, float]:
    return float(flagged[stray].mean()), float(flagged[~stray].mean())


def accuracy(shapes: int, ratio: float) -> None:
    from mslcore.outliers import find_outliers
    from mslcore.training.synthetic import VALIDATION_SEEDS, generate_clouds

    print("| condition | parts | stray recall (mean / worst) | surface flagged (mean / worst) |")
    print("|---|---|---|---|")
    seeds = list(VALIDATION_SEEDS)[:shapes]
    rows = [
        (f"{s} {n // 1000}k noise {z:g}", dict(n_points=n, sampling=s, noise=z))
        for s, n, z in CONDITIONS
    ]
    for name, options in rows:
        recall, false = [], []
        for cloud in generate_clouds(seeds, workers=2, **options):
            points, stray = with_strays(cloud, 0.005, seed=len(recall))
            r, f = score(find_outliers(points, ratio=ratio), stray)
            recall.append(r)
            false.append(f)
        print(
            f"| {name} | {len(recall)} | {np.mean(recall):.3f} / {np.min(recall):.3f} "
            f"| {100 * np.mean(false):.4f} % / {100 * np.max(false):.4f} % |",
            flush=True,
        )


def cost(sizes: list[int], repeats: int, ratio: float) -> None:
    from mslcore.outliers import find_outliers
    from mslcore.training.synthetic import make_mesh, sample_cloud

    print("\n| points | find_outliers (s) | kNN k=7 (s) | ratio |")
    print("|---|---|---|---|")
    mesh, segments = make_mesh(5)
    for n in sizes:
        points = sample_cloud(mesh, segments, n, seed=5).points
        flag_s, knn_s = [], []
        for _ in range(repeats):
            start = time.perf_counter()
            cKDTree(points).query(points, k=7, workers=-1)
            knn_s.append(time.perf_counter() - start)
            start = time.perf_counter()
            find_outliers(points, ratio=ratio)
            flag_s.append(time.perf_counter() - start)
        f, k = statistics.median(flag_s), statistics.median(knn_s)
        print(f"| {n:,} | {f:.3f} | {k:.3f} | {f / k:.2f} |", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shapes", type=int, default=8)
    parser.add_argument("--ratio", type=float, default=2.0)
    parser.add_argument("--sizes", default="100000,1000000")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    accuracy(args.shapes, args.ratio)
    cost([int(s) for s in args.sizes.split(",") if s], args.repeats, args.ratio)


if __name__ == "__main__":
    main()
