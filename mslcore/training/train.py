"""Training (Section IV-A): balanced samples from generated CAD shapes, Adam, cross-entropy,
optionally distilled from a teacher model.

Early stopping watches mean F1 over whole validation clouds (separate seeds); the shipped
threshold is then picked on more of them (``mslcore.training.calibration``), not on the balanced
samples, whose class ratio is not the real one.
"""

from __future__ import annotations

import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from mslcore import __version__
from mslcore.config import THIN_BAND, DetectConfig, TrainConfig
from mslcore.model import LoadedModel, MSLNet, load_model, save_model
from mslcore.training.calibration import (
    calibrate_logits,
    choose_threshold,
    pick_on_validation,
    threshold_provenance,
)
from mslcore.training.samples import (
    SIZES,
    check_samplings,
    column_stats,
    load_or_build,
    validation_seeds,
)
from mslcore.training.synthetic import TRAINING_SEEDS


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
    val_seeds = validation_seeds(train, n_val)
    data = load_or_build(cache_dir, config, train, train_seeds, val_seeds, workers, rng, quiet)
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
    mean, std = column_stats(x)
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
    chosen = pick_on_validation(LoadedModel(net, config, {}), train, workers=workers, quiet=quiet)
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
