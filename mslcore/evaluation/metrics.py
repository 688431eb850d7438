"""Accuracy metrics of BENCHMARKS.md (Section IV-B of the paper), per cloud.

Precision and recall are named correctly here: the paper's "Recall" (Eq. 14) is precision.
"""

from __future__ import annotations

import numpy as np


def confusion(labels: np.ndarray, predicted: np.ndarray) -> tuple[int, int, int, int]:
    """(TP, FP, TN, FN) of boolean arrays."""
    labels, predicted = np.asarray(labels, bool), np.asarray(predicted, bool)
    tp = int(np.count_nonzero(labels & predicted))
    fp = int(np.count_nonzero(~labels & predicted))
    fn = int(np.count_nonzero(labels & ~predicted))
    return tp, fp, len(labels) - tp - fp - fn, fn


def f1_score(labels: np.ndarray, predicted: np.ndarray) -> float:
    """F1 of the sharp class; NaN when there is nothing to find and nothing was found.

    (Scoring such a cloud 1.0 would let set means reward methods that predict nothing.)
    """
    tp, fp, _, fn = confusion(labels, predicted)
    return 2.0 * tp / (2 * tp + fp + fn) if (tp + fp + fn) else float("nan")


def mcc(labels: np.ndarray, predicted: np.ndarray) -> float:
    """Matthews correlation coefficient (PCEDNet's metric); 0 when undefined."""
    tp, fp, tn, fn = (float(v) for v in confusion(labels, predicted))
    denom = np.sqrt((tp + fp) * (tp + fn) * (tn + fp) * (tn + fn))
    return float((tp * tn - fp * fn) / denom) if denom else 0.0


def roc_auc(labels: np.ndarray, scores: np.ndarray) -> float:
    """Area under the ROC curve by the rank-sum formula (ties averaged); NaN with one class."""
    from scipy.stats import rankdata

    labels = np.asarray(labels, bool)
    n_pos, n_neg = int(labels.sum()), int((~labels).sum())
    if not n_pos or not n_neg:
        return float("nan")
    ranks = rankdata(scores)
    return float((ranks[labels].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def distance_metrics(
    points: np.ndarray, labels: np.ndarray, predicted: np.ndarray
) -> tuple[float, float, float]:
    """(D_P, D_G, D_mean) of Eqs. 10-12, in units of the cloud's bounding-box diagonal.

    D_P: mean distance of predicted sharp points to the nearest true one; D_G the converse.
    NaN where a side is empty.
    """
    from scipy.spatial import cKDTree

    points = np.asarray(points, dtype=np.float64)
    diagonal = float(np.linalg.norm(np.ptp(points, axis=0))) or 1.0
    truth, found = points[np.asarray(labels, bool)], points[np.asarray(predicted, bool)]
    if not len(truth) or not len(found):
        return float("nan"), float("nan"), float("nan")
    d_p = float(cKDTree(truth).query(found)[0].mean()) / diagonal
    d_g = float(cKDTree(found).query(truth)[0].mean()) / diagonal
    return d_p, d_g, (d_p + d_g) / 2.0


def cloud_metrics(
    points: np.ndarray,
    labels: np.ndarray,
    scores: np.ndarray,
    threshold: float,
    predicted: np.ndarray | None = None,
) -> dict:
    """Every metric of one cloud at a threshold (Table II columns plus F1, MCC, AUC).

    predicted : the method's labels when they are not simply ``scores >= threshold`` (ours
        drop specks); AUC always comes from the scores.
    """
    predicted = np.asarray(scores) >= threshold if predicted is None else np.asarray(predicted)
    tp, fp, tn, fn = confusion(labels, predicted)
    d_p, d_g, d_mean = distance_metrics(points, labels, predicted)
    n = tp + fp + tn + fn
    return {
        "D_P": d_p,
        "D_G": d_g,
        "D_mean": d_mean,
        "accuracy": (tp + tn) / n if n else float("nan"),
        "precision": tp / (tp + fp) if tp + fp else float("nan"),
        "recall": tp / (tp + fn) if tp + fn else float("nan"),
        "FPR": fp / (fp + tn) if fp + tn else float("nan"),
        "F1": f1_score(labels, predicted),
        "MCC": mcc(labels, predicted),
        "AUC": roc_auc(labels, scores),
    }


def column_means(rows: list[dict], columns: tuple[str, ...]) -> dict:
    """Per column, the mean over the rows (one per cloud; NaN-aware: NaN when no row has a
    finite value), plus ``n_clouds``: how a set's per-cloud scores become its table row."""
    out = {}
    for column in columns:
        values = np.array([r[column] for r in rows], dtype=np.float64)
        out[column] = float(np.nanmean(values)) if np.isfinite(values).any() else float("nan")
    out["n_clouds"] = len(rows)
    return out
