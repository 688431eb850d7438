"""Speed and memory of the pipeline, file to labeled file (BENCHMARKS.md, after Table XII).

Each size runs in a fresh child process, so its peak resident memory is its own. Times are medians
over repeats with the model already loaded; beside them, a plain cKDTree k=7 query of the same
cloud timed in the same process gives a machine-independent ratio.
"""

from __future__ import annotations

import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def benchmark_cloud(n_points: int, seed: int = 7) -> np.ndarray:
    """A CAD-like test cloud of n points (a generated shape, surface-sampled)."""
    from mslcore.training.shapes import make_mesh

    mesh, _ = make_mesh(seed)
    rng = np.random.default_rng(seed)
    points, _ = mesh.sample(n_points, return_index=True, seed=rng.integers(2**31))
    return np.asarray(points, dtype=np.float64)


def write_benchmark_ply(path: Path, n_points: int) -> None:
    """A binary PLY of ``benchmark_cloud(n_points)``: coordinates only, as scanners deliver them."""
    from plyfile import PlyData, PlyElement

    points = benchmark_cloud(n_points)
    vertex = np.empty(n_points, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    vertex["x"], vertex["y"], vertex["z"] = points.T
    PlyData([PlyElement.describe(vertex, "vertex")]).write(str(path))


def peak_rss_mb() -> float:
    """This process's peak resident memory, MB: ``VmHWM`` where Linux has it, since a child's
    ``ru_maxrss`` starts at its parent's resident size when it was forked (the kernel carries
    the high-water mark across exec), so a child of a large parent would report the parent."""
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def measure_one(n_points: int, repeats: int = 3) -> dict:
    """Time detect_file on an n-point PLY (median of repeats) and a cKDTree k=7 query."""
    from scipy.spatial import cKDTree

    from mslcore.model import load_model
    from mslcore.pipeline import detect_file

    model = load_model()
    points = benchmark_cloud(n_points)
    with tempfile.TemporaryDirectory() as tmp:
        source, target = Path(tmp, "in.ply"), Path(tmp, "out.ply")
        write_benchmark_ply(source, n_points)
        runs, stages = [], []
        for _ in range(repeats):
            start = time.perf_counter()
            result = detect_file(source, target, model=model)
            runs.append(time.perf_counter() - start)
            stages.append(result.timings)
    kd = []
    for _ in range(repeats):
        start = time.perf_counter()
        cKDTree(points).query(points, k=7, workers=-1)
        kd.append(time.perf_counter() - start)
    total, kdtree = statistics.median(runs), statistics.median(kd)
    return {
        "n_points": n_points,
        "seconds": total,
        "stages": {k: statistics.median(s[k] for s in stages) for k in stages[0]},
        "kdtree_k7_seconds": kdtree,
        "ratio_to_kdtree": total / kdtree,
        "peak_rss_mb": peak_rss_mb(),
        "cores": os.cpu_count(),
    }


def run_speed_benchmark(sizes: list[int], repeats: int = 3) -> list[dict]:
    """measure_one for each size, each in its own child process."""
    results = []
    for n in sizes:
        out = subprocess.run(
            [sys.executable, "-m", "mslcore.evaluation.benchmark", str(n), str(repeats)],
            check=True,
            capture_output=True,
            text=True,
        )
        results.append(json.loads(out.stdout.strip().splitlines()[-1]))
    return results


def format_table(results: list[dict]) -> str:
    """A markdown table: total, per stage, cKDTree ratio and peak memory per size."""
    stages = list(results[0]["stages"]) if results else []
    head = ["points", "total s", *stages, "kdtree k=7 s", "ratio", "peak MB"]
    rows = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in results:
        cells = [
            f"{r['n_points']:,}",
            f"{r['seconds']:.3f}",
            *(f"{r['stages'][s]:.3f}" for s in stages),
            f"{r['kdtree_k7_seconds']:.3f}",
            f"{r['ratio_to_kdtree']:.1f}",
            f"{r['peak_rss_mb']:.0f}",
        ]
        rows.append("| " + " | ".join(cells) + " |")
    return "\n".join(rows)


if __name__ == "__main__":
    print(json.dumps(measure_one(int(sys.argv[1]), int(sys.argv[2]))))
