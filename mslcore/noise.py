"""Clouds too noisy for their density, and the coarser copy the network should see instead.

The network reads neighbourhoods of 40-96 points and was trained on clouds whose noise spans at
most about half a point spacing. A dense scan's range noise can span several (a sensor's
millimetres over sub-millimetre spacing): there every neighbourhood is a ball of noise and the
network finds no edge. The cloud's roughness (``features.cloud_roughness``, which the pipeline
measures anyway: 0.15 at noise of half a spacing, 0.27 at one, on generated parts) tells it.
Above ROUGH_LIMIT, ``check_noise`` stops the description (``TooNoisy``) before the network
runs, and ``noise_scale`` finds how much coarser the cloud must be to read within the limit:
it measures the roughness of a few windows of the cloud thinned 2, 4, 8, ... times, until one
reads within it (noise stays or falls with thinning; where the roughness rises, it is the
surface's own, and the cloud is described as it lies). The cloud is then detected as a preview
at that density (``DetectConfig.target_points``), every point taking its nearest kept point's
answer. BENCHMARKS.md "Noise that spans spacings" measures it.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from mslcore.config import DetectConfig
from mslcore.descriptors import neighbourhood_eigenvalues
from mslcore.din import knn_neighbourhoods
from mslcore.features import cloud_roughness, rough_spacing

#: roughness above which a cloud is seen coarser, and within which the coarser copy must read:
#: between noise of 0.75 spacings (0.21-0.22 on generated validation parts, where thinning
#: gains MCC on some parts and loses on others at 50k points) and of 0.9 (0.245-0.26, where it
#: gains MCC on every part, 50k and 200k points, either band); the noisiest generated test
#: clouds (0.3 % of the diagonal at 20k points) read at most 0.156
ROUGH_LIMIT = 0.235
PROBE_K = 40  # the network's smallest neighbourhood
PROBE_WINDOWS = 8  # windows measured at each density
PROBE_WINDOW = 2_048  # points of a flat window once thinned
BLOCK_ROWS = 1 << 20  # rows read at a time when a window's points are sought
MIN_COARSE_POINTS = 10_000  # never coarser than this: the sparse validation clouds' size
MAX_FACTOR = 1_024  # at most this many times thinner (spacing 32 times the cloud's)


class NoiseScale(NamedTuple):
    """A cloud seen coarser for its noise (``noise_scale``).

    roughness : the cloud's roughness at its own density (above ROUGH_LIMIT).
    factor : how many times thinner the copy the network saw is (2, 4, 8, ...).
    target_points : that copy's point count, the ``DetectConfig.target_points`` it ran with.
    """

    roughness: float
    factor: int
    target_points: int


class TooNoisy(Exception):
    """Raised by ``check_noise``: the cloud is to be seen coarser (``noise_scale``). ``plan``:
    the tiles and survey it was found by (``scoring.plan_cloud``), where it was planned; its
    preview tests the cloud's outliers by them."""

    def __init__(self, roughness: float, plan=None) -> None:
        super().__init__(f"roughness {roughness:.3f} is above {ROUGH_LIMIT}")
        self.roughness = roughness
        self.plan = plan


def check_noise(roughness: float | None, n_points: int, config: DetectConfig, plan=None) -> None:
    """Raise ``TooNoisy`` (carrying ``plan``, the cloud's ``scoring.CloudPlan`` where it was
    planned) where a cloud of ``n_points`` reading ``roughness`` (None: not measured) is to be
    seen coarser: its roughness is above ROUGH_LIMIT, ``config`` asks for full resolution with
    ``coarsen_noisy`` on, and a copy half as dense keeps at least MIN_COARSE_POINTS points."""
    if (
        roughness is not None
        and roughness > ROUGH_LIMIT
        and config.coarsen_noisy
        and config.target_points is None
        and n_points // 2 >= MIN_COARSE_POINTS
    ):
        raise TooNoisy(roughness, plan)


def noise_scale(points: np.ndarray, *, roughness: float, seed: int = 0) -> NoiseScale | None:
    """How much coarser ``points`` (n, 3), whose roughness ``check_noise`` found too high,
    must be seen: the first of 2, 4, 8, ... times thinner at which the grid cells of
    PROBE_WINDOWS points drawn at random (so dense parts weigh as they do in the cloud) read
    within ROUGH_LIMIT, at most MAX_FACTOR and at least MIN_COARSE_POINTS points. None where
    thinning roughens the cloud (the coarsest allowed reads above the limit and no lower than
    the cloud at its own density): noise stays or falls as the spacing grows past it, while a
    surface's own roughness (tight curvature, thin walls) grows, so the cloud is seen as it
    lies. Deterministic for a given ``seed``; one pass over the cloud per factor tried."""
    n = len(points)
    spacing = rough_spacing(points, seed=seed)
    picks = np.random.default_rng(seed).choice(n, min(n, PROBE_WINDOWS), replace=False)
    lower = points.min(axis=0)
    first = reading = _thinned_roughness(points, picks, lower, spacing, 1, seed)
    factor = 1
    while reading > ROUGH_LIMIT and factor < MAX_FACTOR and n // (2 * factor) >= MIN_COARSE_POINTS:
        factor *= 2
        reading = _thinned_roughness(points, picks, lower, spacing, factor, seed)
    if factor == 1 or (reading > ROUGH_LIMIT and reading >= first):
        return None
    return NoiseScale(float(roughness), factor, n // factor)


def _thinned_roughness(points, picks, lower, spacing, factor, seed) -> float:
    """The roughness of PROBE_K-point neighbourhoods in the grid cells of the points ``picks``,
    each cell thinned ``factor`` times to about PROBE_WINDOW points of a flat surface (one point,
    drawn at random, per voxel of ``sqrt(factor)`` spacings: what a preview's simplification
    keeps, at a fraction of its cost)."""
    rng = np.random.default_rng(seed)
    ratios = []
    for window in _cells_of(points, picks, lower, np.sqrt(PROBE_WINDOW * factor) * spacing):
        window = window[rng.permutation(len(window))].astype(np.float64)
        thin = _voxel_keys(window, window.min(axis=0), np.sqrt(factor) * spacing)
        local = window[np.unique(thin, return_index=True)[1]]
        if len(local) <= PROBE_K:
            continue
        hood = knn_neighbourhoods(local, (PROBE_K,))[0]  # as the survey's k-NN roughness
        ratios.append(neighbourhood_eigenvalues(local, hood)[:, 0])
    return cloud_roughness(np.concatenate(ratios)) if ratios else 0.0


def _cells_of(points, picks, lower, side) -> list[np.ndarray]:
    """The points of each grid cell of edge ``side`` (counted from ``lower``) that holds one of
    the rows ``picks``, read BLOCK_ROWS rows at a time: a scan of any size costs a block's
    temporaries, not a key per point."""
    cells = np.unique(np.floor((points[picks] - lower) / side).astype(np.int64), axis=0)
    found = [[] for _ in cells]
    for start in range(0, len(points), BLOCK_ROWS):
        block = points[start : start + BLOCK_ROWS]
        # the first axis' cell alone, then the other two of the few rows in a cell's slab: an
        # (n, 3) comparison reduced along its rows costs numpy a loop of three per row
        slab = np.floor((block[:, 0] - lower[0]) / side).astype(np.int64)
        for members, cell in zip(found, cells):
            rows = np.flatnonzero(slab == cell[0])
            at = np.floor((block[rows, 1:] - lower[1:]) / side).astype(np.int64)
            rows = rows[(at[:, 0] == cell[1]) & (at[:, 1] == cell[2])]
            if len(rows):
                members.append(block[rows])
    return [np.concatenate(members) for members in found if members]


def _voxel_keys(points: np.ndarray, lower: np.ndarray, side: float) -> np.ndarray:
    """(n,) int64: which cube of edge ``side`` (cubes counted from ``lower``) each point is in."""
    cells = np.floor((points - lower) / side).astype(np.int64)
    width = cells.max(axis=0) + 1
    return (cells[:, 0] * width[1] + cells[:, 1]) * width[2] + cells[:, 2]
