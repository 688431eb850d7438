"""Traced curves to files: JSON, Wavefront OBJ, DXF and GeoJSON, written atomically.

- JSON: ``{"curves": [{"kind", "closed", "points", "length", "corners", ...fit, "indices"}],
  "corners": [[x, y, z], ...], "spacing": h}`` (``Curves.to_json``).
- OBJ: every curve's vertices as ``v`` lines and the curve as one ``l`` line (a closed curve
  repeats its first vertex), grouped ``g <kind>_<i>``; corners as a trailing ``v`` block named
  in a comment (OBJ has no points of their own).
- DXF (R2013, via ezdxf): every curve a 3-D POLYLINE on layer ``CURVES_<KIND>``, corners as
  POINTs on layer ``CORNERS``.
- GeoJSON: a FeatureCollection, a LineString per curve with x, y, z coordinates (the cloud's
  own coordinates: a georeferenced scan's curves land where its points do) and its kind,
  closed flag, length and fit as properties; corners as Point features.
"""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from mslcore.config import CURVE_FORMATS, CurveFormat
from mslcore.errors import ErrorCode, InputError

if TYPE_CHECKING:  # the API process reads the formats without the tracer's imports
    from mslcore.curves import Curves

__all__ = ["CURVE_FORMATS", "CurveFormat", "curves_bytes", "curves_path", "write_curves"]


def curves_path(output: str | Path, fmt: str) -> Path:
    """The curves file beside a per-point output: ``part.sharp.ply`` -> ``part.sharp.curves.json``."""
    output = Path(output)
    return output.with_name(f"{output.stem}.curves.{fmt}")


def write_curves(path: str | Path, curves: Curves, *, format: str | None = None) -> None:
    """Write ``curves`` to ``path`` atomically; ``format`` defaults to the extension's."""
    from mslcore.io import write_atomically

    fmt = _format(path, format)
    data = curves_bytes(curves, fmt)
    write_atomically(path, lambda stream: stream.write(data))


def curves_bytes(curves: Curves, fmt: str) -> bytes:
    """The file contents of ``curves`` in ``fmt`` ("json", "obj", "dxf" or "geojson")."""
    if fmt not in CURVE_FORMATS:
        raise InputError(
            f"unknown curves format {fmt!r}; use one of {', '.join(CURVE_FORMATS)}",
            ErrorCode.UNSUPPORTED_OUTPUT,
        )
    return {"json": _json, "obj": _obj, "dxf": _dxf, "geojson": _geojson}[fmt](curves)


def _format(path, fmt: str | None) -> str:
    fmt = fmt or Path(path).suffix.lower().lstrip(".")
    if fmt not in CURVE_FORMATS:
        raise InputError(
            f"cannot write curves as {fmt!r}; use one of {', '.join(CURVE_FORMATS)}",
            ErrorCode.UNSUPPORTED_OUTPUT,
        )
    return fmt


def _json(curves: Curves) -> bytes:
    return (json.dumps(curves.to_json(), separators=(",", ":")) + "\n").encode()


def _ring(curve) -> np.ndarray:
    """A curve's vertices, the first repeated at the end when it is closed."""
    return np.vstack([curve.points, curve.points[:1]]) if curve.closed else curve.points


def _obj(curves: Curves) -> bytes:
    lines = [f"# mslnet curves: {len(curves.curves)} curves, {len(curves.corners)} corners"]
    base = 1
    for i, curve in enumerate(curves.curves):
        p = curve.points
        lines.append(f"g {curve.kind}_{i}")
        lines += [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in p]
        ids = list(range(base, base + len(p))) + ([base] if curve.closed else [])
        lines.append("l " + " ".join(map(str, ids)))
        base += len(p)
    if len(curves.corners):
        lines.append("# corners")
        lines += [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in curves.corners]
    return ("\n".join(lines) + "\n").encode()


def _dxf(curves: Curves) -> bytes:
    import ezdxf

    doc = ezdxf.new("R2013")
    space = doc.modelspace()
    for curve in curves.curves:
        layer = f"CURVES_{curve.kind.upper()}"
        if layer not in doc.layers:
            doc.layers.add(layer)
        space.add_polyline3d(
            [tuple(map(float, p)) for p in curve.points],
            close=curve.closed,
            dxfattribs={"layer": layer},
        )
    if len(curves.corners):
        doc.layers.add("CORNERS")
        for p in curves.corners:
            space.add_point(tuple(map(float, p)), dxfattribs={"layer": "CORNERS"})
    stream = io.StringIO()
    doc.write(stream)
    return stream.getvalue().encode("utf-8")


def _geojson(curves: Curves) -> bytes:
    features = []
    for curve in curves.curves:
        if len(curve.points) < 2:
            continue
        properties = {k: v for k, v in curve.to_json().items() if k not in ("points", "indices")}
        features.append(
            {
                "type": "Feature",
                "geometry": {
                    "type": "LineString",
                    "coordinates": np.round(_ring(curve), 9).tolist(),
                },
                "properties": properties,
            }
        )
    for p in curves.corners:
        features.append(
            {
                "type": "Feature",
                "geometry": {"type": "Point", "coordinates": np.round(p, 9).tolist()},
                "properties": {"kind": "corner"},
            }
        )
    return (json.dumps({"type": "FeatureCollection", "features": features}) + "\n").encode()
