"""The clouds ``mslnet eval`` scores: the generated test sets (``TEST_SETS``, fixed seeds), the
labeled real models of the shared data folder (``mslcore.evaluation.datasets``), and the
validation clouds the baselines are calibrated on (never test seeds).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from mslcore.evaluation.datasets import REAL_SETS, EvalCloud, real_set
from mslcore.training.synthetic import TEST_SETS, VALIDATION_SEEDS, generate_clouds

CALIBRATION_OFFSET = 50_000
"""Baseline calibration uses validation seeds from ``VALIDATION_SEEDS.start + CALIBRATION_OFFSET``
on, clear of the ranges training uses for its own validation."""


def all_sets() -> tuple[str, ...]:
    """Every set ``mslnet eval`` knows: the generated ones, then the real ones."""
    return (*TEST_SETS, *REAL_SETS)


def synthetic_clouds(
    name: str, *, n_shapes: int | None, n_points: int | None = None, workers: int = 1
) -> Iterator[EvalCloud]:
    """A generated test set (``TEST_SETS[name]``); ``n_points`` overrides its size (``--quick``)."""
    spec = TEST_SETS[name]
    for cloud in spec_clouds(spec, list(spec["seeds"])[:n_shapes], n_points, workers):
        yield EvalCloud(cloud.name, cloud.points, cloud.labels, {})


def spec_clouds(spec: dict, seeds, n_points: int | None, workers: int):
    """Generated clouds of a ``TEST_SETS`` spec on the given seeds (a failed shape is skipped)."""
    return generate_clouds(
        seeds,
        n_points=n_points or spec["n_points"],
        sampling=spec["sampling"],
        noise=spec["noise"],
        workers=workers,
        skip_failed=True,
    )


def validation_clouds(
    condition: str, *, n_shapes: int, n_points: int | None = None, workers: int = 1
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Calibration clouds: the generator spec of a test set on validation seeds (never test seeds).

    ``condition`` is a ``TEST_SETS`` name, or ``"mixed"``: the clean, noise012, sparse and
    nonuniform specs in turn (for the real sets, whose conditions are unknown).
    """
    names = ("clean", "noise012", "sparse", "nonuniform") if condition == "mixed" else (condition,)
    start = VALIDATION_SEEDS.start + CALIBRATION_OFFSET
    clouds = []
    for i, name in enumerate(names):
        spec = TEST_SETS[name]
        count = max(1, -(-n_shapes // len(names)))
        seeds = range(start + 1_000 * i, start + 1_000 * i + count)
        clouds += [
            (cloud.points, cloud.labels) for cloud in spec_clouds(spec, seeds, n_points, workers)
        ]
    return clouds


def set_clouds(
    name: str,
    *,
    n_shapes: int | None,
    n_points: int | None = None,
    workers: int = 1,
    data_root: str | Path | None = None,
) -> Iterator[EvalCloud]:
    """The clouds of a generated set (``n_points`` overrides its size) or of a real set."""
    if name in TEST_SETS:
        yield from synthetic_clouds(name, n_shapes=n_shapes, n_points=n_points, workers=workers)
        return
    yield from real_set(name, root=data_root, limit=n_shapes)


def calibration_condition(set_name: str) -> str:
    """The generator condition whose validation seeds calibrate the baselines for a set."""
    return set_name if set_name in TEST_SETS else "mixed"
