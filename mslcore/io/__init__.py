"""Point clouds in, labeled files out: PLY, XYZ-like text, NPY/NPZ, OBJ/OFF/STL meshes, LAS/LAZ,
E57 scans (read only).

Reading validates at the door: every count, offset and size a header declares is checked against
the file's size before anything is allocated (``mslcore.io.headers``), and every problem with a
file or its points raises one ``InputError`` with a one-line message and a machine-readable
``code`` ("not_found", "empty", "unknown_format", "unreadable", "truncated", "bad_shape",
"too_large", "no_faces", "non_finite", "too_few_points", "degenerate"); no other exception type
leaves ``read_cloud``. Writing keeps every input point in input order, adds ``sharp`` (0/1),
``sharpness`` (probability) and ``outlier`` (0/1) beside the input's own properties, and is
atomic (a temporary file in the target directory, then ``os.replace``).

This package imports no torch: the API process uses it to validate uploads.

One module per format, reading it (and writing it, for the output formats): ``ply``, ``text``
(XYZ-like), ``arrays`` (NPY/NPZ), ``mesh`` (OBJ/OFF/STL), ``las`` (LAS/LAZ), ``e57``. Beside
them: ``cloud`` (``PointCloud``, ``validate_points``, the limits), ``formats`` (a file's format
from its name or first bytes), ``headers`` (headers checked against the file's size),
``reading`` (``read_cloud``), ``inspect`` (``inspect_cloud``) and ``writing``
(``write_detection``). Callers import from the package, ``mslcore.io.<name>``: the names below.
"""

from mslcore.config import OUTPUT_FORMATS
from mslcore.io.cloud import MAX_POINTS, MIN_POINTS, PointCloud, set_max_points, validate_points
from mslcore.io.formats import (
    EXTENSIONS,
    INPUT_FORMATS,
    LAS_FORMATS,
    detect_format,
    output_format_for,
)
from mslcore.io.inspect import INSPECT_SAMPLE_BYTES, CloudInfo, inspect_cloud
from mslcore.io.las import LAS_NOISE_CLASS, LAS_SHARP_CLASS, LAS_SHARP_CLASS_LEGACY
from mslcore.io.mesh import MESH_SAMPLINGS
from mslcore.io.ply import VIEWERS, ply_vertex_array
from mslcore.io.reading import read_cloud
from mslcore.io.writing import detection_summary, write_atomically, write_detection

__all__ = [
    "EXTENSIONS",
    "INPUT_FORMATS",
    "LAS_FORMATS",
    "INSPECT_SAMPLE_BYTES",
    "LAS_NOISE_CLASS",
    "LAS_SHARP_CLASS",
    "LAS_SHARP_CLASS_LEGACY",
    "MAX_POINTS",
    "MESH_SAMPLINGS",
    "MIN_POINTS",
    "OUTPUT_FORMATS",
    "VIEWERS",
    "CloudInfo",
    "PointCloud",
    "detect_format",
    "detection_summary",
    "inspect_cloud",
    "output_format_for",
    "ply_vertex_array",
    "read_cloud",
    "set_max_points",
    "validate_points",
    "write_atomically",
    "write_detection",
]
