"""In-process A/B of 2026-12-15's speed changes to a whole cloud's detection: the outlier test on
its own k-d tree (``find_outliers``) against the k-NN the features query anyway
(``pipeline.screen_whole``), and, with ``--buffer``, a fresh descriptor block per chunk against
one reused buffer (``scoring._score_rows``) too.

Old and new alternate on the same PLY (``detect_file``, read to labeled file, model loaded),
beside a k=7 cKDTree query of the same cloud in the same process (the machine's yardstick).
First checks on clean clouds and clouds with 0.5 % strays (``tests.service_fixtures``) that the
flags and the sharpness are identical.

    PYTHONPATH=. python bench/speed_ab.py --points 100000 --repeats 10 [--buffer]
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

from mslcore import pipeline, scoring  # noqa: E402
from mslcore.evaluation.benchmark import benchmark_cloud, write_benchmark_ply  # noqa: E402
from mslcore.model import load_model  # noqa: E402
from tests.service_fixtures import with_strays  # noqa: E402

NEW = pipeline.screen_whole
NEW_ROWS = scoring._score_rows
OLD_BUFFER = False  # --buffer: "old" also describes into a fresh block per chunk


def _old(points, config, stages=None, *, whole):
    return pipeline.screen_outliers(points, config, stages), None


class _FreshBlocks:
    """The features with ``describe`` ignoring the shared buffer: a fresh block per chunk, as
    ``scoring._score_rows`` described before."""

    def __init__(self, features):
        self._features = features

    def __getattr__(self, name):
        return getattr(self._features, name)

    def describe(self, rows, *, out=None):
        return self._features.describe(rows)


def _fresh_blocks(features, model, bands, report):
    return NEW_ROWS(_FreshBlocks(features), model, bands, report)


def _with(screen, call, *args, **kwargs):
    pipeline.screen_whole = screen
    if screen is _old and OLD_BUFFER:
        scoring._score_rows = _fresh_blocks
    try:
        return call(*args, **kwargs)
    finally:
        pipeline.screen_whole = NEW
        scoring._score_rows = NEW_ROWS


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=100_000)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--seeds", default="7,3")
    parser.add_argument("--buffer", action="store_true", help="old: fresh descriptor blocks too")
    args = parser.parse_args()
    global OLD_BUFFER
    OLD_BUFFER = args.buffer
    model = load_model()
    for seed in (int(s) for s in args.seeds.split(",")):
        clean = benchmark_cloud(args.points, seed=seed)
        for name, cloud in (
            ("clean", clean),
            ("strays", with_strays(clean, args.points // 200, seed)[0]),
        ):
            a = _with(_old, pipeline.detect, cloud, model=model)
            b = _with(NEW, pipeline.detect, cloud, model=model)
            print(
                f"seed {seed} {name}: {int(a.outliers.sum())} outliers, flags equal "
                f"{np.array_equal(a.outliers, b.outliers)}, sharpness max |d| "
                f"{float(np.abs(a.sharpness - b.sharpness).max())}, labels agree "
                f"{(a.labels == b.labels).mean():.6f}"
            )
    points = benchmark_cloud(args.points)
    runs = {"old": [], "new": []}
    cpu = {"old": [], "new": []}
    stages = {"old": [], "new": []}
    knn = []
    with tempfile.TemporaryDirectory() as tmp:
        source, target = Path(tmp, "in.ply"), Path(tmp, "out.ply")
        write_benchmark_ply(source, args.points)
        for repeat in range(args.repeats):
            pair = (("old", _old), ("new", NEW))
            for name, screen in pair if repeat % 2 == 0 else pair[::-1]:  # ABBA
                start, start_cpu = time.perf_counter(), time.process_time()
                result = _with(screen, pipeline.detect_file, source, target, model=model)
                runs[name].append(time.perf_counter() - start)
                cpu[name].append(time.process_time() - start_cpu)
                stages[name].append(result.timings)
            start = time.perf_counter()
            cKDTree(points).query(points, k=7, workers=-1)
            knn.append(time.perf_counter() - start)
    kd = statistics.median(knn)
    for name in ("old", "new"):
        total = statistics.median(runs[name])
        per_stage = {
            k: round(statistics.median(t.get(k, 0.0) for t in stages[name]), 3)
            for k in stages[name][0]
        }
        print(
            f"{name}: {total:.3f} s, {total / kd:.2f} x kNN, CPU {statistics.median(cpu[name]):.3f} s;"
            f" stages {per_stage}"
        )
    ratio = statistics.median(runs["new"]) / statistics.median(runs["old"])
    paired = statistics.median(b / a for a, b in zip(runs["old"], runs["new"]))
    paired_cpu = statistics.median(b / a for a, b in zip(cpu["old"], cpu["new"]))
    print(
        f"kNN k=7: {kd:.3f} s; new / old: medians {ratio:.3f}, median of paired runs {paired:.3f},"
        f" CPU time paired {paired_cpu:.3f}"
    )
    print("runs", {name: [round(t, 2) for t in times] for name, times in runs.items()})


if __name__ == "__main__":
    main()
