"""Classical sharp-edge baselines for ``mslnet eval``: PCA surface variation and CGAL's VCM.

Every baseline gives a per-point score (higher = sharper) and has free parameters (a scale and a
threshold) chosen by ``calibrate`` on clouds of the generator's validation seeds, never on a
test set. The VCM scores come from a tiny C++ tool against CGAL (``bench/vcm``), built on first
use into a cache folder.
"""

from __future__ import annotations

import os
import subprocess
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from mslcore.errors import as_points

__all__ = [
    "Calibration",
    "best_threshold",
    "build_vcm_tool",
    "calibrate",
    "nominal_spacing",
    "surface_variation",
    "vcm_covariances",
    "vcm_ratio",
    "vcm_scores",
]

VCM_SOURCE = Path(__file__).resolve().parents[2] / "bench" / "vcm"
"""``vcm_tool.cpp`` and ``build.sh`` (present in a source checkout, not in a wheel)."""


def _cache_dir() -> Path:
    base = os.environ.get("MSLNET_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "mslnet"
    )
    return Path(base)


def _check_points(points: np.ndarray, k: int = 3) -> np.ndarray:
    return as_points(points, min_points=k + 1)


def nominal_spacing(points: np.ndarray, *, k: int = 16) -> float:
    """Estimate the nominal spacing ``h = sqrt(area / n)`` of a sampled surface without its area.

    A disk holding ``k`` neighbours has radius ``rho_k`` with ``pi rho_k^2 ~ k h^2``; the median
    over the points gives ``h ~ median(rho_k) * sqrt(pi / k)``, close for random and blue-noise
    sampling alike (the mean nearest-neighbour distance is not).

    Parameters
    ----------
    points : (n, 3) float
    k : int
        Neighbours of the disk (the point itself excluded).

    Returns
    -------
    float
    """
    points = _check_points(points, k)
    sample = points[:: max(1, len(points) // 20_000)]
    rho = cKDTree(points).query(sample, k=k + 1)[0][:, -1]
    return float(np.median(rho) * np.sqrt(np.pi / k))


def surface_variation(points: np.ndarray, *, k: int = 16, chunk: int = 65_536) -> np.ndarray:
    """PCA surface variation ``lambda_0 / (lambda_0 + lambda_1 + lambda_2)`` at a k-NN scale.

    Eigenvalues of the covariance of each point's ``k`` nearest neighbours (itself included),
    ascending; 0 on a plane, at most 1/3.

    Parameters
    ----------
    points : (n, 3) float
    k : int
        Neighbourhood size, at least 4.
    chunk : int
        Points per vectorised block (bounds memory).

    Returns
    -------
    (n,) float64
    """
    if k < 4:
        raise ValueError(f"k must be >= 4, got {k}")
    points = _check_points(points, k)
    _, neighbours = cKDTree(points).query(points, k=k)
    out = np.empty(len(points))
    for start in range(0, len(points), chunk):
        patch = points[neighbours[start : start + chunk]]  # (m, k, 3)
        centred = patch - patch.mean(axis=1, keepdims=True)
        cov = np.einsum("mki,mkj->mij", centred, centred) / k
        values = np.linalg.eigvalsh(cov)  # ascending
        total = values.sum(axis=1)
        out[start : start + chunk] = np.where(
            total > 0, values[:, 0] / np.where(total > 0, total, 1), 0
        )
    return np.clip(out, 0.0, None)


# --------------------------------------------------------------------------- CGAL VCM


def build_vcm_tool(cache_dir: str | Path | None = None, *, rebuild: bool = False) -> Path:
    """Compile ``bench/vcm/vcm_tool.cpp`` against CGAL + Eigen (once) and return the binary.

    Parameters
    ----------
    cache_dir : path, optional
        Where the binary goes (default ``$MSLNET_CACHE`` or ``~/.cache/mslnet``, then ``vcm/``).
    rebuild : bool
        Compile even when a binary is there.

    Returns
    -------
    Path of the executable.

    Raises
    ------
    RuntimeError
        Without the sources, a C++ compiler, or ``libcgal-dev`` / ``libeigen3-dev``.
    """
    target_dir = Path(cache_dir) if cache_dir else _cache_dir() / "vcm"
    binary = target_dir / "vcm_tool"
    source = VCM_SOURCE / "vcm_tool.cpp"
    if not source.is_file():
        raise RuntimeError(f"VCM sources not found at {VCM_SOURCE} (a source checkout is needed)")
    if binary.is_file() and not rebuild and binary.stat().st_mtime >= source.stat().st_mtime:
        return binary
    target_dir.mkdir(parents=True, exist_ok=True)
    result = subprocess.run(
        ["sh", str(VCM_SOURCE / "build.sh"), str(binary)], capture_output=True, text=True
    )
    if result.returncode != 0 or not binary.is_file():
        raise RuntimeError(
            "could not build the VCM tool (needs g++, libcgal-dev and libeigen3-dev: "
            f"apt-get install libcgal-dev libeigen3-dev):\n{result.stderr[-2000:]}"
        )
    return binary


def vcm_covariances(
    points: np.ndarray,
    *,
    offset_radius: float,
    convolution_radius: float,
    tool: str | Path | None = None,
) -> np.ndarray:
    """Voronoi covariance measures by ``CGAL::compute_vcm`` (Merigot et al. 2011).

    Parameters
    ----------
    points : (n, 3) float
    offset_radius : float
        R, the offset (Voronoi cells are cut by balls of this radius).
    convolution_radius : float
        r, the radius over which neighbouring cells are summed.
    tool : path, optional
        The binary of ``build_vcm_tool`` (built when None).

    Returns
    -------
    (n, 6) float64 upper triangle (xx, xy, xz, yy, yz, zz) of each covariance, CGAL's layout.
    """
    points = _check_points(points)
    if not (offset_radius > 0 and convolution_radius > 0):
        raise ValueError(f"radii must be positive, got R={offset_radius}, r={convolution_radius}")
    tool = Path(tool).resolve() if tool else build_vcm_tool()
    with tempfile.TemporaryDirectory(prefix="mslnet-vcm-") as tmp:
        src, dst = Path(tmp) / "points.bin", Path(tmp) / "cov.bin"
        np.ascontiguousarray(points, dtype="<f8").tofile(src)
        result = subprocess.run(
            [
                str(tool),
                str(src),
                str(dst),
                repr(float(offset_radius)),
                repr(float(convolution_radius)),
            ],
            capture_output=True,
            text=True,
        )
        if result.returncode != 0:
            raise RuntimeError(f"vcm_tool failed: {result.stderr[-2000:]}")
        cov = np.fromfile(dst, dtype="<f8")
    if cov.size != 6 * len(points):
        raise RuntimeError(f"vcm_tool wrote {cov.size} values for {len(points)} points")
    return cov.reshape(-1, 6)


def vcm_ratio(covariances: np.ndarray) -> np.ndarray:
    """``CGAL::vcm_is_on_feature_edge``'s score: middle / sum of the eigenvalues (ascending).

    Parameters
    ----------
    covariances : (n, 6) float
        Upper triangles as ``vcm_covariances`` returns them.

    Returns
    -------
    (n,) float64 in [0, 1/2]; a point is on a feature edge iff its score >= the threshold.
    Cells CGAL leaves non-finite score 0.
    """
    c = np.asarray(covariances, dtype=np.float64).reshape(-1, 6)
    finite = np.isfinite(c).all(axis=1)  # CGAL leaves NaN in a few cells of nearly coplanar input
    c = np.where(finite[:, None], c, 0.0)
    full = np.stack([c[:, [0, 1, 2]], c[:, [1, 3, 4]], c[:, [2, 4, 5]]], axis=1)
    trace = np.trace(full, axis1=1, axis2=2)
    full /= np.where(trace > 0, trace, 1.0)[:, None, None]  # scale-free, well conditioned
    values = np.linalg.eigvalsh(full)
    total = values.sum(axis=1)
    return np.where(finite & (total > 0), values[:, 1] / np.where(total > 0, total, 1.0), 0.0)


def vcm_scores(
    points: np.ndarray,
    *,
    radius: float = 1.5,
    offset: float | None = None,
    spacing: float | None = None,
    tool: str | Path | None = None,
) -> np.ndarray:
    """VCM feature-edge score of every point, with both radii in units of the cloud's spacing.

    Parameters
    ----------
    points : (n, 3) float
    radius : float
        Convolution radius r in units of the nominal spacing.
    offset : float, optional
        Offset radius R in units of the nominal spacing (default 2 r, CGAL's own example).
    spacing : float, optional
        Nominal spacing (estimated by ``nominal_spacing`` when None).
    tool : path, optional
        The VCM binary.

    Returns
    -------
    (n,) float64, see ``vcm_ratio``.
    """
    points = _check_points(points)
    h = nominal_spacing(points) if spacing is None else float(spacing)
    offset = 2.0 * radius if offset is None else float(offset)
    cov = vcm_covariances(
        points, offset_radius=offset * h, convolution_radius=radius * h, tool=tool
    )
    return vcm_ratio(cov)


# --------------------------------------------------------------------------- calibration


class Calibration(NamedTuple):
    """A baseline's parameter and threshold chosen on validation clouds.

    parameter : the chosen value of the swept parameter (e.g. k of PCA, (r, R) of VCM).
    threshold : score at or above which a point is sharp.
    f1 : mean per-cloud F1 on the validation clouds at that choice.
    n_clouds : how many validation clouds.
    """

    parameter: float | tuple
    threshold: float
    f1: float
    n_clouds: int


def best_threshold(
    scores: Sequence[np.ndarray], labels: Sequence[np.ndarray], *, n_candidates: int = 200
) -> tuple[float, float]:
    """The threshold maximising mean per-cloud F1 (``metrics.f1_score``'s rule: clouds with
    nothing to find and nothing found are left out), among quantiles of the pooled scores.

    Parameters
    ----------
    scores, labels : sequences of (n_i,) arrays, one per cloud.
    n_candidates : int
        Candidate thresholds, quantiles 0.5 to 0.999 of the pooled scores (sharp points are a
        minority, so the optimum sits in the upper half).

    Returns
    -------
    (threshold, mean F1)
    """
    if not len(scores) or len(scores) != len(labels):
        raise ValueError("need as many score arrays as label arrays, at least one")
    pooled = np.concatenate([np.asarray(s, dtype=np.float64) for s in scores])
    candidates = np.unique(np.quantile(pooled, np.linspace(0.5, 0.999, n_candidates)))
    f1, scored = np.zeros(len(candidates)), np.zeros(len(candidates))
    for s, y in zip(scores, labels):
        s, y = np.asarray(s), np.asarray(y, bool)
        # counts of points >= each candidate, for all candidates at once
        order = np.sort(s)
        above = len(s) - np.searchsorted(order, candidates, side="left")
        pos = np.sort(s[y])
        tp = len(pos) - np.searchsorted(pos, candidates, side="left")
        fp, fn = above - tp, len(pos) - tp
        denom = 2 * tp + fp + fn
        # a cloud with nothing to find and nothing found has no F1 (``metrics.f1_score``): it
        # counts in no candidate's mean, so finding nothing earns nothing
        f1 += np.where(denom > 0, 2 * tp / np.maximum(denom, 1), 0.0)
        scored += denom > 0
    f1 = np.divide(f1, scored, out=np.zeros_like(f1), where=scored > 0)
    best = int(np.argmax(f1))
    return float(candidates[best]), float(f1[best])


def calibrate(
    score: Callable[[np.ndarray, object], np.ndarray],
    parameters: Sequence,
    clouds: Sequence[tuple[np.ndarray, np.ndarray]],
) -> Calibration:
    """Choose a baseline's parameter and threshold on validation clouds (max mean F1).

    Parameters
    ----------
    score : callable (points, parameter) -> (n,) scores
    parameters : values of the swept parameter
    clouds : sequence of (points (n, 3), labels (n,) bool), from validation seeds only

    Returns
    -------
    Calibration
    """
    if not len(clouds):
        raise ValueError("calibration needs at least one validation cloud")
    best: Calibration | None = None
    for p in parameters:
        scores = [score(points, p) for points, _ in clouds]
        threshold, f1 = best_threshold(scores, [labels for _, labels in clouds])
        if best is None or f1 > best.f1:
            best = Calibration(
                p if isinstance(p, (tuple, list)) else float(p), threshold, f1, len(clouds)
            )
    return best
