"""Readers of the labeled real models for ``mslnet eval``: PCEDNet's ABC and SHREC test sets,
ABC model 00005, PIE-NET's 1024-point ABC set and the fandisk mesh (clean and noisy), as
published by their authors. They are not in the repository: ``data_root`` finds them in
``$MSLNET_DATA`` or a ``shared/data`` folder beside the checkout, and a set that is not there is
skipped with a warning.

Each reader yields ``EvalCloud``s: xyz only (every method estimates its own normals), labels by
the set's own convention (``CONVENTIONS``), and the stored predictions of other methods on the
very same points. Coordinates are scaled so that the bounding-box diagonal is 1. These sets are
for evaluation only: nothing here is ever used to train or to choose a threshold.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path
from typing import NamedTuple

import numpy as np

__all__ = ["REAL_SETS", "EvalCloud", "data_root", "real_set"]

PCEDNET_SETS = {"pced-abc": "abc", "pced-abc-noise": "abc_noise_0.04", "pced-shrec": "shrec"}
REAL_SETS = (*PCEDNET_SETS, "abc00005", "pienet1024", "fandisk", "fandisk-noisy")
"""Names accepted by ``real_set``."""

CONVENTIONS = {
    "pced-abc": "PCEDNet's labels (class 2 = sharp, a band about one point wide)",
    "pced-abc-noise": "PCEDNet's labels of the clean twin (class 2 = sharp)",
    "pced-shrec": "PCEDNet's labels (class 2 = sharp)",
    "abc00005": "mesh vertices on ABC sharp curves (vert_indices; one vertex wide)",
    "pienet1024": "PIE-NET's edge-point labels (a wide band, ~29 % of points)",
    "fandisk": "mesh vertices within 1.0 h of an edge with dihedral angle > 30 deg (BENCHMARK rule)",
    "fandisk-noisy": "the clean fandisk's labels on the noisy vertices",
}

PEER_NAMES = {
    "pced": "= PCEDNet (default-trained, its class 2)",
    "abc": "= PCEDNet trained on ABC",
    "shrec": "= PCEDNet trained on SHREC",
    "tc": "= PCEDNet variant tc",
    "fc": "= PCEDNet's fully-connected variant",
    "fc2c": "= fc, 2 classes",
    "fcabc": "= fc trained on ABC",
    "fcshrec": "= fc trained on SHREC",
    "cnn": "= PCEDNet's CNN variant",
    "cnnabc": "= cnn trained on ABC",
    "cnnshrec": "= cnn trained on SHREC",
    "CA": "= covariance analysis",
    "fee": "= feature edge extraction",
    "PCPNet": "= PCPNet (its only positive class, 1)",
    "pcpnetabc": "= PCPNet trained on ABC",
    "ecnet": "= EC-Net (pre-trained)",
    "pienet": "= PIE-NET stage-1 edge probability",
}
"""What each stored peer prediction is (keys of ``EvalCloud.peers``)."""


class EvalCloud(NamedTuple):
    """A labeled cloud to score: one real model here, or a generated shape
    (``mslcore.evaluation.sets``, with no peers).

    name : str; points : (n, 3) float64, bbox diagonal 1; labels : (n,) bool sharp.
    peers : {method: (n,) float scores}, stored predictions of other methods (0/1 labels, or
        probabilities where the source has them), aligned with ``points``.
    """

    name: str
    points: np.ndarray
    labels: np.ndarray
    peers: dict


def data_root() -> Path:
    """``$MSLNET_DATA`` or the ``shared/data`` folder beside the repository."""
    env = os.environ.get("MSLNET_DATA")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[3] / "shared" / "data"


def _normalise(points: np.ndarray, reference: np.ndarray | None = None) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    ref = points if reference is None else np.asarray(reference, dtype=np.float64)
    low = ref.min(axis=0)
    diagonal = float(np.linalg.norm(np.ptp(ref, axis=0))) or 1.0
    return (points - low) / diagonal


def _peer_positive(classes: np.ndarray) -> np.ndarray:
    """A stored PCEDNet-site prediction as 0/1: class 2 (sharp); PCPNet's outputs, which use
    only the second colour (class 1), count that class."""
    classes = np.asarray(classes)
    positive = 2 if (classes == 2).any() or not (classes == 1).any() else 1
    return (classes == positive).astype(np.float32)


def _read_ply_xyz(path: Path) -> np.ndarray:
    from plyfile import PlyData

    vertex = PlyData.read(str(path))["vertex"]
    return np.column_stack([vertex["x"], vertex["y"], vertex["z"]]).astype(np.float64)


def pcednet_set(root: Path, folder: str) -> Iterator[EvalCloud]:
    """PCEDNet's supplementary ABC / noisy ABC / SHREC models with the stored peer predictions."""
    base = root / "pcednet_supp" / folder
    stored = np.load(base / "labels_gt_and_method_predictions.npz")
    by_model: dict[str, dict[str, np.ndarray]] = {}
    for key in stored.files:
        model, method = key.split("__", 1)
        by_model.setdefault(model, {})[method] = stored[key]
    for model in sorted(by_model):
        arrays = by_model[model]
        points = _read_ply_xyz(base / "gt_ply" / f"{model}.ply")
        labels = arrays.pop("gt") == 2
        if len(labels) != len(points):
            raise ValueError(f"{base}/{model}: {len(points)} points but {len(labels)} labels")
        peers = {method: _peer_positive(v) for method, v in sorted(arrays.items())}
        yield EvalCloud(f"{folder}/{model}", _normalise(points), labels, peers)


def abc00005(root: Path) -> Iterator[EvalCloud]:
    """The MSL-Net authors' ABC00005 cloud (mesh vertices) with labels derived from its ABC yml."""
    base = root / "mslnet_official"
    points = np.loadtxt(base / "abc21_xyz" / "ABC00005.txt", dtype=np.float64)[:, :3]
    labels = (
        np.loadtxt(base / "ABC00005_sharp_labels_derived_from_nhrep_00000006.txt", dtype=np.int64)
        == 1
    )
    yield EvalCloud("ABC00005", _normalise(points), labels, {})


def pienet_sparse(root: Path) -> Iterator[EvalCloud]:
    """PIE-NET's 128 ABC clouds of 1,024 points with its edge labels and its stage-1 output."""
    from scipy.io import loadmat

    for name in ("test_pred_101.mat", "test_pred_102.mat"):
        mat = loadmat(str(root / "pienet_sparse1024" / name))
        clouds, labels = mat["input_point_cloud"], mat["input_labels_key_p"]
        logits = mat["pred_labels_key_p_val"].astype(np.float64)
        logits -= logits.max(axis=2, keepdims=True)
        prob = np.exp(logits[..., 1]) / np.exp(logits).sum(axis=2)
        for i in range(len(clouds)):
            yield EvalCloud(
                f"{name[:-4]}/{i:02d}",
                _normalise(clouds[i]),
                labels[i] == 1,
                {"pienet": prob[i].astype(np.float32)},
            )


def fandisk(root: Path, *, noisy: bool = False) -> Iterator[EvalCloud]:
    """Hoppe's fandisk, vertices labeled by the BENCHMARK rule (dihedral angle > 30°, band 1.0 h)."""
    import trimesh

    from mslcore.training.labels import mesh_sharp_segments, sharp_labels

    clean = trimesh.load(root / "fandisk" / "fandisk.off", process=False)
    vertices = _normalise(clean.vertices)
    mesh = trimesh.Trimesh(vertices, clean.faces, process=False)
    spacing = float(np.sqrt(mesh.area / len(vertices)))
    labels = sharp_labels(vertices, mesh_sharp_segments(mesh), spacing)
    points = vertices
    if noisy:
        twin = trimesh.load(root / "fandisk" / "fandisk_noisy0.1.off", process=False)
        if len(twin.vertices) != len(vertices):
            raise ValueError("the noisy fandisk does not share the clean one's vertices")
        points = _normalise(twin.vertices, reference=clean.vertices)
    yield EvalCloud("fandisk" + ("-noisy" if noisy else ""), points, labels, {})


def real_set(
    name: str, *, root: str | Path | None = None, limit: int | None = None
) -> Iterator[EvalCloud]:
    """The clouds of one real set (see ``REAL_SETS``).

    Parameters
    ----------
    name : str
        One of ``REAL_SETS``.
    root : path, optional
        The shared data folder (default ``data_root()``).
    limit : int, optional
        Only the first ``limit`` clouds.

    Yields
    ------
    EvalCloud
    """
    if name not in REAL_SETS:
        raise ValueError(f"unknown real set {name!r}; expected one of {REAL_SETS}")
    root = Path(root) if root else data_root()
    if not root.is_dir():
        raise FileNotFoundError(f"shared data folder not found: {root} (set MSLNET_DATA)")
    if name in PCEDNET_SETS:
        clouds = pcednet_set(root, PCEDNET_SETS[name])
    elif name == "abc00005":
        clouds = abc00005(root)
    elif name == "pienet1024":
        clouds = pienet_sparse(root)
    else:
        clouds = fandisk(root, noisy=name == "fandisk-noisy")
    for i, cloud in enumerate(clouds):
        if limit is not None and i >= limit:
            return
        yield cloud
