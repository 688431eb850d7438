"""What each ensemble member costs: detect on the same cloud with the model's first k networks,
k = 1..n, interleaved (the machine's noise falls on every k alike), medians per stage.

    python bench/members_cost.py [MODEL] [--points 100000] [--repeats 5]
"""

from __future__ import annotations

import argparse
import statistics
import time

from mslcore.evaluation.benchmark import benchmark_cloud
from mslcore.model import LoadedModel, read_checkpoint
from mslcore.pipeline import detect


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model", nargs="?", help="checkpoint (default: the shipped model)")
    parser.add_argument("--points", type=int, default=100_000)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    nets, config, card = read_checkpoint(args.model)
    models = {k: LoadedModel(nets[:k], config, card) for k in range(1, len(nets) + 1)}
    points = benchmark_cloud(args.points)
    detect(points, model=models[1])  # warm-up: imports, numba compilation
    runs = {k: [] for k in models}
    for _ in range(args.repeats):
        for k, model in models.items():
            start = time.perf_counter()
            timings = detect(points, model=model).timings
            runs[k].append({**timings, "wall": time.perf_counter() - start})
    print(f"{args.points:,} points, medians of {args.repeats} interleaved runs")
    print("| networks | total s | inference s | ratio to 1 |")
    print("|---|---|---|---|")
    base = statistics.median(t["wall"] for t in runs[1])
    for k, timings in runs.items():
        total = statistics.median(t["wall"] for t in timings)
        inference = statistics.median(t["inference"] for t in timings)
        print(f"| {k} | {total:.3f} | {inference:.3f} | {total / base:.2f} |")


if __name__ == "__main__":
    main()
