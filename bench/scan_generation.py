"""Time of a simulated scan (``sampling="scan"``) against uniform sampling, on the same meshes.

Meshes are built first (not timed); then each seed's 20k-point uniform cloud and scan are timed in
this one process, after one warm-up scan (numba's compiled kernels load from its cache).

    python bench/scan_generation.py [--seeds 5] [--points 20000]
"""

from __future__ import annotations

import argparse
import statistics
import time

from mslcore.training.synthetic import TEST_SETS, make_mesh, sample_cloud


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5, help="the first seeds of the scan set")
    parser.add_argument("--points", type=int, default=20_000)
    args = parser.parse_args()
    seeds = list(TEST_SETS["scan"]["seeds"])[: args.seeds]
    meshes = {seed: make_mesh(seed) for seed in seeds}
    start = time.perf_counter()
    sample_cloud(*meshes[seeds[0]], 2_000, sampling="scan", seed=0)
    print(f"warm-up scan (kernel load or compile): {time.perf_counter() - start:.2f} s")
    times: dict[str, list[float]] = {"uniform": [], "scan": []}
    for seed in seeds:
        mesh, segments = meshes[seed]
        for sampling in times:
            start = time.perf_counter()
            sample_cloud(mesh, segments, args.points, sampling=sampling, seed=seed)
            times[sampling].append(time.perf_counter() - start)
        print(
            f"seed {seed}: {len(mesh.faces)} faces, uniform {times['uniform'][-1]:.3f} s, "
            f"scan {times['scan'][-1]:.3f} s"
        )
    for sampling, values in times.items():
        print(f"median {sampling}: {statistics.median(values):.3f} s over {len(values)} seeds")


if __name__ == "__main__":
    main()
