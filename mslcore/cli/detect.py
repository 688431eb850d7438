"""``mslnet detect``: label the sharp-edge points of point clouds, one output per input.

Its detection options are ``DetectConfig``'s fields (``mslcore.config.OPTIONS``), each with the
flags, type, bounds, default and help its ``Option`` declares. torch loads only when the command
runs, not when the parser is built.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from mslcore.cli.common import EXIT_BAD_INPUT, EXIT_OK, add_command, fail
from mslcore.config import OUTPUT_FORMATS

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


def detect_config(args):
    """The ``DetectConfig`` of parsed ``detect`` arguments: each option by its field's name."""
    from mslcore.config import OPTIONS, DetectConfig

    return DetectConfig(**{name: getattr(args, name) for name, o in OPTIONS.items() if o.cli})


def add_detect(sub) -> None:
    """Register ``mslnet detect``."""
    p = add_command(
        sub,
        "detect",
        _run_detect,
        summary="label the sharp-edge points of point clouds",
        description="Label every point of each input as sharp or not. Inputs: PLY, "
        "XYZ/TXT/CSV, NPY/NPZ, OBJ/OFF/STL meshes, LAS/LAZ, E57.",
    )
    add_outputs(p)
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
    p.add_argument(
        "--max-points",
        type=int,
        metavar="N",
        help="read clouds of up to N points (default 100,000,000); memory grows by about 38 MB "
        "per million points past one tile (PLY, LAS/LAZ; 50 MB for E57, text): 5.1 GiB at 100M",
    )
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar or summary")


def path_argument(text: str) -> Path:
    """A path argument; an empty one is refused as such: ``Path("")`` is ``.``, so ``-o ""``
    was tried as a file named ``.`` ("cannot write .: Device or resource busy")."""
    if not text:
        raise argparse.ArgumentTypeError("the path is empty")
    return Path(text)


def add_outputs(parser) -> None:
    """The inputs and where their outputs go (``-o`` or ``--out-dir``, ``--format``), as
    ``mslnet detect`` and ``mslnet submit`` take them (``output_path``, ``output_refusal``)."""
    parser.add_argument("inputs", nargs="+", type=path_argument, metavar="IN")
    where = parser.add_mutually_exclusive_group(required=True)
    where.add_argument(
        "-o",
        "--output",
        type=path_argument,
        help="output file (one input); its extension picks the format",
    )
    where.add_argument(
        "--out-dir", type=path_argument, help="folder for one output per input, named IN.<format>"
    )
    parser.add_argument(
        "--format", choices=OUTPUT_FORMATS, help="output format (default: from -o, else ply)"
    )


def output_path(args, source: Path) -> Path:
    """``-o``, or ``--out-dir``'s ``DIR/<stem>.<format>``. A COPC input's stem drops its
    ``.copc`` (``scan.copc.laz`` gives ``DIR/scan.laz``): the labeled file is a plain LAS/LAZ,
    and QGIS and PDAL take a ``.copc.laz`` for a COPC file by its name."""
    if args.output is not None:
        return args.output
    stem = source.stem
    if stem.lower().endswith(".copc"):
        stem = stem[: -len(".copc")]
    return args.out_dir / f"{stem}.{args.format or 'ply'}"


def _same_file(output: Path, source: Path) -> bool:
    """Whether writing ``output`` would replace ``source`` (the same path, or a link to it)."""
    try:
        return output.exists() and source.exists() and output.samefile(source)
    except OSError:
        return False


def _written(args, source: Path) -> list[Path]:
    """The files ``detect`` writes for ``source``: its output, and with ``--curves`` its curves
    file beside it."""
    target = output_path(args, source)
    if args.curves is None:
        return [target]
    from mslcore.curves_io import curves_path

    return [target, curves_path(target, args.curves)]


def _out_dir_clash(args) -> str:
    """Why ``--out-dir`` cannot take these inputs ("" when it can): two inputs that would be
    written to one file (``a.xyz`` and ``b/a.npy`` are both ``DIR/a.ply``; with ``--curves
    json --format json``, ``a.curves.xyz``'s output is ``a.xyz``'s curves file), or an output
    that is its own input (``a.ply --out-dir .``); either would be overwritten silently."""
    seen: dict[Path, Path] = {}
    inputs = {source.resolve() for source in args.inputs}
    for source in args.inputs:
        for shown in _written(args, source):
            target = shown.resolve()
            if target in inputs:
                return f"{source}: its output {shown} is an input; pick another --out-dir"
            if target in seen:
                return (
                    f"{seen[target]} and {source} would both be written to {shown}; rename one "
                    "or run them apart"
                )
            seen[target] = source
    return ""


def output_refusal(args) -> str:
    """Why these ``-o`` / ``--out-dir`` outputs would lose a file ("" when none would): ``-o``
    with several inputs, an output or curves file that is its input, or ``_out_dir_clash``.
    ``args``: ``inputs``, ``output``, ``out_dir``, ``format`` and ``curves``, as ``mslnet detect``
    and ``mslnet submit`` take them."""
    if args.output is not None and len(args.inputs) > 1:
        return "-o takes one input; use --out-dir for several"
    if args.output is not None:
        for target in _written(args, args.inputs[0]):
            if _same_file(target, args.inputs[0]):
                what = "-o " if target == args.output else "the curves file "
                return f"{what}{target} is the input itself; it would be replaced: pick another -o"
    return _out_dir_clash(args) if args.out_dir is not None else ""


def _run_detect(args) -> int:
    from mslcore import io
    from mslcore.errors import InputError

    if refusal := output_refusal(args):
        return fail(refusal, EXIT_BAD_INPUT)
    try:
        if args.max_points is not None:
            io.set_max_points(args.max_points)
        config = detect_config(args)
    except ValueError as exc:
        return fail(str(exc), EXIT_BAD_INPUT)
    status, sources = EXIT_OK, []
    for source in args.inputs:  # what headers show is said at once, before torch loads
        try:
            if args.mesh_sampling == "vertices":  # as detect_file checks them
                io.inspect_cloud(source)
        except InputError as exc:
            fail(f"{source}: {exc}", EXIT_BAD_INPUT)
            status = EXIT_BAD_INPUT
            continue
        sources.append(source)
    if not sources:
        return status
    if args.out_dir is not None:
        try:
            args.out_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:  # a file of that name, a read-only parent, ...
            return fail(
                f"cannot create --out-dir {args.out_dir}: {exc.strerror or exc}", EXIT_BAD_INPUT
            )
    try:
        from mslcore.model import load_model
        from mslcore.pipeline import detect_file

        model = load_model(config.model_path, config.device)
        model.require(config.band)  # a model without a thin head: one line, before any read
    except (ValueError, FileNotFoundError) as exc:
        return fail(str(exc), EXIT_BAD_INPUT)
    for source in sources:
        target = output_path(args, source)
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
        except _CurvesNotWritten as exc:  # the output is whole; its curves file is what failed
            fail(str(exc), EXIT_BAD_INPUT)
            status = EXIT_BAD_INPUT
            continue
        except InputError as exc:
            fail(f"{source}: {exc}", EXIT_BAD_INPUT)
            status = EXIT_BAD_INPUT
            continue
        except OSError as exc:  # e.g. the output folder does not exist or is read-only
            fail(f"cannot write {target}: {exc.strerror or exc}", EXIT_BAD_INPUT)
            status = EXIT_BAD_INPUT
            continue
        if not args.quiet:
            total = sum(result.timings.values())
            print(
                f"{source} -> {target}: {result.n_sharp} of {result.n_points} points sharp "
                + (f"and {result.n_outliers} outliers " if result.n_outliers else "")
                + (f"({result.n_copies} exact copies, answered alike) " if result.n_copies else "")
                + f"(threshold {result.threshold:.3f}, {total:.2f} s)"
                + _coarsened(result)
                + (f"; {curves_target}" if curves_target else ""),
                file=sys.stderr,
            )
    return status


def _coarsened(result) -> str:
    """The note on a cloud seen coarser for its noise ("" for one seen as it is)."""
    if result.noise is None:
        return ""
    return (
        f"; it is noisier than its spacing allows (roughness {result.noise.roughness:.2f}), "
        f"so it was seen {result.noise.factor} times coarser, at {result.network_points} points "
        "(--no-coarsen-noisy for every point as it lies)"
    )


class _CurvesNotWritten(Exception):
    """The curves file could not be written (its output was): named apart, since "cannot write
    <output>" would send the user to look at a file that is whole."""


def _write_curves(fmt: str | None, target: Path, result) -> str:
    """Trace ``result``'s curves and write them beside ``target``; a summary ("" for none).

    Raises ``_CurvesNotWritten`` (one line naming the curves file) when writing them fails.
    """
    if fmt is None:
        return ""
    from mslcore.curves import trace_curves
    from mslcore.curves_io import curves_path, write_curves

    curves = trace_curves(result.points, result)
    path = curves_path(target, fmt)
    try:
        write_curves(path, curves, format=fmt)
    except OSError as exc:
        raise _CurvesNotWritten(
            f"cannot write the curves {path}: {exc.strerror or exc} ({target} is written)"
        ) from exc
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
