"""Algorithm parameters: one frozen dataclass, recorded in every checkpoint.

Each ``DetectConfig`` field is declared once, with an ``Option`` that holds its help, its
allowed values and where it is offered: ``DetectConfig`` checks values against it, ``mslnet
detect`` builds its options from it (``cli``) and the service its job parameters (``api``).
Deployment settings (broker, storage, limits) live in ``worker/settings.py``, not here.
"""

from __future__ import annotations

import typing
from dataclasses import asdict, dataclass, field, fields, replace
from enum import StrEnum
from pathlib import Path


class NormalsMethod(StrEnum):
    """Where a detection's normals come from (``DetectConfig.normals``)."""

    AUTO = "auto"  # the input's normals when it has them (none of zero length), else robust
    ROBUST = "robust"  # estimated from the points, robust to the edge itself
    PCA = "pca"  # plain PCA over the neighbourhood
    INPUT = "input"  # the input's normals; an error when it has none


class OutputFormat(StrEnum):
    """Formats a detection can be written in (``io.write_detection``); las/laz need a LAS input."""

    PLY = "ply"
    JSON = "json"
    NPZ = "npz"
    LAS = "las"
    LAZ = "laz"


class CurveFormat(StrEnum):
    """Formats the traced curves are written in (``mslcore.curves_io``)."""

    JSON = "json"  # {"curves": [...], "corners": [...]}
    OBJ = "obj"  # v / l lines
    DXF = "dxf"  # 3-D polylines, through ezdxf
    GEOJSON = "geojson"  # LineString Z features


#: the registries' values as plain strings (argparse choices, pydantic literals)
NORMALS_METHODS = tuple(m.value for m in NormalsMethod)
OUTPUT_FORMATS = tuple(f.value for f in OutputFormat)
#: the media type each output format is sent as (and asked for by ``Accept``). PLY and NPZ have
#: no registered type: theirs are the ``x-`` names in use for them, not octet-stream, which
#: tells a client nothing of the format it asked for
OUTPUT_MEDIA_TYPES = {
    OutputFormat.PLY.value: "application/x-ply",
    OutputFormat.JSON.value: "application/json",
    OutputFormat.NPZ.value: "application/x-npz",
    OutputFormat.LAS.value: "application/vnd.las",
    OutputFormat.LAZ.value: "application/vnd.laszip",
}
CURVE_FORMATS = tuple(f.value for f in CurveFormat)
#: the media type each curves format is sent as (``GET /v1/jobs/{id}/curves``): the registered
#: ones (IANA: ``model/obj``, ``image/vnd.dxf``, RFC 7946's ``application/geo+json``), so a
#: browser or client knows an OBJ download for a model, not text to show
CURVE_MEDIA_TYPES = {
    CurveFormat.JSON.value: "application/json",
    CurveFormat.OBJ.value: "model/obj",
    CurveFormat.DXF.value: "image/vnd.dxf",
    CurveFormat.GEOJSON.value: "application/geo+json",
}
NEIGHBOURHOODS = ("din", "knn")
SERIALIZATIONS = ("distance", "value")
FEATURES = ("cnc", "distance", "level", "height", "cnc_smooth")
DEVICES = ("cpu", "cuda")
SMOOTH_NORMAL_K = 32  # neighbours of the PCA normals behind "cnc_smooth"
SPACING_K = 16  # neighbours of the local area estimate behind the spacing unit h
ROUGHNESS_MIN_POINTS = 5_000  # sparser clouds read roughness 0: there curvature reads as noise
FEATURE_VERSION = 3  # bumped whenever the same config would compute other descriptors
#: the shipped checkpoint (``mslcore.model`` loads it; named here, torch-free, for the processes
#: that read the file without loading it: a worker's main process keeps its bytes)
DEFAULT_MODEL = Path(__file__).with_name("weights") / "mslnet-default.pt"
BANDS = ("standard", "thin")
EDGE_FIT_CAP = 4.0  # edge-fit distances (in h) beyond this read as this: far from any edge
THIN_BAND = 0.5  # the "thin" output's band: within 0.5 h of a sharp curve (BENCHMARK's is 1.0 h)
#: a preview of a cloud more than this many times its size is made of a copy by cubes, in a
#: working set bounded by the tile size (``mslcore.thinning``; ``mslcore.memory`` counts it)
PREVIEW_THIN_RATIO = 32
#: the smallest preview (``DetectConfig.target_points``) that can be described: the shipped
#: model's largest neighbourhood is 96 points and a preview needs more than that, while its
#: simplification reaches its target only within about 10 % (``mslcore.simplify``; 110 kept
#: 103 of a 10k-point part): a third over 96 leaves that margin. A smaller preview was allowed
#: down to 16 and always refused later as too_few_points
PREVIEW_MIN_POINTS = 128
# Fields that change what the network sees: they always come from the model's checkpoint.
FEATURE_FIELDS = (
    "scales",
    "graph_k",
    "neighbourhood",
    "serialization",
    "features",
    "eigenvalues",
    "roughness",
    "edge_fit",
    "normal_k",
)


@dataclass(frozen=True)
class Option:
    """How one ``DetectConfig`` field is described, checked and offered (declared with ``option``).

    help : one sentence: what the field does, and why one would change it.
    none : what None means, for a field that takes None (required there: its type says so).
    choices, ge, gt, le : the values allowed; for a tuple field, each of its entries.
    cli : the ``mslnet detect`` flags that set it, the canonical one first; metavar : their
        value's name in ``--help``.
    api : whether a job sets it (a parameter of ``POST /v1/jobs``: ``worker.jobs.JobParameters``).
    name, default, kind, optional : read from the field itself (``OPTIONS``).
    """

    help: str
    none: str | None = None
    choices: tuple | None = None
    ge: float | None = None
    gt: float | None = None
    le: float | None = None
    cli: tuple[str, ...] = ()
    metavar: str | None = None
    api: bool = False
    name: str = ""
    default: typing.Any = None
    kind: type = object
    optional: bool = False

    @property
    def default_text(self) -> str:
        """The default as ``--help`` and ``/docs`` say it."""
        return self.none if self.default is None else str(self.default)

    @property
    def allowed(self) -> str:
        """The values allowed, in words: "one of ('a', 'b')", ">= 0 and <= 1", "any"."""
        parts = [f"one of {self.choices}"] if self.choices is not None else []
        for word, bound in ((">=", self.ge), (">", self.gt), ("<=", self.le)):
            if bound is not None:
                parts.append(f"{word} {bound:g}" if isinstance(bound, float) else f"{word} {bound}")
        return " and ".join(parts) or "any"

    def check(self, value) -> None:
        """Raise ValueError unless ``value`` is allowed (each entry, for a tuple field)."""
        if value is None:
            if self.optional:
                return
            raise ValueError(f"{self.name} must be set ({self.allowed}), got None")
        if self.kind is tuple and not value:
            raise ValueError(f"{self.name} must not be empty")
        for entry in value if self.kind is tuple else (value,):
            if (
                (self.choices is not None and entry not in self.choices)
                or (self.ge is not None and not entry >= self.ge)
                or (self.gt is not None and not entry > self.gt)
                or (self.le is not None and not entry <= self.le)
            ):
                allowed = self.allowed + (", or None" if self.optional else "")
                every = "each entry of " if self.kind is tuple else ""
                raise ValueError(f"{every}{self.name} must be {allowed}, got {value!r}")


def option(default, help: str, **declared):
    """A ``DetectConfig`` field with its ``Option`` (``help`` plus any ``Option`` field)."""
    return field(default=default, metadata={"option": Option(help, **declared)})


@dataclass(frozen=True)
class DetectConfig:
    """Everything that changes what ``detect`` computes.

    Each field's help, allowed values and exposure are its ``Option`` (``OPTIONS``), checked
    here; the fields in ``FEATURE_FIELDS`` always come from the model's checkpoint. A field
    with ``cli`` flags is an option of ``mslnet detect``; one with ``api=True`` a job parameter
    of the same name, which the worker hands on here by name. So a new option is one field
    here, plus the code that reads it (``tests/test_parameters.py`` checks every surface).
    """

    scales: tuple[int, ...] = option(
        (40, 64, 96),
        "neighbourhood sizes, one network channel each (the paper's 40/64/96)",
        ge=2,
    )
    graph_k: int = option(6, "neighbours per point in the Laplace graph (the paper's k = 6)", ge=2)
    target_points: int | None = option(
        None,
        "a quick, coarser answer: simplify a cloud of more points to about this many first "
        "(isotropic, blue noise) and give every point its nearest kept point's label; the edge "
        "band widens with the coarser spacing",
        none="full resolution, every point answered where it lies",
        ge=PREVIEW_MIN_POINTS,
        le=100_000_000,
        cli=("--preview", "--target-points"),
        metavar="N",
        api=True,
    )
    # Labels do not depend on it (``pipeline``). 1,000,000: a 1M-point cloud described whole
    # takes 8.6-8.8 s where two tiles took 13.3-14.1 s (no halo, plan or survey, and the outlier
    # test's k-NN serves the graph) and peaks at 1.3 GB; at 10M, tiles of 1M and of 500k took
    # the same time within the machine's swing (BENCHMARKS.md, "Whole up to 1M points"). The
    # service sets it per server.
    tile_points: int = option(
        1_000_000,
        "describe a cloud of more points in spatial tiles of at most this many (plus a halo), "
        "so memory follows the tile, not the cloud; labels do not depend on it",
        ge=1_000,
        cli=("--tile-points",),
        metavar="N",
    )
    normals: str = option(
        "auto",
        "normal estimation: auto (the input's normals when it has them, none of zero length, else "
        "robust), robust (patch selection, edge-preserving), pca, or input: the input's own, "
        "which it must have",
        choices=NORMALS_METHODS,
        cli=("--normals",),
        api=True,
    )
    normal_k: int = option(
        16, "neighbours of the PCA fit (and candidate patch centres of the robust method)"
    )
    neighbourhood: str = option(
        "din",
        "din (a wavefront over the Laplace graph) or knn (Euclidean, for ablation)",
        choices=NEIGHBOURHOODS,
    )
    serialization: str = option(
        "distance",
        "the order of a neighbourhood's entries: by distance to the centre or by value",
        choices=SERIALIZATIONS,
    )
    # "cnc" is |cos| of normals (the paper); "distance" to the centre and "height" (|offset along
    # the centre's normal|: the shape of the patch itself) in units of the spacing h; "level" the
    # wavefront index; "cnc_smooth" |cos| of PCA normals over SMOOTH_NORMAL_K neighbours, blurred
    # at edges but steadier under noise, so the network can weigh the two normal scales.
    features: tuple[str, ...] = option(
        ("cnc", "distance", "level", "height", "cnc_smooth"),
        "the per-neighbour channels, cnc first",
        choices=FEATURES,
    )
    eigenvalues: bool = option(
        True, "append each neighbourhood's normalised covariance eigenvalues to its channel"
    )
    # Roughness: a low percentile over the points of the smallest scale's
    # sqrt(lambda_0 / sum lambda), a scale-free noise level. Clouds under ROUGHNESS_MIN_POINTS read
    # 0: there curvature reads as noise (generated 1,024-point validation clouds: F1 0.63 with the
    # estimate, 0.72 with 0).
    roughness: bool = option(
        True,
        "append the cloud's roughness to every channel, so the network knows how far to trust "
        "the normals it reads",
    )
    # The fits (``edgefit.edge_fit``): distance to the fitted edge line in h, the planes' |cos|,
    # the fit residual; one on the chosen normals, one on the smooth PCA normals (SMOOTH_NORMAL_K).
    edge_fit: bool = option(
        True, "append each neighbourhood's two-plane fits to its channel: where an edge would run"
    )
    # "standard" is BENCHMARKS.md's rule; "thin" the convention of PCEDNet's labeled sets. Both are
    # heads of the same network.
    band: str = option(
        "standard",
        "which output labels the points: standard, within 1 h of a sharp curve (a band about "
        f"2 h wide), or thin, within {THIN_BAND} h: about one point wide, for one-point-wide "
        "labels such as PCEDNet's or for tracing curves",
        choices=BANDS,
        cli=("--band",),
        api=True,
    )
    threshold: float | None = option(
        None,
        "probability at or above which a point is sharp, for the chosen band",
        none="the model card's, for the band",
        ge=0.0,
        le=1.0,
        cli=("--threshold",),
        metavar="T",
        api=True,
    )
    # The probabilities are left as they are; the model card's value is picked on validation
    # clouds with its threshold.
    min_feature_points: int | None = option(
        None,
        "drop connected groups (over the Laplace graph) of fewer detections than this from the "
        "labels, since a sharp edge is a curve, not a speck; 0 keeps every detection",
        none="the model card's, for the band",
        ge=0,
        le=1_000_000,
        cli=("--min-feature-points",),
        metavar="N",
        api=True,
    )
    # ``mslcore.outliers``. 2.0: on generated validation parts with 0.5 % stray points it finds
    # 94-98 % of them and flags no surface point (BENCHMARKS.md, "Stray points").
    outlier_ratio: float | None = option(
        2.0,
        "flag stray points, whose distance to their 10th neighbour exceeds this many times the "
        "local spacing, as outliers before anything is described: never sharp, and left out of "
        "every other point's neighbourhood",
        none="every point kept",
        gt=1.0,
        le=1_000.0,
        cli=("--outlier-ratio",),
        metavar="R",
        api=True,
    )
    # ``mslcore.flatness``. On: one label of 4.3 million changed over the generated validation and
    # test sets (BENCHMARKS.md, "Flat points skip the network"); off: every point's probability
    # is the network's own.
    skip_flat: bool = option(
        True,
        "give probability 0 without the network to points whose largest neighbourhood "
        "surrounds them on one smooth patch (far from any edge; on smooth clouds most of the "
        "points), which the network scores near 0 anyway",
        cli=("--skip-flat",),
        api=True,
    )
    # ``mslcore.noise``: on, a cloud whose noise spans more than about 0.8 of its spacing (a
    # dense scan's range noise) is seen at the density where it does not (BENCHMARKS.md, "Noise
    # that spans spacings").
    coarsen_noisy: bool = option(
        True,
        "detect a cloud whose noise spans more than about 0.8 of its point spacing (a dense "
        "scan) on a coarser copy, where the noise is what the network was trained on, and give "
        "every point its nearest kept point's answer",
        cli=("--coarsen-noisy",),
        api=True,
    )
    device: str = option("cpu", "where the network runs", choices=DEVICES, cli=("--device",))
    seed: int = option(0, "the seed of everything random: the same seed, the same labels")
    model_path: str | None = option(
        None,
        "a checkpoint from `mslnet train` or `mslnet ensemble`",
        none="the shipped model",
        cli=("--model",),
        metavar="PATH",
    )

    def __post_init__(self) -> None:
        for name, declared in OPTIONS.items():
            declared.check(getattr(self, name))
        if self.features[0] != "cnc":
            raise ValueError(f"features must start with 'cnc', got {self.features}")

    @property
    def extra_width(self) -> int:
        """Per-scale network inputs after the neighbour channels: eigenvalue ratios, edge fit,
        roughness."""
        return 2 * bool(self.eigenvalues) + 6 * bool(self.edge_fit) + bool(self.roughness)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> DetectConfig:
        known = {k: v for k, v in data.items() if k in cls.__dataclass_fields__}
        for key in ("scales", "features"):
            if key in known:
                known[key] = tuple(known[key])
        return cls(**known)

    def with_(self, **changes) -> DetectConfig:
        return replace(self, **changes)

    def feature_differences(self, other: DetectConfig) -> list[str]:
        """The fields, of those that change what a network sees (and its normals), in which
        the two differ: networks that share descriptors must have none. Training clouds carry
        no normals, so "auto" there means "robust"."""
        differ = [f for f in FEATURE_FIELDS if getattr(self, f) != getattr(other, f)]
        trained = {"auto": "robust"}
        if trained.get(self.normals, self.normals) != trained.get(other.normals, other.normals):
            differ.append("normals")
        return differ


def _bind_options() -> dict[str, Option]:
    """Each ``DetectConfig`` field's ``Option``, completed from the field: its name, default,
    kind (int, float, str, bool, tuple) and whether it takes None."""
    hints = typing.get_type_hints(DetectConfig)
    bound = {}
    for spec in fields(DetectConfig):
        declared = spec.metadata.get("option")
        if declared is None:
            raise TypeError(f"DetectConfig.{spec.name} is declared without option(...)")
        args = typing.get_args(hints[spec.name])
        optional = type(None) in args
        hint = next(a for a in args if a is not type(None)) if optional else hints[spec.name]
        if optional and declared.none is None:
            raise TypeError(
                f"DetectConfig.{spec.name} takes None: its option must say what None means"
            )
        bound[spec.name] = replace(
            declared,
            name=spec.name,
            default=spec.default,
            kind=typing.get_origin(hint) or hint,
            optional=optional,
        )
    return bound


#: every ``DetectConfig`` field's ``Option``, in field order
OPTIONS: dict[str, Option] = _bind_options()


@dataclass(frozen=True)
class TrainConfig:
    """Hyper-parameters of ``mslnet train`` (Section IV-A: Adam, cross-entropy; our lr is 1e-3,
    not the paper's 1e-4: on our validation shapes it converges in a third of the epochs, as well)."""

    n_shapes: int = 240
    noise_levels: tuple[float, ...] = (0.0, 0.0, 0.0006, 0.0012, 0.002, 0.003)
    # the generator samplings (``mslcore.training.sampling.SAMPLINGS``) the shapes take in turn;
    # add "scan" for simulated scans (they keep their own range noise: noise_levels skip them)
    samplings: tuple[str, ...] = ("uniform", "blue", "nonuniform")
    positives_per_shape: int = 600  # sharp samples drawn per shape, at most
    negatives_per_positive: float = 1.5
    hard_negative_fraction: float = 0.3
    validation_shapes: int = 40
    threshold_shapes: int = 160  # whole validation clouds the thresholds are picked on
    learning_rate: float = 1e-3
    batch_size: int = 512
    max_epochs: int = 40
    patience: int = 10
    seed: int = 1
    hidden: tuple[int, ...] = (128, 64, 32)
    teacher_mix: float = 0.7  # with a teacher: the share of its probability in each target
