"""Speed and memory benchmark (BENCHMARKS.md): per-stage medians, peak memory, cKDTree ratio,
and the CLI's file-to-file time net of start-up (CLI on the cloud minus CLI on 2k points).

    python bench/speed.py [--sizes 10000,25000,50000,100000,1000000] [--repeats 3]
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from mslcore.evaluation.benchmark import format_table, run_speed_benchmark, write_benchmark_ply


def cli_seconds(source: Path, target: Path, repeats: int) -> float:
    runs = []
    for _ in range(repeats):
        start = time.perf_counter()
        subprocess.run(
            [sys.executable, "-m", "mslcore.cli", "detect", str(source), "-o", str(target), "-q"],
            check=True,
        )
        runs.append(time.perf_counter() - start)
    return statistics.median(runs)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--sizes", default="10000,25000,50000,100000,1000000")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--cli-size", type=int, default=100_000)
    args = parser.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]
    print(format_table(run_speed_benchmark(sizes, repeats=args.repeats)))
    with tempfile.TemporaryDirectory() as tmp:
        small, big = Path(tmp, "small.ply"), Path(tmp, "big.ply")
        write_benchmark_ply(small, 2_000)
        write_benchmark_ply(big, args.cli_size)
        base = cli_seconds(small, Path(tmp, "o1.ply"), args.repeats)
        full = cli_seconds(big, Path(tmp, "o2.ply"), args.repeats)
    print(
        f"\nCLI file to file, {args.cli_size:,} points: {full:.2f} s; 2,000 points: {base:.2f} s; "
        f"net of start-up and model load: {full - base:.2f} s"
    )


if __name__ == "__main__":
    main()
