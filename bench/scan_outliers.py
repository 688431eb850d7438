"""How well simple statistical outlier tests find the stray points of simulated scans.

On generated scan clouds (``sampling="scan"``, validation seeds only, never test seeds), each test
flags points from their k nearest neighbours' distances alone; the generator's truth
(``LabeledCloud.stray``) scores it: recall of the stray points (all, isolated, in clusters) and
the share of surface points flagged, pooled over the clouds (and the worst cloud's share).

    python bench/scan_outliers.py [--shapes 20] [--points 20000]
"""

from __future__ import annotations

import argparse

import numpy as np
from scipy.spatial import cKDTree

from mslcore.training.synthetic import VALIDATION_SEEDS, generate_clouds

SEED_OFFSET = 60_000  # clear of training's validation seeds and the eval's calibration seeds


def mean_knn(points: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean distance to the k nearest neighbours (self excluded), and their indices."""
    dist, idx = cKDTree(points).query(points, k=k + 1)
    return dist[:, 1:].mean(axis=1), idx[:, 1:]


def mad_test(points: np.ndarray, k: int, n_mad: float) -> np.ndarray:
    """Mean k-NN distance above median + n_mad * MAD (MAD scaled by 1.4826, a σ for Gaussians)."""
    d, _ = mean_knn(points, k)
    median = np.median(d)
    mad = 1.4826 * np.median(np.abs(d - median))
    return d > median + n_mad * mad


def ratio_test(points: np.ndarray, k: int, ratio: float) -> np.ndarray:
    """Mean k-NN distance above ``ratio`` times the mean of its neighbours' own (local)."""
    d, idx = mean_knn(points, k)
    return d > ratio * d[idx].mean(axis=1)


def sor_test(points: np.ndarray, k: int, n_std: float) -> np.ndarray:
    """PCL's StatisticalOutlierRemoval: mean k-NN distance above mean + n_std * std."""
    d, _ = mean_knn(points, k)
    return d > d.mean() + n_std * d.std()


def shipped_test(points: np.ndarray) -> np.ndarray:
    """What ``detect`` flags: ``mslcore.outliers.find_outliers`` at the default ratio."""
    from mslcore.config import DetectConfig
    from mslcore.outliers import find_outliers

    return find_outliers(points, ratio=DetectConfig().outlier_ratio)


TESTS = {
    "mslnet (find_outliers, ratio 2.0)": shipped_test,
    "MAD k=8, > median + 3 MAD": lambda p: mad_test(p, 8, 3.0),
    "MAD k=16, > median + 3 MAD": lambda p: mad_test(p, 16, 3.0),
    "local ratio k=8, > 2.5": lambda p: ratio_test(p, 8, 2.5),
    "local ratio k=16, > 2.5": lambda p: ratio_test(p, 16, 2.5),
    "local ratio k=24, > 2.0": lambda p: ratio_test(p, 24, 2.0),
    "SOR k=8, > mean + 2 std": lambda p: sor_test(p, 8, 2.0),
    "SOR k=16, > mean + 3 std": lambda p: sor_test(p, 16, 3.0),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shapes", type=int, default=20)
    parser.add_argument("--points", type=int, default=20_000)
    parser.add_argument("--workers", type=int, default=1)
    args = parser.parse_args()
    start = VALIDATION_SEEDS.start + SEED_OFFSET
    seeds = range(start, start + args.shapes)
    clouds = list(
        generate_clouds(
            seeds, n_points=args.points, sampling="scan", workers=args.workers, skip_failed=True
        )
    )
    counts = {name: np.zeros(6) for name in TESTS}  # tp all, tp iso, tp clustered, fp, ...
    worst = dict.fromkeys(TESTS, 0.0)
    totals = np.zeros(3)  # stray, isolated, clustered
    surface_total = 0
    for cloud in clouds:
        stray = cloud.stray
        sp = cloud.points[stray]
        gap, _ = cKDTree(sp).query(sp, k=2)
        clustered = np.zeros(len(cloud.points), dtype=bool)
        clustered[np.flatnonzero(stray)[gap[:, 1] <= 3 * cloud.spacing]] = True
        isolated = stray & ~clustered
        totals += [stray.sum(), isolated.sum(), clustered.sum()]
        surface_total += int((~stray).sum())
        for name, test in TESTS.items():
            flagged = test(cloud.points)
            counts[name][:4] += [
                (flagged & stray).sum(),
                (flagged & isolated).sum(),
                (flagged & clustered).sum(),
                (flagged & ~stray).sum(),
            ]
            worst[name] = max(worst[name], float(flagged[~stray].mean()))
    print(
        f"{len(clouds)} scan clouds of {args.points} points (validation seeds {seeds.start}-"
        f"{seeds.stop - 1}); {int(totals[0])} stray points ({int(totals[1])} isolated, "
        f"{int(totals[2])} in clusters)\n"
    )
    print("| test | stray recall | isolated | in clusters | surface points flagged | worst cloud |")
    print("|---|---|---|---|---|---|")
    for name, c in counts.items():
        print(
            f"| {name} | {c[0] / totals[0]:.3f} | {c[1] / totals[1]:.3f} | "
            f"{c[2] / totals[2]:.3f} | {100 * c[3] / surface_total:.2f} % | "
            f"{100 * worst[name]:.2f} % |"
        )


if __name__ == "__main__":
    main()
