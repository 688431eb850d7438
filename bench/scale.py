"""Full resolution at scale: generated CAD clouds of 1M-20M points, file to labeled file.

    python bench/scale.py [--sizes 1000000,5000000,20000000] [--shape 5] [--whole-max 1000000]
                          [--tile-points N]

Per size: a uniformly sampled generated part (``mslcore.training.synthetic``, shape ``--shape``) is written
as a binary PLY; a fresh child process loads the model, warms the kernels up on 3,000 points, then
times ``detect_file`` (read, detect in tiles, write a labeled PLY) and, in the same process, a
cKDTree k=7 query of the same points (the machine-independent floor: ``ratio``; queried in
chunks of 1M rows). Peak RSS is the child's, read before that query. F1 is scored by the BENCHMARK rule at the cloud's own spacing (within 1.0 h of a sharp
curve, h = sqrt(area / n) of these points); up to ``--whole-max`` points the cloud is also
detected whole (one tile) and the tiled labels compared with the whole run's.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

CHILD = r"""
import json, sys, time
import numpy as np
from scipy.spatial import cKDTree
from mslcore.config import DetectConfig
from mslcore.evaluation.benchmark import peak_rss_mb
from mslcore.model import load_model
from mslcore.pipeline import detect, detect_file
source, target, tile_points = sys.argv[1], sys.argv[2], int(sys.argv[3])
model = load_model()
detect(np.random.default_rng(0).random((3000, 3)) * [1, 1, 0.01], model=model)
start = time.perf_counter()
result = detect_file(source, target, config=DetectConfig(tile_points=tile_points), model=model)
seconds = time.perf_counter() - start
peak_mb = peak_rss_mb()  # this child's own (not its parent's), before the reference
points = result.points
start = time.perf_counter()
tree = cKDTree(points)
for rows in range(0, len(points), 1_000_000):  # in chunks: the answers of 20M rows are 2 GB
    tree.query(points[rows : rows + 1_000_000], k=7, workers=-1)
knn = time.perf_counter() - start
print(json.dumps({"seconds": seconds, "knn": knn, "tiles": result.tiles,
                  "timings": result.timings, "peak_mb": peak_mb}))
"""


def make_part(n_points: int, shape: int):
    """(points, labels) of a uniformly sampled generated part, labels by the BENCHMARK rule."""
    from mslcore.training.synthetic import make_mesh, sharp_labels

    mesh, segments = make_mesh(shape)
    points, _ = mesh.sample(n_points, return_index=True, seed=shape)
    points = np.asarray(points, dtype=np.float64)
    spacing = float(np.sqrt(mesh.area / n_points))
    labels = np.concatenate(
        [
            sharp_labels(chunk, segments, spacing)
            for chunk in np.array_split(points, 1 + n_points // 1_000_000)
        ]
    )
    return points, labels


def write_ply(path: Path, points: np.ndarray) -> None:
    from plyfile import PlyData, PlyElement

    vertex = np.empty(len(points), dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    vertex["x"], vertex["y"], vertex["z"] = points.T
    PlyData([PlyElement.describe(vertex, "vertex")]).write(str(path))


def run_child(source: Path, target: Path, tile_points: int) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", CHILD, str(source), str(target), str(tile_points)],
        check=True,
        capture_output=True,
        text=True,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def read_labels(path: Path) -> np.ndarray:
    from plyfile import PlyData

    return np.asarray(PlyData.read(str(path))["vertex"]["sharp"]).astype(bool)


def main() -> None:
    from mslcore.config import DetectConfig
    from mslcore.evaluation.metrics import confusion, f1_score

    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--sizes", default="1000000,5000000,20000000")
    parser.add_argument("--shape", type=int, default=5)
    parser.add_argument("--whole-max", type=int, default=1_000_000)
    parser.add_argument("--tile-points", type=int, default=DetectConfig().tile_points)
    args = parser.parse_args()
    tile_points = args.tile_points
    print(
        "| points | tiles | s | points/s | kNN k=7 s | ratio | peak MB | F1 | precision | recall | agree with whole |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for n in [int(s) for s in args.sizes.split(",")]:
        points, labels = make_part(n, args.shape)
        with tempfile.TemporaryDirectory() as tmp:
            source, target = Path(tmp, "in.ply"), Path(tmp, "out.ply")
            write_ply(source, points)
            del points
            run = run_child(source, target, tile_points)
            sharp = read_labels(target)
            agree = "-"
            if n <= args.whole_max:
                whole = run_child(source, Path(tmp, "whole.ply"), n + 1)
                agree = f"{np.mean(read_labels(Path(tmp, 'whole.ply')) == sharp):.5f} (whole: {whole['seconds']:.1f} s, {whole['peak_mb']:.0f} MB)"
        tp, fp, _, fn = confusion(labels, sharp)
        print(
            f"| {n:,} | {run['tiles']} | {run['seconds']:.1f} | {n / run['seconds']:,.0f} | {run['knn']:.2f} | "
            f"{run['seconds'] / run['knn']:.1f} | {run['peak_mb']:.0f} | {f1_score(labels, sharp):.3f} | "
            f"{tp / max(tp + fp, 1):.3f} | {tp / max(tp + fn, 1):.3f} | {agree} |",
            flush=True,
        )
        print(
            "  stages:",
            {k: round(v, 2) for k, v in run["timings"].items()},
            file=sys.stderr,
            flush=True,
        )


if __name__ == "__main__":
    main()
