"""Named results shared by the pipeline, the writers and the service."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from mslcore.noise import NoiseScale


@dataclass
class Detection:
    """What ``detect`` answers, for every input point in input order.

    points : (n, 3) input coordinates (float32 or float64, as read).
    normals : (n, 3) float32 unit normals (unoriented), from the representative of each point;
        (0, 0, 0) for an outlier.
    sharpness : (n,) float32 probability of lying on a sharp edge, in [0, 1]; 0 for an outlier.
    labels : (n,) bool, ``sharpness >= threshold``, less specks: connected groups of fewer
        than ``DetectConfig.min_feature_points`` detections.
    threshold : the threshold used.
    band : the network output that gave ``sharpness``: "standard" or "thin" (DetectConfig.band).
    min_feature_points : the speck size used: smaller connected groups of detections were dropped.
    timings : seconds per stage, in pipeline order.
    model : {"name", "version"} of the network used.
    kept_indices : (m,) int64 indices of the points the network saw, when a preview
        (``DetectConfig.target_points``) simplified the cloud; None at full resolution.
    tiles : how many spatial tiles the cloud was described in (1: whole).
    spacing : the spacing unit h the network's distances were measured in (of the points it
        saw), or None where unknown; ``trace_curves`` works in it.
    outliers : (n,) bool, the stray points left out (``DetectConfig.outlier_ratio``), or None
        when none was looked for.
    n_copies : how many points repeat an earlier point exactly; each was answered as that
        point (``mslcore.duplicates``).
    noise : the ``mslcore.noise.NoiseScale`` of a cloud seen coarser for its noise (its
        roughness, and how many times coarser a copy the network saw); None for one seen as it
        lies (or as the preview asked for).
    origin : (3,) float64 where ``points`` are offsets (a LAS/LAZ cloud held on its grid,
        ``PointCloud.origin``): ``points + origin`` are the file's coordinates, and
        ``trace_curves`` answers in them. None where ``points`` are the coordinates; ``detect``
        leaves it None, ``detect_file`` and the worker set it from the cloud they read.
    """

    points: np.ndarray
    normals: np.ndarray
    sharpness: np.ndarray
    labels: np.ndarray
    threshold: float
    band: str = "standard"
    min_feature_points: int = 0
    timings: dict[str, float] = field(default_factory=dict)
    model: dict[str, str] = field(default_factory=dict)
    kept_indices: np.ndarray | None = None
    tiles: int = 1
    spacing: float | None = None
    outliers: np.ndarray | None = None
    n_copies: int = 0
    noise: NoiseScale | None = None
    origin: np.ndarray | None = None

    @property
    def network_points(self) -> int:
        """How many points were answered where they lie: every point at full resolution (flat
        ones too, whose 0 is their own), a preview's kept points."""
        return self.n_points if self.kept_indices is None else int(len(self.kept_indices))

    @property
    def n_points(self) -> int:
        return int(len(self.points))

    @property
    def n_sharp(self) -> int:
        return int(np.count_nonzero(self.labels))

    @property
    def n_outliers(self) -> int:
        return 0 if self.outliers is None else int(np.count_nonzero(self.outliers))

    def for_copies(self, points: np.ndarray, firsts: np.ndarray, of: np.ndarray) -> Detection:
        """This detection of ``points[firsts]`` given to every point of ``points``: point i
        takes the answer of row ``of[i]`` (``duplicates.Copies``).

        It gives up its own arrays as it spreads each (it is not to be read afterwards), so
        the largest, the normals, is not held at both sizes beside the others: at the end of
        a large scan's run this is its peak (6 bytes a point less).
        """
        spread = {}
        for name in ("normals", "sharpness", "labels", "outliers"):
            values = getattr(self, name)
            setattr(self, name, None)
            spread[name] = None if values is None else values[of]
            del values
        return replace(
            self,
            points=points,
            **spread,
            kept_indices=None
            if self.kept_indices is None
            else firsts[self.kept_indices].astype(np.int64),
            n_copies=len(points) - len(firsts),
        )

    def view_rows(self, max_points: int, *, seed: int = 0) -> np.ndarray:
        """The rows a viewer shows of a cloud too large to draw whole: (m,) int64, sorted, m <=
        ``max_points``.

        Every row when there are no more than ``max_points``. Else exactly ``max_points``:
        every sharp point, so the edges read as they are (when they are more than half of
        ``max_points``, an even sample of them, at least half), and an even sample of the
        other rows for the surface around them. An even sample takes one row at random from
        each of equal runs of rows (``seed`` fixes which): no part of the file is left out and
        no scan-line pattern aliases with a stride.
        """
        if max_points < 1:
            raise ValueError(f"max_points must be >= 1, got {max_points}")
        if self.n_points <= max_points:
            return np.arange(self.n_points, dtype=np.int64)
        rng = np.random.default_rng(seed)
        sharp = np.flatnonzero(self.labels)
        others = self.n_points - len(sharp)
        n_drawn = min(len(sharp), max(max_points // 2, max_points - others))
        drawn = sharp[_even_sample(len(sharp), n_drawn, rng)]
        # ranks among the other rows, then rows: the r-th other row is r plus the sharp rows
        # before it (sharp[j] - j counts the other rows before sharp row j)
        ranks = _even_sample(others, max_points - n_drawn, rng)
        others = ranks + np.searchsorted(sharp - np.arange(len(sharp)), ranks, side="right")
        # two sorted runs of distinct rows: a stable sort merges them in linear time
        return np.sort(np.concatenate((drawn, others)), kind="stable").astype(np.int64)

    def take(self, rows: np.ndarray) -> Detection:
        """The answers of ``rows`` only (a view of the cloud): no preview's kept points, no
        copies counted."""
        return replace(
            self,
            points=self.points[rows],
            normals=self.normals[rows],
            sharpness=self.sharpness[rows],
            labels=self.labels[rows],
            outliers=None if self.outliers is None else self.outliers[rows],
            kept_indices=None,
            n_copies=0,
        )

    def outlier_flags(self, rows: slice = slice(None)) -> np.ndarray:
        """uint8 per point of ``rows``, 1 for an outlier: the column the written files carry."""
        if self.outliers is None:
            return np.zeros(len(range(self.n_points)[rows]), dtype=np.uint8)
        return self.outliers[rows].astype(np.uint8)


def _even_sample(n: int, size: int, rng: np.random.Generator) -> np.ndarray:
    """(size,) sorted distinct rows of ``range(n)``, one at random from each of ``size`` equal
    runs (0 <= size <= n): O(size) memory whatever ``n``."""
    if size == 0:
        return np.zeros(0, dtype=np.int64)
    bounds = (np.arange(size + 1, dtype=np.float64) * (n / size)).astype(np.int64)
    bounds[-1] = n
    widths = np.diff(bounds)  # each >= 1, since n >= size
    return bounds[:-1] + (rng.random(size) * widths).astype(np.int64)
