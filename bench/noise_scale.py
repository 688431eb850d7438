"""Clouds noisier than their spacing: detected as they lie, and on the coarser copy that
``mslcore.noise`` picks (``DetectConfig.coarsen_noisy``).

Generated parts (validation seeds only, never test seeds), clean samples moved by Gaussian
noise of ``s`` spacings in every axis; labels by the BENCHMARK rule from the clean positions
(1 h), and a tolerant twin (1 h + 2 s h: a point within two noise deviations of an edge cannot
be told from one on it). Each cloud is detected as ``detect`` does by default, at full resolution
(``coarsen_noisy`` off), and, where it was seen coarser, at twice that coarseness, in one
process (``s``: seconds of each).

    python bench/noise_scale.py [--points 200000] [--shapes 4] [--noise 0,0.5,0.75,1,1.5,2,3]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from mslcore.config import DetectConfig
from mslcore.evaluation.metrics import f1_score
from mslcore.model import load_model
from mslcore.pipeline import detect
from mslcore.training.labels import sharp_labels
from mslcore.training.synthetic import VALIDATION_SEEDS, generate_clouds

SEED_OFFSET = 5_000  # the validation seeds of bench/validation_conditions.py


def score(detection, labels: np.ndarray, tolerant: np.ndarray, start: float) -> dict:
    return {
        "f1": round(f1_score(labels, detection.labels), 4),
        "f1_tolerant": round(f1_score(tolerant, detection.labels), 4),
        "points_seen": detection.network_points,
        "s": round(time.perf_counter() - start, 2),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=200_000)
    parser.add_argument("--shapes", type=int, default=4)
    parser.add_argument("--noise", default="0,0.5,0.75,1,1.5,2,3", help="in spacings")
    args = parser.parse_args()
    levels = [float(s) for s in args.noise.split(",")]
    model = load_model()
    seeds = [VALIDATION_SEEDS[SEED_OFFSET + i] for i in range(args.shapes)]
    for cloud in generate_clouds(seeds, n_points=args.points, workers=1):
        h = cloud.spacing
        for s in levels:
            rng = np.random.default_rng(len(cloud.points) + int(100 * s))
            points = cloud.clean_points + rng.normal(scale=s * h, size=cloud.clean_points.shape)
            tolerant = sharp_labels(cloud.clean_points, cloud.sharp_segments, h, band=1 + 2 * s)
            row = {"cloud": cloud.name, "noise_h": s}
            runs = {"default": DetectConfig(), "full": DetectConfig(coarsen_noisy=False)}
            for name, config in runs.items():
                start = time.perf_counter()
                detection = detect(points, config=config, model=model)
                row[name] = score(detection, cloud.labels, tolerant, start)
                if name == "default":
                    noise = detection.noise
                    row["roughness"] = None if noise is None else round(noise.roughness, 3)
                    row["factor"] = 1 if noise is None else noise.factor
            if noise is not None and noise.target_points >= 32:
                config = DetectConfig(target_points=noise.target_points // 2)
                start = time.perf_counter()
                row["twice"] = score(
                    detect(points, config=config, model=model), cloud.labels, tolerant, start
                )
            print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
