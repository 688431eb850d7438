"""Calibration and thresholds of a trained model, fitted on whole validation clouds (never
test seeds): Platt scaling folded into the network's output layers, then each band's threshold
and speck size by mean per-cloud F1, as ``mslnet eval`` scores a set.

Only fitting lives here; ``detect`` applies what the card and the weights hold.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable, Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from mslcore.config import THIN_BAND, DetectConfig, TrainConfig
from mslcore.model import LoadedModel, MSLNet, load_model, rewrite_card
from mslcore.pipeline import detect_bands
from mslcore.training.labels import LabeledCloud, sharp_labels
from mslcore.training.samples import training_clouds, validation_seeds

THRESHOLDS = np.round(np.arange(0.05, 0.951, 0.025), 3)  # the candidates a threshold is picked from
MIN_POINTS = (0, 2, 3, 4, 6, 8)  # the candidate speck sizes (DetectConfig.min_feature_points)


def _mean_f1(tp: np.ndarray, found: np.ndarray, positives: np.ndarray) -> np.ndarray:
    """Mean per-cloud F1 along the last axis, as ``mslnet eval`` scores a set
    (``metrics.f1_score``): a cloud with nothing to find and nothing found is left out of the
    mean, not counted 1.0, which would let a few edge-free clouds decide the threshold."""
    denom = positives + found
    f1 = np.where(denom > 0, 2 * tp / np.maximum(denom, 1), 0.0)
    scored = (denom > 0).sum(axis=-1)
    return np.where(scored > 0, f1.sum(axis=-1) / np.maximum(scored, 1), 0.0)


def choose_threshold(
    probabilities: np.ndarray, labels: np.ndarray, groups: np.ndarray
) -> tuple[float, float]:
    """The threshold of THRESHOLDS that maximises mean per-cloud F1 (``_mean_f1``) of
    ``probabilities >= threshold``; returns (threshold, F1)."""
    _, group = np.unique(groups, return_inverse=True)
    n_groups = group.max() + 1
    truth = labels == 1
    positives = np.bincount(group, weights=truth, minlength=n_groups)
    counts = []
    for t in THRESHOLDS:
        predicted = probabilities >= t
        tp = np.bincount(group, weights=predicted & truth, minlength=n_groups)
        counts.append((tp, np.bincount(group, weights=predicted, minlength=n_groups)))
    tp, found = (np.array(c) for c in zip(*counts))
    f1 = _mean_f1(tp, found, positives[None, :])
    best = int(np.argmax(f1))
    return float(THRESHOLDS[best]), float(f1[best])


def threshold_clouds(train: TrainConfig, workers: int = 2) -> Iterator[LabeledCloud]:
    """The whole clouds thresholds are picked on: validation seeds (never test seeds), drawn
    like the training shapes (sizes, samplings, noise levels), ``train.threshold_shapes`` of them."""
    return training_clouds(validation_seeds(train, train.threshold_shapes), train, workers)


def threshold_provenance(train: TrainConfig, *, early_stopping: bool = False) -> str:
    """What the card says of how its thresholds were picked (``early_stopping``: the card's
    validation section also names early stopping's clouds, which are others)."""
    seeds = validation_seeds(train, train.threshold_shapes)
    text = (
        f"picked on {len(seeds)} whole validation clouds (seeds {seeds.start}-"
        f"{seeds.stop - 1}) with the speck size (min_feature_points), by "
        "mean per-cloud F1 as mslnet eval scores a set; mean_f1_at_threshold is over those clouds"
    )
    if early_stopping:
        text += "; shapes and seeds above are early stopping's and calibration's"
    return text


def pick_thresholds(
    model: LoadedModel, clouds: Iterable[LabeledCloud], progress: Callable | None = None
) -> dict[str, tuple[float, int, float]]:
    """Each band's (threshold, speck size, mean per-cloud F1) over whole clouds, labeled by
    ``detect`` as a user's cloud would be: "standard" on the BENCHMARK labels, "thin" on the
    THIN_BAND ones; the pair of THRESHOLDS x MIN_POINTS with the best mean F1."""
    bands = ("standard", "thin") if model.has_thin else ("standard",)
    grid = [(t, m) for m in MIN_POINTS for t in THRESHOLDS]
    # xyz only, on the normals the model was trained with (as mslnet eval runs it)
    trained = model.config.normals
    config = DetectConfig(normals=trained if trained in ("robust", "pca") else "robust")
    counts = {band: [] for band in bands}  # per cloud: (tp, found) per grid pair, positives
    for cloud in clouds:
        scores = detect_bands(cloud.points, config=config, model=model)
        truth = {"standard": cloud.labels}
        if "thin" in bands:
            truth["thin"] = sharp_labels(
                cloud.clean_points, cloud.sharp_segments, cloud.spacing, band=THIN_BAND
            )
        for band in bands:
            sizes = {t: scores.group_sizes(band, t) for t in THRESHOLDS}
            found = [sizes[t] >= max(m, 1) for t, m in grid]
            tp = [np.count_nonzero(f & truth[band]) for f in found]
            counts[band].append(
                (tp, [np.count_nonzero(f) for f in found], np.count_nonzero(truth[band]))
            )
        if progress:
            progress()
    chosen = {}
    for band in bands:
        tp, found, positives = (np.array(c, dtype=np.float64) for c in zip(*counts[band]))
        f1 = _mean_f1(tp.T, found.T, positives[None, :])  # (grid pairs,)
        best = int(np.argmax(f1))
        chosen[band] = (float(grid[best][0]), int(grid[best][1]), float(f1[best]))
    return chosen


def calibrate_logits(net: MSLNet, x: np.ndarray, y: np.ndarray, *, band: str = "standard") -> dict:
    """Platt scaling, folded into the network: a band's logit d becomes a*d + b.

    d is the sharp-vs-not logit difference (``band="thin"``: the thin head's logit); a and b
    minimise the cross-entropy on (x, y); the output layer is rewritten so the saved network
    gives calibrated probabilities with no extra step at inference.
    """
    with torch.no_grad():  # not inference_mode: d takes part in the fit below
        folded = LoadedModel(net, DetectConfig(), {}).nets[0]
        logits = torch.cat(
            [folded(torch.from_numpy(x[b : b + 32_768])) for b in range(0, len(x), 32_768)]
        )
        d = (logits[:, 2] if band == "thin" else logits[:, 1] - logits[:, 0]).double()
    target = torch.from_numpy(y == 1).double()
    ab = torch.tensor([1.0, 0.0], dtype=torch.float64, requires_grad=True)
    optimiser = torch.optim.LBFGS([ab], max_iter=100, line_search_fn="strong_wolfe")

    def closure():
        optimiser.zero_grad()
        loss = nn.functional.binary_cross_entropy_with_logits(ab[0] * d + ab[1], target)
        loss.backward()
        return loss

    optimiser.step(closure)
    a, b = (float(v) for v in ab.detach())
    with torch.no_grad():  # l1' - l0' = a (l1 - l0) + b
        layer = net.thin if band == "thin" else net.classifier
        layer.weight.mul_(a)
        layer.bias.mul_(a)
        layer.bias[-1] += b
    return {"method": "platt, folded into the classifier", "a": round(a, 5), "b": round(b, 5)}


def pick_on_validation(
    model: LoadedModel, train: TrainConfig, *, workers: int, quiet: bool
) -> dict[str, tuple[float, int, float]]:
    """``pick_thresholds`` on ``threshold_clouds(train)``, with a progress bar."""
    with tqdm(total=train.threshold_shapes, desc="thresholds", unit="shape", disable=quiet) as bar:
        return pick_thresholds(model, threshold_clouds(train, workers), bar.update)


def rethreshold(
    path: str | Path,
    *,
    threshold_shapes: int | None = None,
    workers: int = 2,
    quiet: bool = False,
    command: str | None = None,
) -> dict:
    """Re-pick a saved model's thresholds (every band) on whole validation clouds and write them
    into its card; the weights stay as they are. The clouds are drawn as its training drew them
    (its card's seed and noise levels). Returns the new card."""
    model = load_model.__wrapped__(str(path))  # a fresh copy, not the cached one
    known = TrainConfig.__dataclass_fields__
    recorded = {k: v for k, v in model.card.get("training", {}).items() if k in known}
    train = TrainConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in recorded.items()})
    if threshold_shapes is not None:
        train = replace(train, threshold_shapes=threshold_shapes)
    chosen = pick_on_validation(model, train, workers=workers, quiet=quiet)
    card = record_thresholds(json.loads(json.dumps(model.card)), chosen, train)
    card["threshold_command"] = command
    rewrite_card(path, card)
    return card


def record_thresholds(card: dict, chosen: dict, train: TrainConfig) -> dict:
    """Write ``pick_thresholds``' picks, and where they were picked, into a card (returned)."""
    card["threshold"], card["min_feature_points"], f1 = chosen["standard"]
    card.setdefault("validation", {})["mean_f1_at_threshold"] = round(f1, 4)
    card["validation"]["thresholds"] = threshold_provenance(
        train, early_stopping="shapes" in card["validation"]
    )
    if "thin" in chosen:
        thin = card.setdefault("thin", {})
        thin["threshold"], thin["min_feature_points"], thin_f1 = chosen["thin"]
        thin["validation_mean_f1_at_threshold"] = round(thin_f1, 4)
    return card
