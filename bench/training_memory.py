"""Memory of building training descriptors: the process's growth against the array it holds.

    python bench/training_memory.py [--shapes 120]

Builds the balanced training samples of ``--shapes`` generated shapes (300 sharp samples each,
the shipped model's features, one generation process) and prints the descriptor array's size,
the process's resident memory above its start once the array is built, and its peak.
"""

from __future__ import annotations

import argparse
import resource

import numpy as np

from mslcore.config import TrainConfig
from mslcore.model import load_model
from mslcore.training.samples import build_dataset, training_clouds


def _rss_mb() -> float:
    with open("/proc/self/status") as status:
        return next(int(line.split()[1]) for line in status if line.startswith("VmRSS")) / 1024


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shapes", type=int, default=120)
    args = parser.parse_args()
    config = load_model().config
    train = TrainConfig(n_shapes=args.shapes, positives_per_shape=300)
    start = _rss_mb()
    seeds = range(50_000, 50_000 + args.shapes)  # training seeds of no shipped recipe
    x, *_ = build_dataset(
        training_clouds(seeds, train, workers=1), config, train, rng=np.random.default_rng(0)
    )
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(
        f"{len(x)} rows, descriptors {x.nbytes / 2**20:.0f} MB; resident above start "
        f"{_rss_mb() - start:.0f} MB, peak {peak - start:.0f} MB above start"
    )


if __name__ == "__main__":
    main()
