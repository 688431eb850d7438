"""Unoriented normals: PCA [40] and a robust multi-scale patch selection in the spirit of MFPS [32].

Both start from the same local frames, computed once: for every point and every patch size s, the
centroid, covariance and eigen-decomposition of its s nearest neighbours. PCA keeps the point's own
frame. The robust method looks at the patches of the point's neighbours (shifted patches, at every
scale) and takes the normal of the one that explains the point best: the smallest
``(lambda_0 + d^2) / (lambda_0 + lambda_1 + lambda_2)``, where ``lambda_0`` is the patch's residual
variance and ``d`` the distance from the point to the patch's plane. Near a sharp edge the patches
that straddle it fit badly and the clean patches of the other face pass far from the point, so the
point takes a clean patch of its own face; under noise its own patch is always a candidate.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange
from scipy.spatial import cKDTree

from mslcore.config import NORMALS_METHODS
from mslcore.errors import ErrorCode, InputError, as_points

__all__ = ["estimate_normals", "pca_normals", "robust_and_pca_normals", "robust_normals"]


def pca_normals(
    points: np.ndarray, *, k: int = 16, neighbours: np.ndarray | None = None
) -> np.ndarray:
    """Normals as the least-variance direction of each point's k nearest neighbours.

    Parameters
    ----------
    points : (n, 3) float
    k : int
        Neighbourhood size (the point itself included), at least 3.
    neighbours : (n, >=k) int, optional
        Precomputed nearest-neighbour indices, nearest first (as ``cKDTree.query`` gives them);
        only the first ``k`` columns are used.

    Returns
    -------
    (n, 3) float32 unit normals, unoriented.
    """
    points = _validate_points(points, k)

    def compute(points, neighbours):
        return _patch_frames(points, neighbours, np.array([k], dtype=np.int64))[:, 0, 3:6]

    return _unit(_in_spatial_order(points, k, neighbours, compute))


def robust_normals(
    points: np.ndarray,
    *,
    k: int = 16,
    scales: tuple[int, ...] = (12, 24),
    rounds: int = 2,
    neighbours: np.ndarray | None = None,
) -> np.ndarray:
    """Normals that do not smear across sharp edges (multi-scale fitting with patch selection).

    Parameters
    ----------
    points : (n, 3) float
    k : int
        Candidate patches per point: the patches centred at the point's k nearest neighbours
        (itself included), at every scale.
    scales : tuple of int
        Patch sizes (number of points of a patch), each at least 3.
    rounds : int
        Selection rounds; from the second on, the patches the neighbours chose are candidates
        too, so a point close to an edge reaches clean patches further inside its face.
    neighbours : (n, >=max(k, *scales)) int, optional
        Precomputed nearest-neighbour indices, nearest first.

    Returns
    -------
    (n, 3) float32 unit normals, unoriented.
    """
    scales = tuple(sorted({int(s) for s in scales}))
    if not scales or scales[0] < 3:
        raise ValueError(f"scales must be patch sizes >= 3, got {scales!r}")
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    if rounds < 1:
        raise ValueError(f"rounds must be >= 1, got {rounds}")
    width = max(k, scales[-1])
    points = _validate_points(points, width)
    return _unit(
        _in_spatial_order(
            points, width, neighbours, lambda p, nb: _robust_frames(p, nb, scales, k, rounds)[0]
        )
    )


def robust_and_pca_normals(
    points: np.ndarray, *, k: int = 16, pca_k: int = 32, neighbours: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``robust_normals(points, k=k)`` and ``pca_normals(points, k=pca_k)`` from one pass over
    the neighbours (the patch moments of every size come from the same running sums, so the
    values are those of the two calls).

    Parameters
    ----------
    points : (n, 3) float
    k : int
        Candidate patches per point of the robust method.
    pca_k : int
        Neighbourhood size of the PCA normals, at least 3.
    neighbours : (n, >=max(k, 24, pca_k)) int
        Precomputed nearest-neighbour indices, nearest first.

    Returns
    -------
    (robust, pca) : two (n, 3) float32 arrays of unit normals, unoriented.
    """
    if pca_k < 3:
        raise ValueError(f"neighbourhoods need at least 3 points, got k={pca_k}")
    scales = (12, 24)
    width = max(k, scales[-1], pca_k)
    points = _validate_points(points, width)
    robust, pca = _robust_frames(
        points, _neighbours(points, width, neighbours), scales, k, 2, pca_k
    )
    return _unit(robust), _unit(pca)


def _robust_frames(points, neighbours, scales, k, rounds, pca_k=None):
    """The robust method's chosen frames (n, 3), and with ``pca_k`` the frames of each point's
    own pca_k-neighbour patch (else None)."""
    layout = list(dict.fromkeys([*scales, *([pca_k] if pca_k else [])]))  # candidates first
    patches = _patch_frames(points, neighbours, np.array(layout, dtype=np.int64))
    pca = patches[:, layout.index(pca_k), 3:6] if pca_k else None
    n, count = len(points), len(set(scales))
    candidates = neighbours[:, :k]  # a view: the kernels read strided rows, no copy
    scale = np.full(n, -1, dtype=np.int64)
    centre = np.full(n, -1, dtype=np.int64)
    for _ in range(rounds):
        scale, centre = _select_patches(points, candidates, patches, count, scale, centre)
    return patches[centre, scale, 3:6], pca


#: a normal this short has no direction: an exporter's 0 0 0 for a point without one
ZERO_NORMAL = 1e-12


def has_zero_normals(normals: np.ndarray, chunk: int = 1 << 20) -> bool:
    """Whether any of ``normals`` (n, 3) is no longer than ``ZERO_NORMAL``, a million rows at
    a time (no (n,) copy of the lengths of a large cloud)."""
    for start in range(0, len(normals), chunk):
        rows = np.asarray(normals[start : start + chunk], dtype=np.float64)
        if (np.einsum("ij,ij->i", rows, rows) <= ZERO_NORMAL**2).any():
            return True
    return False


def estimate_normals(
    points: np.ndarray,
    *,
    method: str = "robust",
    k: int = 16,
    normals: np.ndarray | None = None,
    neighbours: np.ndarray | None = None,
) -> np.ndarray:
    """Unoriented unit normals by the named method.

    Parameters
    ----------
    points : (n, 3) float
    method : {"auto", "robust", "pca", "input"}
        "input" checks and normalises the given ``normals``; "auto" is "input" when normals
        are given, else "robust".
    k : int
        Neighbourhood size of the PCA fit, or candidate patches of the robust method.
    normals : (n, 3) float, optional
        Required for ``method="input"``; ignored otherwise.
    neighbours : (n, >=24) int, optional
        Precomputed nearest-neighbour indices (self first), e.g. shared with the graph.

    Returns
    -------
    (n, 3) float32 unit normals.
    """
    if method == "auto":
        method = "robust" if normals is None else "input"
    if method == "robust":
        return robust_normals(points, k=k, neighbours=neighbours)
    if method == "pca":
        return pca_normals(points, k=k, neighbours=neighbours)
    if method != "input":
        raise ValueError(f"method must be one of {NORMALS_METHODS}, got {method!r}")
    points = _validate_points(points, 1)
    if normals is None:
        raise InputError(
            'method="input" needs normals, none were given', code=ErrorCode.MISSING_NORMALS
        )
    normals = np.asarray(normals)
    if normals.shape != points.shape:
        raise InputError(
            f"normals must have the shape of points {points.shape}, got {normals.shape}",
            code=ErrorCode.BAD_NORMALS,
        )
    if not np.issubdtype(normals.dtype, np.number) or np.issubdtype(
        normals.dtype, np.complexfloating
    ):
        raise InputError(
            f"normals must be real numbers, got dtype {normals.dtype}", code=ErrorCode.BAD_NORMALS
        )
    normals = normals.astype(np.float64)
    if not np.isfinite(normals).all():
        raise InputError("normals contain NaN or infinite values", code=ErrorCode.BAD_NORMALS)
    length = np.linalg.norm(normals, axis=1)
    if (length <= ZERO_NORMAL).any():
        raise InputError(
            f"{int((length <= ZERO_NORMAL).sum())} of the input's normals have zero length; "
            "use --normals robust or pca (API: normals=robust) to estimate them",
            code=ErrorCode.BAD_NORMALS,
        )
    return (normals / length[:, None]).astype(np.float32)


def _validate_points(points: np.ndarray, k: int) -> np.ndarray:
    if int(k) != k or k < 1:
        raise ValueError(f"k must be a positive integer, got {k!r}")
    return as_points(points, min_points=max(int(k), 3))


@njit(cache=True)
def sym3_eigenvalues(a00, a01, a02, a11, a12, a22):
    """Ascending eigenvalues of a symmetric 3x3 matrix (closed form, Smith 1961)."""
    p1 = a01 * a01 + a02 * a02 + a12 * a12
    q = (a00 + a11 + a22) / 3.0
    if p1 <= 1e-30 * (q * q + 1e-300):
        e = np.array([a00, a11, a22])
        e.sort()
        return e[0], e[1], e[2]
    p2 = (a00 - q) ** 2 + (a11 - q) ** 2 + (a22 - q) ** 2 + 2.0 * p1
    p = np.sqrt(p2 / 6.0)
    b00, b11, b22 = (a00 - q) / p, (a11 - q) / p, (a22 - q) / p
    b01, b02, b12 = a01 / p, a02 / p, a12 / p
    r = 0.5 * (
        b00 * (b11 * b22 - b12 * b12)
        - b01 * (b01 * b22 - b12 * b02)
        + b02 * (b01 * b12 - b11 * b02)
    )
    r = min(1.0, max(-1.0, r))
    phi = np.arccos(r) / 3.0
    e2 = q + 2.0 * p * np.cos(phi)
    e0 = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    return e0, 3.0 * q - e0 - e2, e2


@njit(cache=True, inline="always")
def _cross(ux, uy, uz, vx, vy, vz):
    """u x v and its squared length."""
    cx, cy, cz = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
    return cx, cy, cz, cx * cx + cy * cy + cz * cz


@njit(cache=True, inline="always")
def _smallest_frame(a00, a01, a02, a11, a12, a22):
    """Ascending eigenvalues (e0, e1, e2) of a symmetric 3x3 matrix and the unit eigenvector
    (x, y, z) of the smallest, in closed form (several times faster than LAPACK's eigh)."""
    e0, e1, e2 = sym3_eigenvalues(a00, a01, a02, a11, a12, a22)
    # the null vector of (A - e0 I): the largest cross product of two of its rows
    r0x, r0y, r0z = a00 - e0, a01, a02
    r1x, r1y, r1z = a01, a11 - e0, a12
    r2x, r2y, r2z = a02, a12, a22 - e0
    bx, by, bz, best = _cross(r0x, r0y, r0z, r1x, r1y, r1z)
    cx, cy, cz, norm = _cross(r0x, r0y, r0z, r2x, r2y, r2z)
    if norm > best:
        bx, by, bz, best = cx, cy, cz, norm
    cx, cy, cz, norm = _cross(r1x, r1y, r1z, r2x, r2y, r2z)
    if norm > best:
        bx, by, bz, best = cx, cy, cz, norm
    if best <= 1e-300:  # isotropic or degenerate: any direction is as good
        bx, by, bz, best = 0.0, 0.0, 1.0, 1.0
    length = np.sqrt(best)
    return e0, e1, e2, bx / length, by / length, bz / length


def _neighbours(points: np.ndarray, k: int, neighbours: np.ndarray | None) -> np.ndarray:
    """(n, k) int64 nearest-neighbour indices, nearest first (given ones checked, and passed on
    as they are: the first k columns of a wider query are a view, not a copy)."""
    if k < 3:
        raise ValueError(f"neighbourhoods need at least 3 points, got k={k}")
    if neighbours is None:
        _, neighbours = cKDTree(points).query(points, k=k, workers=-1)
        return np.ascontiguousarray(neighbours, dtype=np.int64)
    neighbours = np.asarray(neighbours)
    if neighbours.ndim != 2 or len(neighbours) != len(points) or neighbours.shape[1] < k:
        raise ValueError(
            f"neighbours must have shape ({len(points)}, >={k}), got {neighbours.shape}"
        )
    if not np.issubdtype(neighbours.dtype, np.integer):
        raise ValueError(f"neighbours must be integer indices, got dtype {neighbours.dtype}")
    neighbours = neighbours[:, :k].astype(np.int64, copy=False)  # a view of a wider k-NN
    if neighbours.min() < 0 or neighbours.max() >= len(points):
        raise ValueError(f"neighbours must index points, in 0..{len(points) - 1}")
    return neighbours


def _in_spatial_order(points, width, neighbours, compute) -> np.ndarray:
    """``compute(points, neighbours)``, run on the points in k-d tree leaf order when the
    neighbours must be found: nearby points then lie nearby in memory, which makes the k-NN query
    and the kernels several times faster on large clouds. Answers in input order."""
    if neighbours is not None:
        return compute(points, _neighbours(points, width, neighbours))
    order = cKDTree(points).indices
    local = points[order]
    result = compute(local, _neighbours(local, width, None))
    answer = np.empty_like(result)
    answer[order] = result
    return answer


def _unit(vectors: np.ndarray) -> np.ndarray:
    length = np.linalg.norm(vectors, axis=1, keepdims=True)
    return (vectors / np.where(length > 0, length, 1.0)).astype(np.float32)


def _patch_frames(points, neighbours, sizes):
    """(n, S, 9) per point and size ``sizes[s]`` (in any order) the patch of its first
    sizes[s] neighbours: centroid, unit normal (the covariance's smallest eigenvector) and
    ascending eigenvalues, side by side so that a patch is read from one place."""
    patches = np.empty((len(points), len(sizes), 9))  # from numpy: given huge pages
    _fill_patch_frames(points, neighbours, sizes, patches)
    return patches


@njit(cache=True, parallel=True)
def _fill_patch_frames(points, neighbours, sizes, patches):
    n = len(points)
    count = len(sizes)
    ascending = np.argsort(sizes)
    for i in prange(n):
        ox, oy, oz = points[i, 0], points[i, 1], points[i, 2]
        sx = sy = sz = 0.0
        sxx = sxy = sxz = syy = syz = szz = 0.0
        s = 0
        for c in range(sizes[ascending[count - 1]]):
            j = neighbours[i, c]
            x = points[j, 0] - ox  # relative to the point: no cancellation in the moments
            y = points[j, 1] - oy
            z = points[j, 2] - oz
            sx += x
            sy += y
            sz += z
            sxx += x * x
            sxy += x * y
            sxz += x * z
            syy += y * y
            syz += y * z
            szz += z * z
            while s < count and c + 1 == sizes[ascending[s]]:
                m = c + 1.0
                mx, my, mz = sx / m, sy / m, sz / m
                frame = _smallest_frame(
                    sxx / m - mx * mx,
                    sxy / m - mx * my,
                    sxz / m - mx * mz,
                    syy / m - my * my,
                    syz / m - my * mz,
                    szz / m - mz * mz,
                )
                patch = patches[i, ascending[s]]
                patch[0], patch[1], patch[2] = ox + mx, oy + my, oz + mz
                patch[3], patch[4], patch[5] = frame[3], frame[4], frame[5]
                patch[6], patch[7], patch[8] = frame[0], frame[1], frame[2]
                s += 1


@njit(cache=True, inline="always")
def _score(points, i, s, j, patches):
    """(lambda_0 + d^2) / trace of patch (s, j) at point i; inf for a degenerate patch."""
    trace = patches[j, s, 6] + patches[j, s, 7] + patches[j, s, 8]
    if not trace > 0.0:
        return np.inf
    d = (
        (points[i, 0] - patches[j, s, 0]) * patches[j, s, 3]
        + (points[i, 1] - patches[j, s, 1]) * patches[j, s, 4]
        + (points[i, 2] - patches[j, s, 2]) * patches[j, s, 5]
    )
    return (max(patches[j, s, 6], 0.0) + d * d) / trace


@njit(cache=True, parallel=True)
def _select_patches(points, candidates, patches, count, previous_scale, previous_centre):
    """For every point, the candidate patch (scale, centre) that explains it best.

    candidates : (n, k) patch centres per point; patches : (n, >= count, 9) per centre its
    patches (``_patch_frames``), of which the first ``count`` are candidates. previous_scale,
    previous_centre : (n,) the patches chosen in an earlier round (or -1): the patch a
    neighbour chose is a candidate too, which widens the reach.
    """
    n = len(points)
    scale = np.empty(n, dtype=np.int64)
    centre = np.empty(n, dtype=np.int64)
    for i in prange(n):
        best = np.inf
        best_s = 0
        best_j = candidates[i, 0]
        for c in range(candidates.shape[1]):
            j = candidates[i, c]
            for s in range(count):
                score = _score(points, i, s, j, patches)
                if score < best:
                    best = score
                    best_s = s
                    best_j = j
            if previous_centre[j] >= 0:
                s = previous_scale[j]
                q = previous_centre[j]
                score = _score(points, i, s, q, patches)
                if score < best:
                    best = score
                    best_s = s
                    best_j = q
        scale[i] = best_s
        centre[i] = best_j
    return scale, centre
