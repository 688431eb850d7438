"""mslnet core: sharp-feature detection on point clouds (MSL-Net, Jiao et al., TVCG 2024).

Pure functions on numpy arrays; no web or queue code. ``detect`` is the one entry point.
"""

from mslcore.config import DetectConfig, TrainConfig
from mslcore.errors import InputError
from mslcore.result import Detection

__version__ = "0.1.0"


def detect(points, normals=None, config=None, progress=None, *, in_place=False) -> Detection:
    """Label every point of a cloud as sharp or not (see ``mslcore.pipeline.detect``)."""
    from mslcore.pipeline import detect as _detect

    return _detect(points, normals=normals, config=config, progress=progress, in_place=in_place)


def trace_curves(points, detection, **options):
    """Trace a detection's sharp points into curves (see ``mslcore.curves.trace_curves``)."""
    from mslcore.curves import trace_curves as _trace

    return _trace(points, detection, **options)


__all__ = [
    "Detection",
    "DetectConfig",
    "InputError",
    "TrainConfig",
    "detect",
    "trace_curves",
    "__version__",
]
