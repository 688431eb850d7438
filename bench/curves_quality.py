"""Traced-curve quality on validation parts, with the detections cached (issue 16).

    python bench/curves_quality.py [--seeds 900800-900811] [--noise 0,0.0012]
                                   [--cache /tmp/curves-cache] [--per-part] [--losses]

Generates the parts (``mslcore.training.synthetic.generate_clouds``: 20k points, uniform sampling, the
test sets' generator spec) on the given seeds (validation seeds only: ``VALIDATION_SEEDS``),
detects them once with the shipped model as ``mslnet eval --curves`` does (standard band, the
card's threshold, the model's normals) and caches each detection to ``--cache`` as ``.npz``, so
a rerun only traces and scores. Prints, per noise level, the means of the
``mslcore.evaluation.curve_eval`` columns over the parts. ``--losses``: also the share of the true edge
length within 1 h of the detected sharp points (what tracing could reach at best).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

OPTIONS: dict = {}  # keyword arguments of trace_curves, for experiments that import this module
COLUMNS = ("accuracy_h", "completeness", "fragmentation", "curve_ratio", "corner_recall",
           "corner_precision", "n_true", "n_traced", "trace_s")  # fmt: skip


def seed_range(text: str) -> list[int]:
    """``"900800-900811"`` or ``"900800,900805"``: the seeds, all validation seeds."""
    from mslcore.training.synthetic import VALIDATION_SEEDS

    seeds = []
    for part in text.split(","):
        low, _, high = part.partition("-")
        seeds += list(range(int(low), int(high or low) + 1))
    if not all(s in VALIDATION_SEEDS for s in seeds):
        raise SystemExit("only validation seeds (900,000-999,999)")
    return seeds


def cached_parts(seeds, noise: float, cache: Path):
    """Yield (seed, points, Detection, sharp segments, spacing), detecting only what is not
    cached yet."""
    from mslcore.config import DetectConfig
    from mslcore.pipeline import detect
    from mslcore.result import Detection
    from mslcore.training.synthetic import generate_clouds

    cache.mkdir(parents=True, exist_ok=True)
    model = config = None
    missing = [s for s in seeds if not (cache / f"{s}-{noise:g}.npz").exists()]
    if missing:
        from mslcore.model import load_model

        model = load_model(None, "cpu")
        normals = model.config.normals
        config = DetectConfig(normals=normals if normals in ("robust", "pca") else "robust")
        clouds = generate_clouds(
            missing, n_points=20_000, sampling="uniform", noise=noise, skip_failed=True
        )
        for seed, cloud in zip(missing, clouds):
            d = detect(cloud.points, config=config, model=model)
            np.savez(
                cache / f"{seed}-{noise:g}.npz",
                points=cloud.points,
                normals=d.normals,
                sharpness=d.sharpness,
                labels=d.labels,
                threshold=d.threshold,
                det_spacing=d.spacing if d.spacing is not None else np.nan,
                segments=cloud.sharp_segments,
                spacing=cloud.spacing,
            )
    for seed in seeds:
        path = cache / f"{seed}-{noise:g}.npz"
        if not path.exists():
            continue
        z = np.load(path)
        spacing = float(z["det_spacing"])
        detection = Detection(
            points=z["points"],
            normals=z["normals"],
            sharpness=z["sharpness"],
            labels=z["labels"],
            threshold=float(z["threshold"]),
            spacing=spacing if np.isfinite(spacing) else None,
        )
        yield seed, z["points"], detection, z["segments"], float(z["spacing"])


def reach(segments, xyz, h) -> float:
    """Share of the true edge length within 1 h of the points ``xyz``."""
    from mslcore.evaluation.curve_eval import _sample_segments

    if not len(segments):
        return float("nan")
    exact, segment = _sample_segments(np.asarray(segments).reshape(-1, 2, 3), 0.1 * h)
    if not len(xyz):
        return 0.0
    return float(np.mean(cKDTree(xyz).query(exact)[0] <= h))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seeds", default="900800-900811")
    parser.add_argument("--noise", default="0,0.0012")
    parser.add_argument("--cache", default="/tmp/curves-cache")
    parser.add_argument("--per-part", action="store_true")
    parser.add_argument("--losses", action="store_true")
    args = parser.parse_args()

    from mslcore.curves import trace_curves
    from mslcore.evaluation.curve_eval import curve_metrics

    seeds = seed_range(args.seeds)
    print(
        "| noise | parts | "
        + " | ".join(COLUMNS)
        + (" | detected reach |" if args.losses else " |")
    )
    print("|---" * (len(COLUMNS) + 2 + args.losses) + "|")
    for noise in (float(x) for x in args.noise.split(",")):
        rows, reaches = [], []
        for seed, points, detection, segments, h in cached_parts(seeds, noise, Path(args.cache)):
            start = time.perf_counter()
            curves = trace_curves(points, detection, **OPTIONS)
            curves.seconds = time.perf_counter() - start
            row = curve_metrics(curves, segments, h)
            rows.append(row)
            if args.losses:
                reaches.append(reach(segments, points[np.asarray(detection.labels, bool)], h))
            if args.per_part:
                print(f"  {seed}: " + ", ".join(f"{c} {row[c]:.3f}" for c in COLUMNS))
        means = [np.nanmean([r[c] for r in rows]) for c in COLUMNS]
        cells = " | ".join(f"{m:.3f}" for m in means)
        extra = f" | {np.nanmean(reaches):.3f} |" if args.losses else " |"
        print(f"| {noise:g} | {len(rows)} | {cells}{extra}")


if __name__ == "__main__":
    main()
