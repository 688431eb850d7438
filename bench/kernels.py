"""In-process interleaved A/B timings of the pipeline's kernels, old against new.

Each pair runs alternately (old, new, cKDTree k=7 query, old, new, ...) in one process on the
same inputs, so the load of a shared machine falls on both alike; the report gives medians, the
new/old ratio and each median as a multiple of the k=7 query of the same cloud.

    PYTHONPATH=. python bench/kernels.py [--points 100000] [--repeats 7] [--only describe,...]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mslcore.config import FEATURE_FIELDS, DetectConfig  # noqa: E402
from mslcore.evaluation.benchmark import benchmark_cloud  # noqa: E402
from mslcore.model import load_model  # noqa: E402
from mslcore.pipeline import CHUNK_ROWS, compute_features  # noqa: E402
from tests.reference_kernels import reference_describe  # noqa: E402


def describe_pair(features):
    """Every chunk of the descriptor stage: the per-quantity kernels against the fused one."""
    n = len(features.order)
    chunks = [slice(s, min(n, s + CHUNK_ROWS)) for s in range(0, n, CHUNK_ROWS)]
    smooth = features.smooth_normals
    sets = np.stack([features.normals, smooth]).astype(np.float64)

    def old():
        for rows in chunks:
            reference_describe(features, rows, sets)

    def new():
        for rows in chunks:
            features.describe(rows)

    return old, new


def detect_file_pair(points, model):
    """File to labeled file (``detect_file``, PLY in and out, no simplification): the pipeline
    with its old kernels patched back in (k-d tree query, two normal passes, per-quantity
    descriptor kernels) against the pipeline as it is. The OpenMP wait policy is the process's
    own, the same for both."""
    from mslcore import features, pipeline
    from mslcore.evaluation.benchmark import write_benchmark_ply
    from mslcore.normals import pca_normals, robust_normals

    folder = Path(tempfile.mkdtemp())
    source, target = folder / "in.ply", folder / "out.ply"
    write_benchmark_ply(source, len(points))
    config = DetectConfig(target_points=max(200_000, len(points)))
    new = {
        "knn_query": features.knn_query,
        "robust_and_pca_normals": features.robust_and_pca_normals,
        "describe": features.Features.describe,
    }

    def two_passes(points, *, k, pca_k, neighbours):
        return (
            robust_normals(points, k=k, neighbours=neighbours),
            pca_normals(points, k=pca_k, neighbours=neighbours),
        )

    def tree_query(points, k, cell_k=None):
        return cKDTree(points).query(points, k=k, workers=-1)

    def describe_then_copy(self, rows, *, out=None):
        described = reference_describe(self, rows)
        if out is None:
            return described
        out[...] = described
        return out

    old = {
        "knn_query": tree_query,
        "robust_and_pca_normals": two_passes,
        "describe": describe_then_copy,
    }

    def patch(kernels):
        features.knn_query = kernels["knn_query"]
        features.robust_and_pca_normals = kernels["robust_and_pca_normals"]
        features.Features.describe = kernels["describe"]

    def run(kernels):
        patch(kernels)
        try:
            return pipeline.detect_file(source, target, config=config, model=model)
        finally:
            patch(new)

    return (lambda: run(old), lambda: run(new))


def chunks_pair(features, model):
    """The descriptor and inference loop of ``detect`` in blocks of ``CHUNK_ROWS`` rows against
    blocks of half as many (a block of 16k rows is 67 MB of fresh memory per chunk)."""
    n = len(features.order)

    def run(size):
        for start in range(0, n, size):
            model.predict_bands(features.describe(slice(start, min(n, start + size))))

    return (lambda: run(CHUNK_ROWS), lambda: run(CHUNK_ROWS // 2))


def normals_pair(features):
    """The robust and the smooth PCA normals: two calls against one shared pass."""
    from mslcore.normals import pca_normals, robust_and_pca_normals, robust_normals

    points = features.points
    neighbours = cKDTree(points).query(points, k=32, workers=-1)[1]

    def old():
        robust_normals(points, k=16, neighbours=neighbours)
        pca_normals(points, k=32, neighbours=neighbours)

    return old, lambda: robust_and_pca_normals(points, k=16, pca_k=32, neighbours=neighbours)


def knn_pair(features):
    """The k = 32 neighbour query of the graph stage: k-d tree (built and queried) against the
    grid search of ``graph.knn_query``."""
    from mslcore.graph import knn_query

    points = features.points
    return (
        lambda: cKDTree(points).query(points, k=32, workers=-1),
        lambda: knn_query(points, 32),
    )


PAIRS = {
    "knn": knn_pair,
    "describe": describe_pair,
    "normals": normals_pair,
    "chunks": chunks_pair,
    "detect_file": detect_file_pair,
}


def interleaved(pairs: dict, points: np.ndarray, repeats: int) -> dict:
    """Medians of alternating runs of each pair's (old, new) and of a k=7 k-d tree query."""
    times = {name: ([], []) for name in pairs}
    knn = []
    for old, new in pairs.values():  # warm-up: compile, fill caches
        old(), new()
    for _ in range(repeats):
        for name, (old, new) in pairs.items():
            for fn, store in zip((old, new), times[name]):
                tick = time.perf_counter()
                fn()
                store.append(time.perf_counter() - tick)
        tick = time.perf_counter()
        cKDTree(points).query(points, k=7, workers=-1)
        knn.append(time.perf_counter() - tick)
    reference = statistics.median(knn)
    report = {"kdtree_k7_s": reference}
    for name, (old, new) in times.items():
        a, b = statistics.median(old), statistics.median(new)
        report[name] = {
            "old_s": a,
            "new_s": b,
            "new/old": b / a,
            "old/knn": a / reference,
            "new/knn": b / reference,
        }
    return report


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=100_000)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--only", default=",".join(PAIRS))
    args = parser.parse_args()
    model = load_model()
    points = benchmark_cloud(args.points)
    config = DetectConfig(target_points=max(200_000, args.points))
    config = config.with_(**{f: getattr(model.config, f) for f in FEATURE_FIELDS})
    features = compute_features(points, config=config)
    context = {"points": points, "config": config, "model": model, "features": features}
    pairs = {}
    for name in args.only.split(","):
        maker = PAIRS[name]
        wanted = maker.__code__.co_varnames[: maker.__code__.co_argcount]
        pairs[name] = maker(*(context[w] for w in wanted))
    report = interleaved(pairs, points, args.repeats)
    print(f"{args.points:,} points, medians of {args.repeats} interleaved runs")
    print(f"cKDTree k=7 query: {report.pop('kdtree_k7_s'):.4f} s")
    print("| kernel | old s | new s | new/old | old / kNN | new / kNN |")
    print("|---|---|---|---|---|---|")
    for name, r in report.items():
        print(
            f"| {name} | {r['old_s']:.4f} | {r['new_s']:.4f} | {r['new/old']:.2f} | "
            f"{r['old/knn']:.2f} | {r['new/knn']:.2f} |"
        )


if __name__ == "__main__":
    main()
