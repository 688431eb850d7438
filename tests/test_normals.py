"""Normals: PCA and robust patch selection on shapes with analytic normals."""

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from mslcore.errors import InputError
from mslcore.normals import estimate_normals, pca_normals, robust_normals

METHODS = [pca_normals, robust_normals]


def plane(n: int, *, noise: float = 0.0, seed: int = 0) -> np.ndarray:
    """Unit square in z=0, optionally with Gaussian noise of that standard deviation."""
    rng = np.random.default_rng(seed)
    points = np.column_stack([rng.random(n), rng.random(n), np.zeros(n)])
    return points + rng.normal(scale=noise, size=points.shape)


def sphere(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    points = rng.normal(size=(n, 3))
    return points / np.linalg.norm(points, axis=1, keepdims=True)


def cube(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Uniform sample of the surface of [-1, 1]^3: points, face normals, distance to an edge."""
    rng = np.random.default_rng(seed)
    face = rng.integers(0, 6, n)
    axis, sign = face // 2, np.where(face % 2 == 0, 1.0, -1.0)
    uv = rng.uniform(-1.0, 1.0, (n, 2))
    points = np.empty((n, 3))
    face_normals = np.zeros((n, 3))
    rows = np.arange(n)
    points[rows, axis] = sign
    points[rows, (axis + 1) % 3] = uv[:, 0]
    points[rows, (axis + 2) % 3] = uv[:, 1]
    face_normals[rows, axis] = sign
    return points, face_normals, 1.0 - np.abs(uv).max(axis=1)


def abs_cos(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.abs(np.sum(a * b, axis=1))


def check_unit(normals: np.ndarray, n: int) -> None:
    assert normals.shape == (n, 3) and normals.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-5)


@pytest.mark.parametrize("method", METHODS)
def test_plane(method):
    normals = method(plane(2_000))
    check_unit(normals, 2_000)
    assert abs_cos(normals, np.array([[0.0, 0.0, 1.0]])).min() > 0.9999


@pytest.mark.parametrize("method", METHODS)
def test_noisy_plane(method):
    points = plane(5_000, noise=0.002)  # spacing ~0.014: noise ~15 % of it
    normals = method(points)
    check_unit(normals, 5_000)
    cos = abs_cos(normals, np.array([[0.0, 0.0, 1.0]]))
    assert np.median(cos) > 0.99
    assert (cos > 0.95).mean() > 0.97


@pytest.mark.parametrize("method", METHODS)
def test_sphere_normals_are_radial(method):
    points = sphere(5_000)
    normals = method(points)
    check_unit(normals, 5_000)
    assert abs_cos(normals, points).min() > 0.99


@pytest.fixture(scope="module")
def cube_cloud():
    points, face_normals, edge_distance = cube(20_000)
    spacing = np.sqrt(24.0 / len(points))  # surface area / points
    return points, face_normals, edge_distance < 1.5 * spacing


def test_robust_normals_stay_on_their_face_near_edges(cube_cloud):
    points, face_normals, near_edge = cube_cloud
    assert near_edge.sum() > 1_000
    robust = abs_cos(robust_normals(points), face_normals)
    pca = abs_cos(pca_normals(points), face_normals)
    assert (robust[near_edge] > 0.95).mean() >= 0.9
    assert (robust[near_edge] > 0.95).mean() > (pca[near_edge] > 0.95).mean() + 0.3
    assert robust[near_edge].mean() > pca[near_edge].mean() + 0.05
    assert (robust[~near_edge] > 0.99).mean() > 0.99  # and the faces stay flat


def test_second_round_reaches_further(cube_cloud):
    points, face_normals, near_edge = cube_cloud
    one = abs_cos(robust_normals(points, rounds=1), face_normals)[near_edge]
    two = abs_cos(robust_normals(points, rounds=2), face_normals)[near_edge]
    assert (two > 0.95).mean() >= (one > 0.95).mean()


@pytest.mark.parametrize("method", METHODS)
def test_invariant_to_point_order(method):
    points, _, _ = cube(4_000, seed=1)
    order = np.random.default_rng(5).permutation(len(points))
    normals = method(points)
    shuffled = method(points[order])
    assert (abs_cos(normals[order], shuffled) > 0.9999).mean() > 0.99


@pytest.mark.parametrize("method", METHODS)
def test_normals_rotate_with_the_cloud(method):
    points, _, _ = cube(4_000, seed=2)
    rotation = Rotation.from_rotvec([0.3, -1.1, 0.7]).as_matrix()
    normals = method(points)
    rotated = method(points @ rotation.T + np.array([5.0, -2.0, 1.0]))
    assert (abs_cos(normals @ rotation.T, rotated) > 0.9999).mean() > 0.99


def test_precomputed_neighbours_give_the_same_result():
    points = sphere(3_000, seed=3)
    _, neighbours = cKDTree(points).query(points, k=32)
    np.testing.assert_array_equal(
        pca_normals(points, neighbours=neighbours), pca_normals(points, k=16)
    )
    np.testing.assert_array_equal(
        robust_normals(points, neighbours=neighbours), robust_normals(points)
    )
    with pytest.raises(ValueError):
        pca_normals(points, neighbours=neighbours[:, :8])
    with pytest.raises(ValueError):
        pca_normals(points, neighbours=neighbours + len(points))


def test_estimate_normals_dispatches():
    points = sphere(1_000, seed=4)
    np.testing.assert_array_equal(estimate_normals(points, method="pca"), pca_normals(points))
    np.testing.assert_array_equal(estimate_normals(points), robust_normals(points))
    with pytest.raises(ValueError, match="method"):
        estimate_normals(points, method="mfps")


def test_input_normals_are_checked_and_normalised():
    points = sphere(500, seed=5)
    given = points * 3.0
    normals = estimate_normals(points, method="input", normals=given)
    check_unit(normals, 500)
    np.testing.assert_allclose(normals, points, atol=1e-6)
    bad = given.copy()
    bad[7] = 0.0
    with pytest.raises(InputError, match="zero"):
        estimate_normals(points, method="input", normals=bad)
    bad[7] = np.nan
    with pytest.raises(InputError):
        estimate_normals(points, method="input", normals=bad)
    with pytest.raises(InputError, match="needs normals"):
        estimate_normals(points, method="input")
    with pytest.raises(InputError, match="shape"):
        estimate_normals(points, method="input", normals=given[:, :2])
    with pytest.raises(InputError, match="shape"):
        estimate_normals(points, method="input", normals=given[:-1])


@pytest.mark.parametrize(
    ("points", "kwargs", "error"),
    [
        (np.zeros((50, 2)), {}, InputError),
        (np.zeros((10, 3)), {}, InputError),  # fewer points than the neighbourhood
        (np.full((50, 3), np.inf), {}, InputError),
        (np.zeros((50, 3)), {"k": 0}, ValueError),
        (np.zeros((50, 3)), {"k": 2}, ValueError),
    ],
)
def test_validation(points, kwargs, error):
    with pytest.raises(error):
        pca_normals(points, **kwargs)


def test_robust_validation():
    points = sphere(200)
    with pytest.raises(ValueError, match="scales"):
        robust_normals(points, scales=(2, 8))
    with pytest.raises(ValueError, match="rounds"):
        robust_normals(points, rounds=0)


def test_patch_frames_match_numpys_eigendecomposition():
    # centroid, smallest eigenvector and eigenvalues of each point's first s neighbours, for
    # several sizes in any order, against numpy's eigh of the same covariance
    from mslcore.normals import _patch_frames

    rng = np.random.default_rng(4)
    points = rng.normal(size=(400, 3)) * [1.0, 0.5, 0.05]
    points[:20] = points[20]  # coincident: a zero covariance, any unit vector will do
    _, neighbours = cKDTree(points).query(points, k=24)
    sizes = np.array([24, 6, 12], dtype=np.int64)
    patches = _patch_frames(points, np.ascontiguousarray(neighbours), sizes)
    for slot, size in enumerate(sizes):
        patch = points[neighbours[:, :size]]
        centred = patch - patch.mean(axis=1, keepdims=True)
        values, vectors = np.linalg.eigh(np.einsum("nsi,nsj->nij", centred, centred) / size)
        found = patches[:, slot]
        np.testing.assert_allclose(found[:, :3], patch.mean(axis=1), atol=1e-12)
        np.testing.assert_allclose(found[:, 6:], values, atol=1e-9)
        np.testing.assert_allclose(np.linalg.norm(found[:, 3:6], axis=1), 1.0, atol=1e-12)
        spread = values[:, 1] - values[:, 0] > 1e-6  # a well-defined smallest direction
        alignment = np.abs(np.einsum("ni,ni->n", found[:, 3:6], vectors[:, :, 0]))
        assert spread.mean() > 0.9 and np.allclose(alignment[spread], 1.0, atol=1e-6)


def test_a_file_whose_normals_are_all_zero_is_detected_with_estimated_ones(tmp_path):
    """Exporters write ``nx ny nz`` 0 0 0 for a point without a normal (a cloud that never had
    any): ``normals=auto`` took them as the input's and refused the file ("400 normals have
    zero length", ``mslnet detect`` exit 2, API 422 bad_normals). Auto now estimates them
    (robust), as for a file without normals, and labels it as that file; asking for the
    input's (``--normals input``) still refuses, one line saying what to use instead."""
    import subprocess
    import sys

    from plyfile import PlyData, PlyElement

    from worker.warmup import warm_up_cloud

    points = warm_up_cloud(2000, seed=4)
    names = ("x", "y", "z", "nx", "ny", "nz")
    paths = {}
    for kind, fields in (("zero", names), ("none", names[:3])):
        vertex = np.zeros(len(points), dtype=[(name, "f4") for name in fields])
        vertex["x"], vertex["y"], vertex["z"] = points.T
        paths[kind] = tmp_path / f"{kind}.ply"
        PlyData([PlyElement.describe(vertex, "vertex")]).write(str(paths[kind]))
    runs = {}
    for kind, extra in (("zero", []), ("none", []), ("input", ["--normals", "input"])):
        source = paths["none" if kind == "none" else "zero"]
        runs[kind] = subprocess.run(
            [sys.executable, "-m", "mslcore.cli", "detect", str(source), "-q"]
            + ["-o", str(tmp_path / f"{kind}.npz"), *extra],
            capture_output=True,
            text=True,
            timeout=300,
        )
    assert runs["zero"].returncode == 0, runs["zero"].stderr
    labeled = {kind: np.load(tmp_path / f"{kind}.npz") for kind in ("zero", "none")}
    np.testing.assert_array_equal(labeled["zero"]["sharp"], labeled["none"]["sharp"])
    refused = runs["input"]
    assert refused.returncode == 2 and refused.stderr.count("\n") == 1, refused.stderr
    assert "zero length" in refused.stderr and "--normals robust" in refused.stderr
