"""Named results shared by the pipeline, the writers and the service."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np


@dataclass
class Detection:
    """What ``detect`` answers, for every input point in input order.

    points : (n, 3) float64 input coordinates.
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
        takes the answer of row ``of[i]`` (``duplicates.Copies``)."""
        return replace(
            self,
            points=points,
            normals=self.normals[of],
            sharpness=self.sharpness[of],
            labels=self.labels[of],
            outliers=None if self.outliers is None else self.outliers[of],
            kept_indices=None if self.kept_indices is None else firsts[self.kept_indices],
            n_copies=len(points) - len(firsts),
        )

    def outlier_flags(self, rows: slice = slice(None)) -> np.ndarray:
        """uint8 per point of ``rows``, 1 for an outlier: the column the written files carry."""
        if self.outliers is None:
            return np.zeros(len(range(self.n_points)[rows]), dtype=np.uint8)
        return self.outliers[rows].astype(np.uint8)
