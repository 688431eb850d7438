"""Training (Section IV-A): balanced samples from generated CAD shapes, Adam, cross-entropy.

Features come from ``pipeline.compute_features``, the code inference runs. Validation uses
separate generator seeds; the shipped threshold is the one that maximises mean F1 over whole
validation clouds (not the balanced samples, whose class ratio is not the real one).
"""

from __future__ import annotations

import hashlib
import json
import time
import zlib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import nn
from tqdm import tqdm

from mslcore import __version__
from mslcore.config import FEATURE_VERSION, THIN_BAND, DetectConfig, TrainConfig
from mslcore.model import LoadedModel, MSLNet, load_model, rewrite_card, save_model
from mslcore.pipeline import compute_features, detect_bands
from mslcore.training.synthetic import (
    SAMPLINGS,
    TRAINING_SEEDS,
    VALIDATION_SEEDS,
    LabeledCloud,
    generate_clouds,
    sharp_labels,
)

SIZES = (1_000, 30_000)  # points per training shape, drawn per shape (down to PIE-NET's 1k)


def balanced_sample(
    cloud: LabeledCloud,
    rng: np.random.Generator,
    *,
    negatives_per_positive: float,
    hard_fraction: float,
    max_positives: int = 600,
) -> np.ndarray:
    """Indices: sharp points (capped) plus non-sharp ones, a share of them 1-3 h from an edge."""
    labels = cloud.labels
    positives = np.flatnonzero(labels)
    negatives = np.flatnonzero(~labels)
    if len(positives) > max_positives:
        positives = rng.choice(positives, max_positives, replace=False)
    n_neg = int(max(len(positives), 200) * negatives_per_positive)
    hard = np.empty(0, dtype=np.int64)
    if len(positives) and hard_fraction > 0:
        dist, _ = cKDTree(cloud.clean_points[labels]).query(cloud.clean_points[negatives], k=1)
        near = negatives[dist <= 3.0 * cloud.spacing]
        hard = rng.choice(near, min(len(near), int(n_neg * hard_fraction)), replace=False)
    rest = np.setdiff1d(negatives, hard, assume_unique=True)
    easy = rng.choice(rest, min(len(rest), n_neg - len(hard)), replace=False)
    return np.concatenate([positives, hard, easy])


def check_samplings(samplings: tuple[str, ...]) -> None:
    """ValueError unless ``samplings`` (``TrainConfig.samplings``) is a non-empty list of
    generator samplings."""
    bad = [s for s in samplings if s not in SAMPLINGS]
    if not samplings or bad:
        raise ValueError(f"samplings must be drawn from {', '.join(SAMPLINGS)}, got {samplings}")


def _training_clouds(seeds: Iterable[int], train: TrainConfig, workers: int):
    """Shapes with varied sampling, density and noise (noise level chosen per seed; a scan keeps
    its own range noise)."""
    check_samplings(train.samplings)
    seeds = list(seeds)
    kinds = train.samplings
    for k, sampling in enumerate(kinds):
        for cloud in generate_clouds(
            seeds[k :: len(kinds)], n_points=SIZES, sampling=sampling, workers=workers
        ):
            rng = np.random.default_rng(zlib.crc32(cloud.name.encode()))
            noise = train.noise_levels[rng.integers(len(train.noise_levels))]
            if noise and sampling != "scan":
                noisy = cloud.clean_points + rng.normal(scale=noise, size=cloud.clean_points.shape)
                cloud = cloud._replace(points=noisy)
            yield cloud


def build_dataset(
    clouds: Iterable[LabeledCloud],
    config: DetectConfig,
    train: TrainConfig,
    *,
    rng: np.random.Generator,
    keep_whole: bool = False,
    progress: Callable | None = None,
):
    """Descriptors, labels, thin-band labels, cloud index and from-a-scan flag of balanced
    samples (or of every point when ``keep_whole``)."""
    xs, ys, thins, groups, scans = [], [], [], [], []
    for g, cloud in enumerate(clouds):
        feats = compute_features(cloud.points, config=config)
        if keep_whole:
            pick = feats.order  # every row, each with its own point's label
            rows = np.arange(len(pick))
        else:
            pick = balanced_sample(
                cloud,
                rng,
                negatives_per_positive=train.negatives_per_positive,
                hard_fraction=train.hard_negative_fraction,
                max_positives=train.positives_per_shape,
            )
            position = np.empty_like(feats.order)
            position[feats.order] = np.arange(len(feats.order))
            rows = position[pick]
        xs.append(feats.descriptors[rows])
        ys.append(cloud.labels[pick].astype(np.int64))
        thin = sharp_labels(
            cloud.clean_points[pick], cloud.sharp_segments, cloud.spacing, band=THIN_BAND
        )
        thins.append(thin.astype(np.float32))
        groups.append(np.full(len(pick), g, dtype=np.int32))
        scans.append(np.full(len(pick), cloud.stray is not None))  # only scans know their strays
        if progress:
            progress()
    return (
        _stack(xs),
        np.concatenate(ys),
        np.concatenate(thins),
        np.concatenate(groups),
        np.concatenate(scans),
    )


def _stack(blocks: list[np.ndarray]) -> np.ndarray:
    """np.concatenate that frees each block once copied: peak memory is the result plus one
    block, not twice the result (the descriptors of 1,500 shapes are ~9 GB)."""
    out = np.empty((sum(len(b) for b in blocks), *blocks[0].shape[1:]), dtype=blocks[0].dtype)
    start = 0
    while blocks:
        block = blocks.pop(0)
        out[start : start + len(block)] = block
        start += len(block)
    return out


def _column_stats(x: np.ndarray, chunk: int = 65_536) -> tuple[np.ndarray, np.ndarray]:
    """Mean and standard deviation of each column, a chunk of rows at a time (x.std would
    allocate a full-size temporary)."""
    total = np.zeros(x.shape[1])
    squares = np.zeros(x.shape[1])
    for start in range(0, len(x), chunk):
        block = x[start : start + chunk].astype(np.float64)
        total += block.sum(axis=0)
        squares += np.square(block).sum(axis=0)
    mean = total / len(x)
    return mean, np.sqrt(np.maximum(squares / len(x) - mean**2, 0.0))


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


def _validation_seeds(train: TrainConfig, n: int) -> range:
    """The first n validation seeds of a training seed (early stopping, calibration, thresholds)."""
    start = VALIDATION_SEEDS.start + train.seed * 1_000
    return range(start, start + n)


def threshold_clouds(train: TrainConfig, workers: int = 2) -> Iterator[LabeledCloud]:
    """The whole clouds thresholds are picked on: validation seeds (never test seeds), drawn
    like the training shapes (sizes, samplings, noise levels), ``train.threshold_shapes`` of them."""
    return _training_clouds(_validation_seeds(train, train.threshold_shapes), train, workers)


def threshold_provenance(train: TrainConfig, *, early_stopping: bool = False) -> str:
    """What the card says of how its thresholds were picked (``early_stopping``: the card's
    validation section also names early stopping's clouds, which are others)."""
    seeds = _validation_seeds(train, train.threshold_shapes)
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


def _load_or_build(cache_dir, config, train, train_seeds, val_seeds, workers, rng, quiet) -> dict:
    """Training and validation arrays, from the cache when the same data was built before."""
    key = json.dumps(
        [
            config.to_dict(),
            FEATURE_VERSION,
            [
                train.noise_levels,
                train.negatives_per_positive,
                train.hard_negative_fraction,
                train.positives_per_shape,
                train.seed,
            ],
            THIN_BAND,
            train_seeds.start,
            train_seeds.stop,
            val_seeds.start,
            val_seeds.stop,
            SIZES,
            # only when not the default, so that the arrays cached before the option still hit
            *([list(train.samplings)] if train.samplings != TrainConfig.samplings else []),
        ],
        sort_keys=True,
        default=list,
    )
    cached = (
        Path(cache_dir) / f"data-{hashlib.sha1(key.encode()).hexdigest()[:16]}.npz"
        if cache_dir
        else None
    )
    if cached is not None and cached.is_file():
        with np.load(cached) as stored:
            return dict(stored)
    bar = tqdm(
        total=len(train_seeds) + len(val_seeds), desc="features", unit="shape", disable=quiet
    )
    x, y, yt, _, scanned = build_dataset(
        _training_clouds(train_seeds, train, workers), config, train, rng=rng, progress=bar.update
    )
    xv, yv, ytv, gv, _ = build_dataset(
        _training_clouds(val_seeds, train, workers),
        config,
        train,
        rng=rng,
        keep_whole=True,
        progress=bar.update,
    )
    bar.close()
    data = {"x": x, "y": y, "yt": yt, "s": scanned, "xv": xv, "yv": yv, "ytv": ytv, "gv": gv}
    if cached is not None:
        cached.parent.mkdir(parents=True, exist_ok=True)
        np.savez(cached, **data)
    return data


def load_teacher(path: str | Path | None, config: DetectConfig) -> LoadedModel | None:
    """The distillation teacher at ``path`` (None: no teacher); ValueError when it describes
    points unlike the network to be trained, FileNotFoundError when it is missing."""
    if path is None:
        return None
    model = load_model.__wrapped__(str(path))  # a fresh copy, not the cached one
    differ = model.config.feature_differences(config)
    if differ:
        raise ValueError(
            f"teacher {path} was trained on other features ({', '.join(differ)}); "
            "train the student with the teacher's settings"
        )
    return model


def training_targets(
    x: np.ndarray,
    y: np.ndarray,
    y_thin: np.ndarray,
    teacher: LoadedModel | None,
    mix: float,
    taught: np.ndarray | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Each sample's target probability per band: its label, or with a teacher (distillation)
    ``mix`` x the teacher's probability + (1 - mix) x the label, on the samples ``taught``
    ((n,) bool; None: all)."""
    standard, thin = y.astype(np.float32), y_thin.astype(np.float32)
    if teacher is not None and mix > 0:
        # every row through the teacher, a batch at a time: x[taught] would copy the descriptors
        guess = teacher.predict_bands(x, ("standard", "thin"))
        rows = slice(None) if taught is None else taught
        standard[rows] = mix * guess["standard"][rows] + (1 - mix) * standard[rows]
        thin[rows] = mix * guess["thin"][rows] + (1 - mix) * thin[rows]
    return torch.from_numpy(standard), torch.from_numpy(thin)


def teaches_scans(teacher: LoadedModel) -> bool:
    """Whether a teacher saw scans in training (its card's samplings; cards from before the
    option trained on the three samplings of surfaces only): a teacher teaches only the
    kind of cloud it learnt, the labels teach the rest."""
    samplings = teacher.card.get("training", {}).get("samplings", TrainConfig.samplings)
    return "scan" in samplings


def train_model(
    output: str | Path,
    *,
    config: DetectConfig = DetectConfig(),
    train: TrainConfig = TrainConfig(),
    workers: int = 2,
    quiet: bool = False,
    cache_dir: str | Path | None = None,
    command: str | None = None,
    teacher: str | Path | None = None,
) -> dict:
    """Generate data, train MSL-Net, pick the threshold on validation clouds, save; returns the card.

    cache_dir : where to keep the computed training arrays, keyed by everything they depend on,
        so a second run with other optimiser settings skips data generation.
    teacher : a trained model (an ensemble, typically) whose probabilities, mixed with the labels
        by ``train.teacher_mix``, are the targets: one network learns what several know.
    """
    start = time.time()
    check_samplings(train.samplings)
    teacher_model = load_teacher(teacher, config)  # before the data: a bad one fails at once
    torch.manual_seed(train.seed)
    rng = np.random.default_rng(train.seed)
    n_val = train.validation_shapes
    train_seeds = range(
        TRAINING_SEEDS.start + train.seed * 10_000,
        TRAINING_SEEDS.start + train.seed * 10_000 + train.n_shapes,
    )
    val_seeds = _validation_seeds(train, n_val)
    data = _load_or_build(cache_dir, config, train, train_seeds, val_seeds, workers, rng, quiet)
    x, y, y_thin, xv, yv, yv_thin, gv = (data[k] for k in ("x", "y", "yt", "xv", "yv", "ytv", "gv"))
    feature_s = time.time() - start

    arch = dict(
        scales=config.scales,
        n_features=len(config.features),
        hidden=train.hidden,
        n_extra=config.extra_width,
        thin_head=True,
    )
    net = MSLNet(**arch)
    mean, std = _column_stats(x)
    net.mean.copy_(torch.from_numpy(mean))
    net.std.copy_(torch.from_numpy(std + 1e-3))
    xt = torch.from_numpy(x)
    scanned = data.get("s")
    taught = None
    if teacher_model is not None and scanned is not None and not teaches_scans(teacher_model):
        taught = ~scanned
    target, target_thin = training_targets(x, y, y_thin, teacher_model, train.teacher_mix, taught)
    optimiser = torch.optim.Adam(net.parameters(), lr=train.learning_rate)
    schedule = torch.optim.lr_scheduler.ReduceLROnPlateau(
        optimiser, mode="max", factor=0.5, patience=2
    )
    loss_fn, thin_loss_fn = nn.CrossEntropyLoss(), nn.BCEWithLogitsLoss()
    best_f1, best_state, threshold, stale, history = -1.0, None, 0.5, 0, []
    epochs = tqdm(range(train.max_epochs), desc="training", unit="epoch", disable=quiet)
    for epoch in epochs:
        net.train()
        perm = torch.randperm(len(xt))
        total = 0.0
        for b in range(0, len(perm), train.batch_size):
            idx = perm[b : b + train.batch_size]
            optimiser.zero_grad()
            out = net(xt[idx])
            p = target[idx]  # the sharp class's probability: a label, or a teacher's mix
            loss = loss_fn(out[:, :2], torch.stack([1 - p, p], 1))
            loss = loss + thin_loss_fn(out[:, 2], target_thin[idx])
            loss.backward()
            optimiser.step()
            total += float(loss.detach()) * len(idx)
        # early stopping on what users get: mean F1 over whole validation clouds at the best threshold
        net.eval()
        epoch_threshold, val_f1 = choose_threshold(LoadedModel(net, config, {}).predict(xv), yv, gv)
        schedule.step(val_f1)
        history.append(
            {
                "epoch": epoch + 1,
                "train_loss": round(total / len(perm), 5),
                "val_f1": round(val_f1, 4),
                "threshold": epoch_threshold,
            }
        )
        epochs.set_postfix(loss=f"{total / len(perm):.4f}", val_f1=f"{val_f1:.4f}")
        if val_f1 > best_f1 + 1e-4:
            best_f1, threshold, stale = val_f1, epoch_threshold, 0
            best_state = {k: v.clone() for k, v in net.state_dict().items()}
        else:
            stale += 1
            if stale >= train.patience:
                break
    net.load_state_dict(best_state)
    # training saw balanced classes, real clouds are ~10 % sharp: recalibrate on the validation
    # clouds so the probability means what it says, then choose the threshold on that scale
    calibration = calibrate_logits(net, xv, yv)
    thin_calibration = calibrate_logits(net, xv, yv_thin, band="thin")
    # then the thresholds, on more whole clouds than early stopping holds in memory
    with tqdm(total=train.threshold_shapes, desc="thresholds", unit="shape", disable=quiet) as bar:
        chosen = pick_thresholds(
            LoadedModel(net, config, {}), threshold_clouds(train, workers), bar.update
        )
    (threshold, min_points, best_f1) = chosen["standard"]
    (thin_threshold, thin_min_points, thin_f1) = chosen["thin"]
    card = {
        "name": "mslnet-default",
        "version": __version__,
        "threshold": threshold,
        "min_feature_points": min_points,
        "command": command,
        "data": f"{train.n_shapes} generated CAD shapes (mslcore.training.synthetic, seeds {train_seeds.start}-"
        f"{train_seeds.stop - 1}), samplings {list(train.samplings)}, noise levels {list(train.noise_levels)}, "
        f"{SIZES[0]}-{SIZES[1]} points; {len(x)} balanced samples",
        "validation": {
            "shapes": n_val,
            "seeds": f"{val_seeds.start}-{val_seeds.stop - 1}",
            "mean_f1_at_threshold": round(best_f1, 4),
            "calibration": calibration,
            "thresholds": threshold_provenance(train, early_stopping=True),
        },
        "thin": {
            "band": THIN_BAND,
            "threshold": thin_threshold,
            "min_feature_points": thin_min_points,
            "validation_mean_f1_at_threshold": round(thin_f1, 4),
            "calibration": thin_calibration,
        },
        "training": {
            **{k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(train).items()},
            "epochs_run": len(history),
            "feature_seconds": round(feature_s, 1),
            "total_seconds": round(time.time() - start, 1),
        },
        "config": config.to_dict(),
        "history": history,
    }
    if teacher_model is not None:
        card["teacher"] = {
            "file": Path(teacher).name,
            "command": teacher_model.card.get("command"),
            "networks": len(teacher_model.nets),
            "mix": train.teacher_mix,
        }
    save_model(output, net, config, card)
    return card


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
    with tqdm(total=train.threshold_shapes, desc="thresholds", unit="shape", disable=quiet) as bar:
        chosen = pick_thresholds(model, threshold_clouds(train, workers), bar.update)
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
