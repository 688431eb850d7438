"""In-process A/B of a preview of a cloud far larger than it: made of a copy by cubes, its
outliers tested tile by tile (``mslcore.thinning``, the default), against the whole cloud
outlier-tested and simplified (``pipeline.THIN_RATIO`` raised past the cloud's size).

A simulated scan (``simulate_scan`` of generated part ``--seed``, ``--points`` points: range
noise of several spacings at that density, so ``detect`` sees it coarser for its noise, and
strays) is detected both ways, alternating, each run beside a k=7 cKDTree query of a million of
its points (the machine's yardstick); medians of ``--repeats``. Labels are scored against the
BENCHMARK rule (1 h) and bands of 4 and 16 spacings around the edges (clean positions, strays
left out), strays by their recall as outliers. Peak memory is measured per process
(``/usr/bin/time -v mslnet detect``), not here.

    python bench/preview_copy.py --points 10000000 --seed 11 --repeats 2
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
from scipy.spatial import cKDTree

from mslcore import pipeline
from mslcore.evaluation.metrics import f1_score
from mslcore.model import load_model
from mslcore.training.labels import sharp_labels
from mslcore.training.scan import simulate_scan
from mslcore.training.shapes import make_mesh


def yardstick(points: np.ndarray) -> float:
    sample = np.asarray(points[:1_000_000], dtype=np.float64)
    start = time.perf_counter()
    cKDTree(sample).query(sample, k=7, workers=-1)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=10_000_000)
    parser.add_argument("--seed", type=int, default=11)
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args()
    mesh, segments = make_mesh(args.seed)
    cloud = simulate_scan(mesh, segments, args.points, seed=args.seed).cloud
    points = cloud.points.astype(np.float32)
    bands = {b: sharp_labels(cloud.clean_points, segments, cloud.spacing, band=b) for b in (4, 16)}
    bands = {b: truth & ~cloud.stray for b, truth in bands.items()}
    model = load_model()
    ratio = pipeline.THIN_RATIO
    runs = {"copy": ratio, "whole": 10 * len(points)}
    seconds, yards, scores = {k: [] for k in runs}, {k: [] for k in runs}, {}
    for _ in range(args.repeats):
        for name, thin_ratio in runs.items():
            pipeline.THIN_RATIO = thin_ratio
            start = time.perf_counter()
            seen = pipeline.detect(points, model=model)
            seconds[name].append(time.perf_counter() - start)
            yards[name].append(yardstick(points))
            scores[name] = {
                "noise_factor": seen.noise.factor if seen.noise else 1,
                "seen": seen.network_points,
                "f1": round(f1_score(cloud.labels, seen.labels), 3),
                **{f"f1_{b}h": round(f1_score(t, seen.labels), 3) for b, t in bands.items()},
                "stray_recall": round(float(seen.outliers[cloud.stray].mean()), 3),
                "surface_flagged": round(float(seen.outliers[~cloud.stray].mean()), 5),
                "stages": {k: round(v, 1) for k, v in seen.timings.items()},
            }
    pipeline.THIN_RATIO = ratio
    for name in runs:
        wall, yard = statistics.median(seconds[name]), statistics.median(yards[name])
        print(name, f"{wall:.1f} s, {wall / yard:.1f} k=7 queries ({yard:.2f} s)", scores[name])


if __name__ == "__main__":
    main()
