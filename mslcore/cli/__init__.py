"""The ``mslnet`` command line: detect, train, bench, eval, plus the subcommands of installed
packages (``serve``, ``worker``) found through the ``mslnet.commands`` entry-point group.

Imports stay lazy so ``mslnet --help`` answers fast; torch loads only when a model is needed.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from mslcore.config import OUTPUT_FORMATS

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT = 0, 1, 2


def _positive_int(text: str) -> int:
    value = int(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text}")
    return value


def _probability(text: str) -> float:
    value = float(text)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"expected a value in [0, 1], got {text}")
    return value


#: what a detection option's value may also read where None is allowed but not the default
NONE_WORDS = ("off", "none")


def _config_value(declared):
    """The argparse ``type`` of a ``DetectConfig`` option: its kind and bounds, and "off" for
    None where None is not the default (``--outlier-ratio off``)."""

    off = declared.optional and declared.default is not None

    def parse(text: str):
        if off and text.lower() in NONE_WORDS:
            return None
        try:
            value = declared.kind(text)
            declared.check(value)
        except ValueError:
            also = ", or 'off'" if off else ""
            raise argparse.ArgumentTypeError(
                f"expected {declared.kind.__name__} {declared.allowed}{also}, got {text!r}"
            ) from None
        return value

    return parse


def _config_help(declared) -> str:
    """An option's help: its ``Option.help`` and its default (and what 'off' does)."""
    text = f"{declared.help} (default: {declared.default_text}"
    if declared.optional and declared.default is not None:
        text += f"; off: {declared.none}"
    return (text + ")").replace("%", "%%")


def _add_config_options(p) -> None:
    """``mslnet detect``'s detection options: one for each ``DetectConfig`` field whose
    ``Option`` names ``cli`` flags, with its type, choices, bounds, default and help from there
    (``args.<field name>`` holds the value)."""
    from mslcore.config import OPTIONS

    group = p.add_argument_group(
        "detection options",
        "DetectConfig's fields; a job (POST /v1/jobs, see /docs) takes those it offers by the "
        "field's name: --target-points is target_points",
    )
    for declared in OPTIONS.values():
        if not declared.cli:
            continue
        settings = {"dest": declared.name, "default": declared.default}
        if declared.kind is bool:
            settings["action"] = argparse.BooleanOptionalAction
        elif declared.choices is not None:
            settings["choices"] = declared.choices
        else:
            settings["type"] = _config_value(declared)
            settings["metavar"] = declared.metavar
        group.add_argument(*declared.cli, help=_config_help(declared), **settings)


def _detect_config(args):
    """The ``DetectConfig`` of parsed ``detect`` arguments: each option by its field's name."""
    from mslcore.config import OPTIONS, DetectConfig

    return DetectConfig(**{name: getattr(args, name) for name, o in OPTIONS.items() if o.cli})


def _add_detect(sub) -> None:
    p = sub.add_parser(
        "detect",
        help="label the sharp-edge points of point clouds",
        description="Label every point of each input as sharp or not. Inputs: PLY, "
        "XYZ/TXT/CSV, NPY/NPZ, OBJ/OFF/STL meshes, LAS/LAZ, E57.",
    )
    p.add_argument("inputs", nargs="+", type=Path, metavar="IN")
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument(
        "-o", "--output", type=Path, help="output file (one input); its extension picks the format"
    )
    where.add_argument(
        "--out-dir", type=Path, help="folder for one output per input, named IN.<format>"
    )
    p.add_argument(
        "--format", choices=OUTPUT_FORMATS, help="output format (default: from -o, else ply)"
    )
    _add_config_options(p)
    p.add_argument(
        "--mesh-sampling",
        choices=("vertices", "surface"),
        default="vertices",
        help="for mesh inputs: take the vertices or sample the surface",
    )
    p.add_argument(
        "--curves",
        choices=("json", "obj", "dxf", "geojson"),
        help="also trace the sharp points into curves (lines, arcs, circles, polylines) and "
        "write them beside each output as <output stem>.curves.<format>",
    )
    p.add_argument("--ascii", action="store_true", help="write ascii PLY instead of binary")
    p.add_argument(
        "--viewer",
        choices=("cloudcompare", "meshlab"),
        help="also write sharpness under the name a viewer picks up (scalar_sharpness / quality)",
    )
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar or summary")
    p.set_defaults(func=_run_detect)


def _output_path(args, source: Path) -> Path:
    if args.output is not None:
        return args.output
    return args.out_dir / f"{source.stem}.{args.format or 'ply'}"


def _run_detect(args) -> int:
    from mslcore import io
    from mslcore.errors import InputError

    if args.output is not None and len(args.inputs) > 1:
        return _fail("-o takes one input; use --out-dir for several", EXIT_BAD_INPUT)
    try:
        config = _detect_config(args)
        from mslcore.model import load_model
        from mslcore.pipeline import detect_file

        model = load_model(config.model_path, config.device)
        model.require(config.band)  # a model without a thin head: one line, before any input
    except (ValueError, FileNotFoundError) as exc:
        return _fail(str(exc), EXIT_BAD_INPUT)
    if args.out_dir is not None:
        args.out_dir.mkdir(parents=True, exist_ok=True)
    status = EXIT_OK
    for source in args.inputs:
        target = _output_path(args, source)
        try:
            fmt = args.format or io.output_format_for(target)
            with _ProgressBar(source.name, disable=args.quiet) as bar:
                result = detect_file(
                    source,
                    target,
                    output_format=fmt,
                    config=config,
                    progress=bar.update,
                    model=model,
                    mesh_sampling=args.mesh_sampling,
                    ascii=args.ascii,
                    viewer=args.viewer,
                )
            curves_target = _write_curves(args.curves, target, result)
        except InputError as exc:
            _fail(f"{source}: {exc}", EXIT_BAD_INPUT)
            status = EXIT_BAD_INPUT
            continue
        except OSError as exc:  # e.g. the output folder does not exist or is read-only
            _fail(f"cannot write {target}: {exc.strerror or exc}", EXIT_BAD_INPUT)
            status = EXIT_BAD_INPUT
            continue
        if not args.quiet:
            total = sum(result.timings.values())
            print(
                f"{source} -> {target}: {result.n_sharp} of {result.n_points} points sharp "
                + (f"and {result.n_outliers} outliers " if result.n_outliers else "")
                + f"(threshold {result.threshold:.3f}, {total:.2f} s)"
                + (f"; {curves_target}" if curves_target else ""),
                file=sys.stderr,
            )
    return status


def _write_curves(fmt: str | None, target: Path, result) -> str:
    """Trace ``result``'s curves and write them beside ``target``; a summary ("" for none)."""
    if fmt is None:
        return ""
    from mslcore.curves import trace_curves
    from mslcore.curves_io import curves_path, write_curves

    curves = trace_curves(result.points, result)
    path = curves_path(target, fmt)
    write_curves(path, curves, format=fmt)
    result.timings["curves"] = curves.seconds
    return f"{len(curves)} curves, {len(curves.corners)} corners -> {path}"


class _ProgressBar:
    """A tqdm bar over pipeline stages, shown only when a cloud takes more than a moment."""

    def __init__(self, name: str, disable: bool) -> None:
        from tqdm import tqdm

        from mslcore.pipeline import OverallProgress

        self.name = name
        self.overall = OverallProgress()
        self.bar = tqdm(
            total=1000,
            desc=name,
            delay=0.7,
            disable=disable,
            file=sys.stderr,
            bar_format="{desc} {percentage:3.0f}%|{bar}| {elapsed}",
        )

    def update(self, stage: str, fraction: float) -> None:
        done = self.overall(stage, fraction)
        self.bar.n = int(done * 1000)
        self.bar.set_description_str(f"{self.name} [{stage:<14}]", refresh=False)
        self.bar.refresh()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.bar.close()


def _add_generation_options(p) -> None:
    """--workers and --quiet, for the commands that generate shapes."""
    p.add_argument("--workers", type=_positive_int, default=2, help="shape-generation processes")
    p.add_argument("-q", "--quiet", action="store_true")


def _add_train(sub) -> None:
    from mslcore.config import FEATURES, DetectConfig, TrainConfig

    train, detect = TrainConfig(), DetectConfig()  # the defaults live there, not here
    p = sub.add_parser(
        "train",
        help="train MSL-Net on generated CAD shapes",
        description="Generate labeled CAD shapes, train, choose the threshold on "
        "validation shapes and write a checkpoint plus its JSON model card.",
    )
    p.add_argument("-o", "--output", type=Path, default=Path("mslnet-model.pt"))
    p.add_argument(
        "--shapes",
        type=_positive_int,
        default=train.n_shapes,
        help=f"training shapes (default {train.n_shapes})",
    )
    p.add_argument("--epochs", type=_positive_int, default=train.max_epochs)
    p.add_argument(
        "--patience",
        type=_positive_int,
        default=train.patience,
        help="early-stopping patience, epochs",
    )
    p.add_argument(
        "--lr",
        type=float,
        default=train.learning_rate,
        help=f"Adam learning rate (default {train.learning_rate:g}; the paper's 1e-4)",
    )
    p.add_argument("--batch-size", type=_positive_int, default=train.batch_size)
    p.add_argument(
        "--hard-negatives",
        type=float,
        default=train.hard_negative_fraction,
        help="share of negatives 1-3 h from an edge",
    )
    p.add_argument(
        "--positives-per-shape",
        type=_positive_int,
        default=train.positives_per_shape,
        help="sharp samples per shape, at most (fewer per shape, more shapes: more variety)",
    )
    p.add_argument("--seed", type=int, default=train.seed)
    p.add_argument(
        "--samplings",
        default=",".join(train.samplings),
        help="generator samplings the shapes take in turn, comma list from uniform, blue, "
        f"nonuniform, scan (default {','.join(train.samplings)}; scan: simulated range scans)",
    )
    p.add_argument(
        "--validation-shapes",
        type=_positive_int,
        default=train.validation_shapes,
        help="whole validation clouds (separate seeds) for early stopping and calibration",
    )
    p.add_argument(
        "--threshold-shapes",
        type=_positive_int,
        default=train.threshold_shapes,
        help=f"whole validation clouds the thresholds are picked on (default {train.threshold_shapes})",
    )
    p.add_argument(
        "--hidden",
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
        help="a trained model (an ensemble) whose probabilities the network learns: distillation",
    )
    p.add_argument(
        "--teacher-mix",
        type=_probability,
        default=0.7,
        help="with --teacher: its share of each target, the label's is the rest (default 0.7)",
    )
    _add_generation_options(p)
    p.set_defaults(func=_run_train)


def _run_train(args) -> int:
    from mslcore.config import DetectConfig, TrainConfig
    from mslcore.training.train import check_samplings, load_teacher, train_model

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
            n_shapes=args.shapes,
            max_epochs=args.epochs,
            patience=args.patience,
            learning_rate=args.lr,
            batch_size=args.batch_size,
            hard_negative_fraction=args.hard_negatives,
            positives_per_shape=args.positives_per_shape,
            seed=args.seed,
            samplings=tuple(s.strip() for s in args.samplings.split(",") if s.strip()),
            validation_shapes=args.validation_shapes,
            threshold_shapes=args.threshold_shapes,
            hidden=tuple(int(h) for h in args.hidden.split(",")),
            teacher_mix=args.teacher_mix,
        )
        check_samplings(train.samplings)
        load_teacher(args.teacher, config)  # a missing or unfit teacher fails before the data
    except (ValueError, FileNotFoundError) as exc:
        return _fail(str(exc), EXIT_BAD_INPUT)
    card = train_model(
        args.output,
        config=config,
        train=train,
        workers=args.workers,
        quiet=args.quiet,
        cache_dir=args.cache,
        command=" ".join(["mslnet", *sys.argv[1:]]),
        teacher=args.teacher,
    )
    print(
        f"wrote {args.output} (threshold {card['threshold']}, validation mean F1 "
        f"{card['validation']['mean_f1_at_threshold']})",
        file=sys.stderr,
    )
    return EXIT_OK


def _add_threshold(sub) -> None:
    p = sub.add_parser(
        "threshold",
        help="re-pick a trained model's thresholds on validation shapes",
        description="Run a checkpoint on whole generated validation clouds (never test seeds), "
        "pick each band's threshold by mean per-cloud F1 (as mslnet eval scores a set) and "
        "write them into its card; the weights stay as they are.",
    )
    p.add_argument("model", type=Path, help="checkpoint to update in place (.pt)")
    p.add_argument(
        "--shapes",
        type=_positive_int,
        help="validation clouds (default: the card's threshold_shapes, else 160)",
    )
    _add_generation_options(p)
    p.set_defaults(func=_run_threshold)


def _run_threshold(args) -> int:
    from mslcore.training.train import rethreshold

    if not args.model.is_file():
        return _fail(f"model file not found: {args.model}", EXIT_BAD_INPUT)
    try:
        card = rethreshold(
            args.model,
            threshold_shapes=args.shapes,
            workers=args.workers,
            quiet=args.quiet,
            command=" ".join(["mslnet", *sys.argv[1:]]),
        )
    except ValueError as exc:
        return _fail(str(exc), EXIT_BAD_INPUT)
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


def _add_ensemble(sub) -> None:
    p = sub.add_parser(
        "ensemble",
        help="average trained models into one checkpoint",
        description="Combine models trained on the same features (other seeds: mslnet train "
        "--seed) into one checkpoint whose probability is the mean of theirs, and pick its "
        "thresholds on validation clouds none of them has seen.",
    )
    p.add_argument("models", type=Path, nargs="+", help="two checkpoints or more (.pt)")
    p.add_argument("-o", "--output", type=Path, required=True, help="the ensemble's checkpoint")
    p.add_argument(
        "--shapes", type=_positive_int, help="validation clouds for the thresholds (default 160)"
    )
    _add_generation_options(p)
    p.set_defaults(func=_run_ensemble)


def _run_ensemble(args) -> int:
    from mslcore.training.ensemble import combine

    try:
        card = combine(
            args.models,
            args.output,
            threshold_shapes=args.shapes,
            workers=args.workers,
            quiet=args.quiet,
            command=" ".join(["mslnet", *sys.argv[1:]]),
        )
    except (ValueError, OSError) as exc:  # a model that does not fit, a file missing or unwritable
        return _fail(str(exc), EXIT_BAD_INPUT)
    _report_thresholds(args.output, card)
    return EXIT_OK


def _add_bench(sub) -> None:
    p = sub.add_parser(
        "bench",
        help="time the pipeline from file to labeled file",
        description="Time detect end to end and per stage on generated clouds.",
    )
    p.add_argument(
        "--sizes", default="10000,25000,50000,100000", help="comma-separated point counts"
    )
    p.add_argument("--repeats", type=_positive_int, default=3)
    p.add_argument("--json", type=Path, help="also write the results here")
    p.set_defaults(func=_run_bench)


def _run_bench(args) -> int:
    from mslcore.evaluation.benchmark import format_table, run_speed_benchmark

    results = run_speed_benchmark([int(s) for s in args.sizes.split(",")], repeats=args.repeats)
    print(format_table(results))
    if args.json:
        import json

        args.json.write_text(json.dumps(results, indent=2) + "\n")
    return EXIT_OK


def _fail(message: str, code: int) -> int:
    print(f"mslnet: error: {message}", file=sys.stderr)
    return code


def _plugins(sub) -> None:
    """Subcommands contributed by other installed packages (the service and the worker)."""
    from importlib.metadata import entry_points

    for entry in entry_points(group="mslnet.commands"):
        try:
            entry.load()(sub)
        except ImportError:  # a plugin whose extra dependencies are missing stays out of the way
            continue


def build_parser() -> argparse.ArgumentParser:
    from mslcore import __version__

    parser = argparse.ArgumentParser(
        prog="mslnet", description="Sharp-feature detection for point clouds (MSL-Net)."
    )
    parser.add_argument("--version", action="version", version=f"mslnet {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_detect(sub)
    _add_train(sub)
    _add_threshold(sub)
    _add_ensemble(sub)
    _add_bench(sub)
    from mslcore.evaluation.evaluate import add_eval_command

    add_eval_command(sub)
    _plugins(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return _fail("interrupted", 130)
    except MemoryError:
        return _fail("out of memory; lower --target-points or split the cloud", EXIT_FAILED)
    except Exception as exc:  # the last line of defence: one line, never a traceback
        return _fail(f"unexpected {type(exc).__name__}: {exc}", EXIT_FAILED)
