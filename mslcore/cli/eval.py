"""``mslnet eval`` and ``mslnet bench``: the accuracy tables of BENCHMARKS.md, and the speed of
the pipeline from file to labeled file.

The evaluation harness (``mslcore.evaluation``) and the training one it draws its generated sets
from load only when one of these commands runs.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from collections.abc import Sequence
from pathlib import Path

from mslcore.cli.common import (
    EXIT_BAD_INPUT,
    EXIT_OK,
    add_command,
    command_line,
    fail,
    positive_int,
    positive_ints,
    unwritable,
)

QUICK_POINTS = 4_000
QUICK_SHAPES = 2
"""``--quick``: this many shapes per set, of this many points, and one baseline parameter."""

METHODS = ("mslnet", "mslnet-thin", "pca", "vcm", "peers")


def _names(text: str, allowed: Sequence[str], what: str) -> list[str]:
    names = [t.strip() for t in text.split(",") if t.strip()]
    if names == ["all"]:
        return list(allowed)
    bad = [n for n in names if n not in allowed]
    if bad or not names:
        raise argparse.ArgumentTypeError(
            f"unknown {what} {bad or text!r}; choose from {', '.join(allowed)}"
        )
    return names


def add_eval(sub) -> None:
    """Register ``mslnet eval`` on an argparse subparsers object."""
    p = add_command(
        sub,
        "eval",
        run_eval,
        summary="accuracy tables on the BENCHMARKS.md test sets",
        description="Score our model, the classical baselines (PCA surface variation, CGAL VCM) "
        "and the stored predictions of other methods on the generated test sets and the labeled "
        "real models; one table per set (Table II of the paper + F1, MCC, AUC), markdown + JSON, "
        "ROC curves and a reliability diagram.",
    )
    p.add_argument(
        "--sets",
        default=None,
        help="comma list or 'all' (default all; with --quick: clean). "
        "Generated: clean, noise012, noise020, noise030, sparse, nonuniform, scan (simulated "
        "multi-view range scans with stray points); real: pced-abc, "
        "pced-abc-noise, pced-shrec, abc00005, pienet1024, fandisk, fandisk-noisy",
    )
    p.add_argument(
        "--methods",
        default=",".join(METHODS),
        help=f"comma list from {', '.join(METHODS)} (mslnet-thin: the model's thin-band output, "
        "left out with a warning when it has none)",
    )
    p.add_argument(
        "--model",
        type=Path,
        help="checkpoint of the 'mslnet' and 'mslnet-thin' rows (default: the shipped model)",
    )
    p.add_argument(
        "--extra-model",
        action="append",
        default=[],
        metavar="NAME=PATH",
        help="another checkpoint as its own row (ablations); repeatable",
    )
    p.add_argument(
        "--shapes",
        type=positive_int,
        default=None,
        help="clouds per set (default: all; 100 per generated set; --quick: 2)",
    )
    p.add_argument(
        "--calibration-shapes",
        type=positive_int,
        default=None,
        help="validation clouds per baseline calibration (default 12; --quick: 2)",
    )
    p.add_argument(
        "--quick",
        action="store_true",
        help=f"{QUICK_SHAPES} small ({QUICK_POINTS}-point) shapes per set, one baseline "
        "parameter: for tests",
    )
    p.add_argument(
        "-o",
        "--output-dir",
        type=Path,
        default=Path("eval-results"),
        help="results.md, results.json, roc.png, reliability.png (and curves.json) go here",
    )
    p.add_argument(
        "--cache",
        type=Path,
        default=None,
        help="JSON file of baseline calibrations (default in the output dir)",
    )
    p.add_argument(
        "--data", type=Path, default=None, help="the shared data folder (default ../shared/data)"
    )
    p.add_argument("--workers", type=positive_int, default=1, help="shape-generation processes")
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    p.add_argument(
        "--curves",
        action="store_true",
        help="also trace the mslnet detections of the generated sets into curves and score them "
        "against the exact edges (distance, completeness, fragmentation, corners)",
    )
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar, no table on stdout")


def _write_json(path: Path, payload: dict) -> None:
    """Strict JSON (NaN as null) of a results file."""
    from mslcore.evaluation.report import json_ready

    _write_text(path, json.dumps(json_ready(payload), indent=1) + "\n")


def _write_text(path: Path, text: str) -> None:
    """A results file, whole or not at all (``write_atomically``): a run stopped mid-write
    leaves the last run's file, not half of this one's."""
    from mslcore.io import write_atomically

    data = text.encode()
    write_atomically(path, lambda stream: stream.write(data))


def _model_rows(args, model_path: str | None) -> dict:
    """The rows of our model(s), loaded once for every set: {name: Method}."""
    from mslcore.evaluation.methods import SharedDetection, model_method

    models = {}
    wanted = {"mslnet", "mslnet-thin"} & set(args.method_names)
    shared = SharedDetection(model_path, args.device) if wanted else None
    if "mslnet" in args.method_names:
        models["mslnet"] = model_method("mslnet", shared=shared)
    if "mslnet-thin" in args.method_names:
        if shared.model.has_thin:
            models["mslnet-thin"] = model_method("mslnet-thin", band="thin", shared=shared)
        else:  # a model without a thin head: the row is left out, and said so
            warnings.warn(
                "mslnet-thin skipped: the model has no thin-band output",
                RuntimeWarning,
                stacklevel=2,
            )
            args.method_names.remove("mslnet-thin")
    for name, path in args.extra:
        models[name] = model_method(name, path, device=args.device)
    return models


def _set_rows(args, condition: str, calibrator, models: dict) -> list:
    """The rows of one set: the models', then the baselines calibrated for its condition (once
    per condition; a baseline that cannot run is left out, and said so)."""
    from mslcore.evaluation.methods import baseline_method

    methods = list(models.values())
    for name in ("pca", "vcm"):
        if name in args.method_names:
            try:
                methods.append(baseline_method(name, condition, calibrator))
            except RuntimeError as exc:  # VCM without CGAL
                warnings.warn(f"{name} skipped: {exc}", RuntimeWarning, stacklevel=2)
                args.method_names.remove(name)
    return methods


def _curve_tables(args, sets, n_shapes, model_path, out: Path, started: str) -> str:
    """``--curves``: score traced curves on the generated sets; writes curves.json, answers the
    markdown table."""
    from mslcore.evaluation.curve_eval import curve_sets, format_curves_markdown
    from mslcore.evaluation.methods import SharedDetection

    shared = SharedDetection(model_path, args.device)
    tables = curve_sets(
        sets,
        model=shared.model,
        normals=shared.normals,
        device=args.device,
        n_shapes=n_shapes,
        n_points=QUICK_POINTS if args.quick else None,
        workers=args.workers,
    )
    _write_json(out / "curves.json", {"date": started, "command": command_line(), "sets": tables})
    return format_curves_markdown(tables)


def run_eval(args) -> int:
    """Run ``mslnet eval``; returns the exit status."""
    from mslcore.evaluation.evaluate import evaluate, summary
    from mslcore.evaluation.methods import Calibrator
    from mslcore.evaluation.report import format_markdown, plot_curves
    from mslcore.evaluation.sets import all_sets, calibration_condition, set_clouds
    from mslcore.training.synthetic import TEST_SETS

    try:
        sets = _names(args.sets or ("clean" if args.quick else "all"), all_sets(), "set")
        args.method_names = _names(args.methods, METHODS, "method")
        args.extra = [e.split("=", 1) for e in args.extra_model]
        if any(len(e) != 2 or not e[0] for e in args.extra):
            raise argparse.ArgumentTypeError("--extra-model takes NAME=PATH")
    except argparse.ArgumentTypeError as exc:
        print(f"mslnet eval: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if not args.no_plots:  # said now, not after the run's minutes (matplotlib: the eval extra)
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            return fail(
                "the ROC and reliability plots need matplotlib, which `pip install -e .` leaves "
                "out: pip install -e '.[eval]', or pass --no-plots",
                EXIT_BAD_INPUT,
            )
    n_shapes = args.shapes or (QUICK_SHAPES if args.quick else None)
    n_points = QUICK_POINTS if args.quick else None
    n_cal = args.calibration_shapes or (QUICK_SHAPES if args.quick else 12)
    out = args.output_dir
    for option, folder in (("-o", out), ("--cache", args.cache and args.cache.parent)):
        try:  # the calibration cache's folder is made as the output's is
            if folder:
                folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:  # a file of that name, a read-only parent, ...
            return fail(f"cannot create {option} {folder}: {exc.strerror or exc}", EXIT_BAD_INPUT)
    if args.cache and (why := unwritable(args.cache)):
        return fail(why, EXIT_BAD_INPUT)
    calibrator = Calibrator(
        args.cache or out / "calibration.json",
        n_shapes=n_cal,
        n_points=n_points,
        workers=args.workers,
        quick=args.quick,
    )
    model_path = str(args.model) if args.model else None
    try:
        models = _model_rows(args, model_path)
    except (FileNotFoundError, ValueError) as exc:
        print(f"mslnet eval: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT

    results, summaries = [], []
    started = time.strftime("%Y-%m-%d %H:%M")
    for set_name in sets:
        methods = _set_rows(args, calibration_condition(set_name), calibrator, models)
        total = None
        if set_name in TEST_SETS:
            total = min(
                n_shapes or len(TEST_SETS[set_name]["seeds"]), len(TEST_SETS[set_name]["seeds"])
            )
        try:
            clouds = set_clouds(
                set_name,
                n_shapes=n_shapes,
                n_points=n_points,
                workers=args.workers,
                data_root=args.data,
            )
            result = evaluate(
                set_name,
                clouds,
                methods,
                peers="peers" in args.method_names,
                progress=not args.quiet,
                total=total,
            )
        except FileNotFoundError as exc:
            warnings.warn(f"{set_name} skipped: {exc}", RuntimeWarning, stacklevel=2)
            continue
        results.append(result)
        summaries.append(summary(result))
        payload = {"date": started, "command": command_line(), "quick": args.quick}
        _write_json(out / "results.json", {**payload, "sets": summaries})
    header = f"## mslnet eval, {started}\n\n`{command_line()}`\n"
    markdown = format_markdown(summaries, header=header)
    if getattr(args, "curves", False):
        markdown += _curve_tables(args, sets, n_shapes, model_path, out, started)
    _write_text(out / "results.md", markdown)
    if results and not args.no_plots:
        plot_curves(results, out / "roc.png", out / "reliability.png")
    if not args.quiet:
        print(markdown)
    return EXIT_OK


def add_bench(sub) -> None:
    """Register ``mslnet bench``."""
    p = add_command(
        sub,
        "bench",
        _run_bench,
        summary="time the pipeline from file to labeled file",
        description="Time detect end to end and per stage on generated clouds.",
    )
    p.add_argument(
        "--sizes",
        type=positive_ints,
        default="10000,25000,50000,100000",
        help="comma-separated point counts",
    )
    p.add_argument("--repeats", type=positive_int, default=3)
    p.add_argument("--json", type=Path, help="also write the results here")


def _run_bench(args) -> int:
    from mslcore.config import DetectConfig
    from mslcore.evaluation.benchmark import format_table, run_speed_benchmark

    smallest = max(DetectConfig().scales) + 1  # the shipped model's largest neighbourhood
    if min(args.sizes) < smallest:
        return fail(f"--sizes: a cloud needs {smallest} points or more", EXIT_BAD_INPUT)
    if args.json and (why := unwritable(args.json)):
        return fail(why, EXIT_BAD_INPUT)
    results = run_speed_benchmark(list(args.sizes), repeats=args.repeats)
    print(format_table(results))
    if args.json:
        args.json.write_text(json.dumps(results, indent=2) + "\n")  # /dev/stdout too
    return EXIT_OK
