"""Mean F1 of checkpoints per generator condition, on validation seeds only (never test seeds).

The quick way to compare two training recipes before a full ``mslnet eval``: each condition of
``TEST_SETS`` (clean, noise012, noise030, sparse, nonuniform, scan), and 1,024-point clouds, is drawn
on validation seeds; every model labels the same clouds at its card's threshold.

    python bench/validation_conditions.py a.pt b.pt --shapes 12
"""

from __future__ import annotations

import argparse

import numpy as np

from mslcore.evaluation.metrics import f1_score
from mslcore.model import load_model
from mslcore.pipeline import detect
from mslcore.training.synthetic import TEST_SETS, VALIDATION_SEEDS, generate_clouds

CONDITIONS = ("clean", "noise012", "noise030", "sparse", "nonuniform", "scan", "sparse1k")
EXTRA_SPECS = {"sparse1k": {"n_points": 1024, "sampling": "uniform", "noise": 0.0}}
"""Beyond the test sets: clouds as sparse as PIE-NET's 1,024-point ABC set."""
SEED_OFFSET = 5_000  # clear of the seeds training validates on and the eval's calibration seeds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("models", nargs="+", help="checkpoints (default model: 'default')")
    parser.add_argument("--shapes", type=int, default=12, help="validation shapes per condition")
    args = parser.parse_args()
    models = {m: load_model(None if m == "default" else m) for m in args.models}
    table = {m: {} for m in models}
    start = VALIDATION_SEEDS.start + SEED_OFFSET
    for condition in CONDITIONS:
        spec = EXTRA_SPECS.get(condition) or TEST_SETS[condition]
        clouds = list(
            generate_clouds(
                range(start, start + args.shapes),
                n_points=spec["n_points"],
                sampling=spec["sampling"],
                noise=spec["noise"],
                skip_failed=True,
            )
        )
        for name, model in models.items():
            scores = [f1_score(c.labels, detect(c.points, model=model).labels) for c in clouds]
            table[name][condition] = float(np.nanmean(scores))
    print("| model | " + " | ".join(CONDITIONS) + " | mean |")
    print("|---" * (len(CONDITIONS) + 2) + "|")
    for name, row in table.items():
        cells = [f"{row[c]:.3f}" for c in CONDITIONS]
        print(f"| {name} | " + " | ".join(cells) + f" | {np.mean(list(row.values())):.3f} |")


if __name__ == "__main__":
    main()
