"""``mslnet train``, ``mslnet threshold`` and ``mslnet ensemble``: make a model, re-pick its
thresholds, average models into one.

The training harness (``mslcore.training``) loads only when one of these commands runs.
"""

from __future__ import annotations

import sys
from pathlib import Path

from mslcore.cli.common import (
    EXIT_BAD_INPUT,
    EXIT_OK,
    add_command,
    add_generation_options,
    command_line,
    fail,
    missing_model,
    positive_float,
    positive_int,
    positive_ints,
    probability,
    unwritable,
)

#: the ``TrainConfig`` fields ``mslnet train`` sets one flag each: (flag, field, type, help);
#: the default is the field's (``%(default)s``)
TRAIN_OPTIONS = (
    ("--shapes", "n_shapes", positive_int, "training shapes (default %(default)s)"),
    ("--epochs", "max_epochs", positive_int, None),
    ("--patience", "patience", positive_int, "early-stopping patience, epochs"),
    (
        "--lr",
        "learning_rate",
        positive_float,
        "Adam learning rate (default %(default)g; the paper's 1e-4)",
    ),
    ("--batch-size", "batch_size", positive_int, None),
    (
        "--hard-negatives",
        "hard_negative_fraction",
        probability,
        "share of negatives 1-3 h from an edge",
    ),
    (
        "--positives-per-shape",
        "positives_per_shape",
        positive_int,
        "sharp samples per shape, at most (fewer per shape, more shapes: more variety)",
    ),
    ("--seed", "seed", int, None),
    (
        "--validation-shapes",
        "validation_shapes",
        positive_int,
        "whole validation clouds (separate seeds) for early stopping and calibration",
    ),
    (
        "--threshold-shapes",
        "threshold_shapes",
        positive_int,
        "whole validation clouds the thresholds are picked on (default %(default)s)",
    ),
    (
        "--teacher-mix",
        "teacher_mix",
        probability,
        "with --teacher: its share of each target, the label's is the rest (default %(default)s)",
    ),
)


def add_train(sub) -> None:
    """Register ``mslnet train``."""
    from mslcore.config import FEATURES, DetectConfig, TrainConfig

    train, detect = TrainConfig(), DetectConfig()  # the defaults live there, not here
    p = add_command(
        sub,
        "train",
        _run_train,
        summary="train MSL-Net on generated CAD shapes",
        description="Generate labeled CAD shapes, train, choose the threshold on "
        "validation shapes and write a checkpoint plus its JSON model card.",
    )
    p.add_argument("-o", "--output", type=Path, default=Path("mslnet-model.pt"))
    for flag, name, kind, text in TRAIN_OPTIONS:
        metavar = flag[2:].upper().replace("-", "_")  # as argparse names the flag itself
        p.add_argument(
            flag, dest=name, metavar=metavar, type=kind, default=getattr(train, name), help=text
        )
    p.add_argument(
        "--samplings",
        default=",".join(train.samplings),
        help="generator samplings the shapes take in turn, comma list from uniform, blue, "
        f"nonuniform, scan (default {','.join(train.samplings)}; scan: simulated range scans)",
    )
    p.add_argument(
        "--hidden",
        type=positive_ints,
        default=",".join(map(str, train.hidden)),
        help="widths of each channel's MLP layers",
    )
    p.add_argument("--cache", type=Path, help="keep computed training arrays here for reuse")
    p.add_argument("--normals", choices=("robust", "pca"), default="robust")
    p.add_argument("--neighbourhood", choices=("din", "knn"), default=detect.neighbourhood)
    p.add_argument("--serialization", choices=("distance", "value"), default=detect.serialization)
    p.add_argument(
        "--features",
        default=",".join(detect.features),
        help=f"comma list from {FEATURES}",
    )
    p.add_argument(
        "--scales",
        default=",".join(map(str, detect.scales)),
        help="neighbourhood sizes, comma separated",
    )
    p.add_argument(
        "--no-edge-fit",
        dest="edge_fit",
        action="store_false",
        help="leave out the two-plane fit inputs (for ablation)",
    )
    p.add_argument(
        "--teacher",
        type=Path,
        metavar="MODEL",
        help="a trained model (an ensemble) whose probabilities the network learns: distillation",
    )
    add_generation_options(p)


def _run_train(args) -> int:
    if missing := missing_model(args.teacher):
        return fail(missing, EXIT_BAD_INPUT)
    if why := unwritable(args.output):
        return fail(why, EXIT_BAD_INPUT)
    from mslcore.config import DetectConfig, TrainConfig
    from mslcore.training.samples import check_samplings
    from mslcore.training.train import load_teacher, train_model

    try:
        config = DetectConfig(
            normals=args.normals,
            neighbourhood=args.neighbourhood,
            serialization=args.serialization,
            features=tuple(f.strip() for f in args.features.split(",")),
            scales=tuple(int(s) for s in args.scales.split(",")),
            edge_fit=args.edge_fit,
        )
        train = TrainConfig(
            **{name: getattr(args, name) for _, name, _, _ in TRAIN_OPTIONS},
            samplings=tuple(s.strip() for s in args.samplings.split(",") if s.strip()),
            hidden=args.hidden,
        )
        check_samplings(train.samplings)
        load_teacher(args.teacher, config)  # a missing or unfit teacher fails before the data
    except (ValueError, FileNotFoundError) as exc:
        return fail(str(exc), EXIT_BAD_INPUT)
    card = train_model(
        args.output,
        config=config,
        train=train,
        workers=args.workers,
        quiet=args.quiet,
        cache_dir=args.cache,
        command=command_line(),
        teacher=args.teacher,
    )
    print(
        f"wrote {args.output} (threshold {card['threshold']}, validation mean F1 "
        f"{card['validation']['mean_f1_at_threshold']})",
        file=sys.stderr,
    )
    return EXIT_OK


def add_threshold(sub) -> None:
    """Register ``mslnet threshold``."""
    p = add_command(
        sub,
        "threshold",
        _run_threshold,
        summary="re-pick a trained model's thresholds on validation shapes",
        description="Run a checkpoint on whole generated validation clouds (never test seeds), "
        "pick each band's threshold by mean per-cloud F1 (as mslnet eval scores a set) and "
        "write them into its card; the weights stay as they are.",
    )
    p.add_argument("model", type=Path, help="checkpoint to update in place (.pt)")
    p.add_argument(
        "--shapes",
        type=positive_int,
        help="validation clouds (default: the card's threshold_shapes, else 160)",
    )
    add_generation_options(p)


def _run_threshold(args) -> int:
    if missing := missing_model(args.model):
        return fail(missing, EXIT_BAD_INPUT)
    if why := unwritable(args.model):  # its card is rewritten in place
        return fail(why, EXIT_BAD_INPUT)
    from mslcore.training.calibration import rethreshold

    try:
        card = rethreshold(
            args.model,
            threshold_shapes=args.shapes,
            workers=args.workers,
            quiet=args.quiet,
            command=command_line(),
        )
    except ValueError as exc:
        return fail(str(exc), EXIT_BAD_INPUT)
    _report_thresholds(args.model, card)
    return EXIT_OK


def _report_thresholds(path: Path, card: dict) -> None:
    thin = card.get("thin", {})
    print(
        f"wrote {path} (threshold {card['threshold']}, specks under "
        f"{card['min_feature_points']} points dropped"
        + (
            f"; thin {thin['threshold']}, under {thin['min_feature_points']}"
            if "min_feature_points" in thin
            else ""
        )
        + f"; validation mean F1 {card['validation']['mean_f1_at_threshold']})",
        file=sys.stderr,
    )


def add_ensemble(sub) -> None:
    """Register ``mslnet ensemble``."""
    p = add_command(
        sub,
        "ensemble",
        _run_ensemble,
        summary="average trained models into one checkpoint",
        description="Combine models trained on the same features (other seeds: mslnet train "
        "--seed) into one checkpoint whose probability is the mean of theirs, and pick its "
        "thresholds on validation clouds none of them has seen.",
    )
    p.add_argument("models", type=Path, nargs="+", help="two checkpoints or more (.pt)")
    p.add_argument("-o", "--output", type=Path, required=True, help="the ensemble's checkpoint")
    p.add_argument(
        "--shapes", type=positive_int, help="validation clouds for the thresholds (default 160)"
    )
    add_generation_options(p)


def _run_ensemble(args) -> int:
    if missing := missing_model(*args.models):
        return fail(missing, EXIT_BAD_INPUT)
    if why := unwritable(args.output):
        return fail(why, EXIT_BAD_INPUT)
    from mslcore.training.ensemble import combine

    try:
        card = combine(
            args.models,
            args.output,
            threshold_shapes=args.shapes,
            workers=args.workers,
            quiet=args.quiet,
            command=command_line(),
        )
    except (ValueError, OSError) as exc:  # a model that does not fit, a file missing or unwritable
        return fail(str(exc), EXIT_BAD_INPUT)
    _report_thresholds(args.output, card)
    return EXIT_OK
