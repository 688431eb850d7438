"""In-process A/B of the descriptor chunks' memory: a fresh (16k, width) block per chunk (old)
against one buffer reused for every chunk (``scoring._score_rows``), describe + classify of a
100k-point ``benchmark_cloud``, 10 ABBA pairs, wall and CPU time, beside a k=7 cKDTree query.

    PYTHONPATH=. python bench/describe_buffer.py
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mslcore import scoring  # noqa: E402
from mslcore.evaluation.benchmark import benchmark_cloud  # noqa: E402
from mslcore.pipeline import compute_features, runtime  # noqa: E402


def old(features, model, bands, report):
    n = features.n_core
    predicted = {band: np.empty(n, dtype=np.float32) for band in bands}
    for start in range(0, n, scoring.CHUNK_ROWS):
        rows = slice(start, min(n, start + scoring.CHUNK_ROWS))
        block = features.describe(rows)
        for band, p in model.predict_bands(block, bands).items():
            predicted[band][rows] = p
    return predicted, {}


def main() -> None:
    config, model = runtime(None)
    points = benchmark_cloud(100_000)
    features = compute_features(points, config=config)
    new = scoring._score_rows
    bands = ("standard",)
    a = old(features, model, bands, None)[0]["standard"]
    b = new(features, model, bands, lambda f: None)[0]["standard"]
    print("probability max |d|", float(np.abs(a - b).max()))
    wall, cpu, knn = {"old": [], "new": []}, {"old": [], "new": []}, []
    for repeat in range(10):
        pair = (("old", old), ("new", new))
        for name, run in pair if repeat % 2 == 0 else pair[::-1]:
            start, start_cpu = time.perf_counter(), time.process_time()
            run(features, model, bands, lambda f: None)
            wall[name].append(time.perf_counter() - start)
            cpu[name].append(time.process_time() - start_cpu)
        start = time.perf_counter()
        cKDTree(points).query(points, k=7, workers=-1)
        knn.append(time.perf_counter() - start)
    for label, times in (("wall", wall), ("cpu", cpu)):
        medians = {k: round(statistics.median(v), 3) for k, v in times.items()}
        paired = statistics.median(n / o for o, n in zip(times["old"], times["new"]))
        print(label, medians, f"paired new/old {paired:.3f}")
    print(f"kNN k=7 {statistics.median(knn):.3f} s")


if __name__ == "__main__":
    main()
