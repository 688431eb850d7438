"""What ``trace_curves`` answers: the traced curves (``Curve``) and their corners (``Curves``).

Each curve keeps its vertices, whether it is a loop, its kind ("line", "arc", "circle",
"polyline"), the fitted parameters where it has them and the input point indices it explains;
``to_json`` gives the JSON the CLI, the worker and ``mslcore.curves_io`` write.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

__all__ = ["KINDS", "Curve", "Curves"]

KINDS = ("line", "arc", "circle", "polyline")


@dataclass
class Curve:
    """One traced curve.

    points : (m, 3) float64 vertices in order (a closed curve does not repeat its first one):
        a line's two ends, an arc's or circle's samples, a polyline's smoothed nodes.
    closed : whether the curve is a loop.
    kind : "line", "arc", "circle" or "polyline".
    indices : (k,) int64 sorted indices of the input points the curve explains.
    corners : (start, end) indices into ``Curves.corners`` of the corners the curve ends at,
        -1 for a free end (both -1 when closed).
    direction : (3,) unit direction of a line, start to end; None for other kinds.
    center, normal, radius : an arc's or circle's centre (3,), unit axis (3,) and radius (the
        arc runs counter-clockwise about ``normal``); None for lines and polylines.
    sweep : an arc's angle in radians (2 pi for a circle); None for lines and polylines.
    """

    points: np.ndarray
    closed: bool
    kind: str
    indices: np.ndarray
    corners: tuple[int, int] = (-1, -1)
    direction: np.ndarray | None = None
    center: np.ndarray | None = None
    normal: np.ndarray | None = None
    radius: float | None = None
    sweep: float | None = None

    @property
    def length(self) -> float:
        """Length of the polyline through ``points`` (closing segment included when closed)."""
        p = self.points
        if len(p) < 2:
            return 0.0
        if self.closed:
            p = np.vstack([p, p[:1]])
        return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())

    def to_json(self) -> dict:
        """A JSON-ready dict: kind, closed, points, length, corners, indices and the fit."""
        out = {
            "kind": self.kind,
            "closed": self.closed,
            "points": np.round(self.points, 9).tolist(),
            "length": round(self.length, 9),
            "corners": [int(c) for c in self.corners],
        }
        for name in ("direction", "center", "normal"):
            value = getattr(self, name)
            if value is not None:
                out[name] = np.round(value, 9).tolist()
        if self.radius is not None:
            out["radius"] = round(float(self.radius), 9)
            out["sweep_deg"] = round(float(np.degrees(self.sweep)), 6)
        out["indices"] = self.indices.tolist()
        return out


@dataclass
class Curves:
    """What ``trace_curves`` answers.

    curves : the traced curves, longest first.
    corners : (c, 3) float64 points where three or more curves meet or a curve turns sharply.
    spacing : the spacing unit h the trace worked in.
    seconds : time the trace took.
    counts : curves per kind.
    """

    curves: list[Curve]
    corners: np.ndarray
    spacing: float
    seconds: float = 0.0
    counts: dict[str, int] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.curves)

    def __iter__(self):
        return iter(self.curves)

    def moved(self, by: np.ndarray) -> Curves:
        """These curves and corners translated by ``by`` (3,): traced on a cloud held as
        offsets, put back in its file's coordinates (``Detection.origin``)."""
        by = np.asarray(by, dtype=np.float64)
        curves = [
            replace(c, points=c.points + by, center=None if c.center is None else c.center + by)
            for c in self.curves
        ]
        return replace(self, curves=curves, corners=self.corners + by)

    def to_json(self) -> dict:
        """``{"curves": [...], "corners": [[x, y, z], ...], "spacing": h}``."""
        return {
            "curves": [c.to_json() for c in self.curves],
            "corners": np.round(self.corners, 9).tolist(),
            "spacing": self.spacing,
        }
