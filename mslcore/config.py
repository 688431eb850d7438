"""Algorithm parameters: one frozen dataclass, recorded in every checkpoint.

Deployment settings (broker, storage, limits) live in ``worker/settings.py``, not here.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

NORMALS_METHODS = ("auto", "robust", "pca", "input")
NEIGHBOURHOODS = ("din", "knn")
SERIALIZATIONS = ("distance", "value")
FEATURES = ("cnc", "distance", "level", "height", "cnc_smooth")
SMOOTH_NORMAL_K = 32  # neighbours of the PCA normals behind "cnc_smooth"
SPACING_K = 16  # neighbours of the local area estimate behind the spacing unit h
ROUGHNESS_MIN_POINTS = 5_000  # sparser clouds read roughness 0: there curvature reads as noise
FEATURE_VERSION = 3  # bumped whenever the same config would compute other descriptors
BANDS = ("standard", "thin")
#: formats a detection can be written in (``io.write_detection``); las/laz need a LAS input
OUTPUT_FORMATS = ("ply", "json", "npz", "las", "laz")
EDGE_FIT_CAP = 4.0  # edge-fit distances (in h) beyond this read as this: far from any edge
THIN_BAND = 0.5  # the "thin" output's band: within 0.5 h of a sharp curve (BENCHMARK's is 1.0 h)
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
class DetectConfig:
    """Everything that changes what ``detect`` computes.

    scales : neighbourhood sizes, one network channel each (the paper's 40/64/96).
    graph_k : neighbours per point in the Laplace graph (the paper's k = 6).
    target_points : None (the default) labels the cloud at its own resolution: the network
        sees every point. A number asks for a quick preview: the cloud is first simplified
        (isotropic, blue noise) to about that many points, and every point takes its nearest
        kept point's answer; the edge band then widens with the coarser spacing.
    tile_points : clouds of more points are described in spatial tiles of at most this many
        points (plus a halo), so memory is set by the tile, not the cloud; labels do not
        depend on it (``pipeline``). 500,000: a 1M-point cloud in two tiles peaks at 1.7 GB,
        a 20M-point one at 3.5 GB (most of it the cloud's own arrays); smaller tiles cost more
        halo (BENCHMARKS.md, "Full resolution at scale").
    normals : "auto" (the input's normals when it has them, else robust), "robust" (patch
        selection, edge-preserving), "pca", or "input" (given normals, required).
    normal_k : neighbours of the PCA fit (and candidate patch centres of the robust method).
    neighbourhood : "din" (wavefront over the graph) or "knn" (Euclidean, for ablation).
    serialization : order of a neighbourhood's entries: by "distance" to the centre or by "value".
    features : per-neighbour channels: "cnc" (|cos| of normals, the paper), "distance"
        (to the centre, in units of the estimated spacing h), "level" (wavefront index), "height"
        (|offset along the centre's normal|, same unit: the shape of the patch itself),
        "cnc_smooth" (|cos| of PCA normals over SMOOTH_NORMAL_K neighbours: blurred at edges
        but steadier under noise, so the network can weigh the two normal scales).
    eigenvalues : append each neighbourhood's normalised covariance eigenvalues to its channel.
    roughness : append the cloud's roughness (a low percentile over its points of the smallest
        scale's sqrt(lambda_0 / sum lambda), a scale-free noise level) to every channel, so the
        network knows how far to trust the normals it reads. Clouds under
        ``ROUGHNESS_MIN_POINTS`` read 0: there curvature reads as noise (generated
        1,024-point validation clouds: F1 0.63 with the estimate, 0.72 with 0).
    edge_fit : append each neighbourhood's two-plane fits (``edgefit.edge_fit``: distance to
        the fitted edge line in h, the planes' |cos|, the fit residual), one on the chosen
        normals and one on the smooth PCA normals (SMOOTH_NORMAL_K), to its channel.
    band : which output labels the points: "standard" (within 1 h of a sharp curve, the
        BENCHMARK.md rule: a band about 2 h wide) or "thin" (within THIN_BAND h: about one point
        wide, the convention of PCEDNet's labeled sets); a second head of the same network.
    threshold : probability above which a point is sharp; None takes the model card's value
        for the band.
    outlier_ratio : stray points, whose distance to their 10th neighbour exceeds this many times
        the local spacing (``mslcore.outliers``), are flagged as outliers before anything is
        described: never sharp, and left out of every neighbour's neighbourhood. None keeps
        every point. 2.0: on generated validation parts with 0.5 % stray points it finds
        94-98 % of them and flags no surface point (BENCHMARKS.md, "Stray points").
    min_feature_points : detections in a connected group (over the Laplace graph) of fewer
        points than this are dropped from the labels: a sharp edge is a curve, not a speck
        (the probabilities are left as they are); 0 or 1 keeps every detection; None takes
        the model card's value for the band (picked on validation clouds with its threshold).
    """

    scales: tuple[int, ...] = (40, 64, 96)
    graph_k: int = 6
    target_points: int | None = None
    tile_points: int = 500_000
    normals: str = "auto"
    normal_k: int = 16
    neighbourhood: str = "din"
    serialization: str = "distance"
    features: tuple[str, ...] = ("cnc", "distance", "level", "height", "cnc_smooth")
    eigenvalues: bool = True
    roughness: bool = True
    edge_fit: bool = True
    band: str = "standard"
    threshold: float | None = None
    min_feature_points: int | None = None
    outlier_ratio: float | None = 2.0
    device: str = "cpu"
    seed: int = 0
    model_path: str | None = None

    def __post_init__(self) -> None:
        if not self.scales or any(s < 2 for s in self.scales):
            raise ValueError(f"scales must be neighbourhood sizes >= 2, got {self.scales}")
        if self.graph_k < 2:
            raise ValueError(f"graph_k must be >= 2, got {self.graph_k}")
        if self.target_points is not None and self.target_points < 16:
            raise ValueError(f"target_points must be >= 16 or None, got {self.target_points}")
        if self.tile_points < 1_000:
            raise ValueError(f"tile_points must be >= 1000, got {self.tile_points}")
        if self.normals not in NORMALS_METHODS:
            raise ValueError(f"normals must be one of {NORMALS_METHODS}, got {self.normals!r}")
        if self.neighbourhood not in NEIGHBOURHOODS:
            raise ValueError(
                f"neighbourhood must be one of {NEIGHBOURHOODS}, got {self.neighbourhood!r}"
            )
        if self.serialization not in SERIALIZATIONS:
            raise ValueError(
                f"serialization must be one of {SERIALIZATIONS}, got {self.serialization!r}"
            )
        bad = [f for f in self.features if f not in FEATURES]
        if not self.features or bad or self.features[0] != "cnc":
            raise ValueError(
                f"features must start with 'cnc' and be drawn from {FEATURES}, got {self.features}"
            )
        if self.band not in BANDS:
            raise ValueError(f"band must be one of {BANDS}, got {self.band!r}")
        if self.min_feature_points is not None and self.min_feature_points < 0:
            raise ValueError(f"min_feature_points must be >= 0, got {self.min_feature_points}")
        if self.threshold is not None and not 0.0 <= self.threshold <= 1.0:
            raise ValueError(f"threshold must lie in [0, 1], got {self.threshold}")
        if self.outlier_ratio is not None and not self.outlier_ratio > 1.0:
            raise ValueError(f"outlier_ratio must be > 1 or None, got {self.outlier_ratio}")
        if self.device not in ("cpu", "cuda"):
            raise ValueError(f"device must be 'cpu' or 'cuda', got {self.device!r}")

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


@dataclass(frozen=True)
class TrainConfig:
    """Hyper-parameters of ``mslnet train`` (Section IV-A: Adam, cross-entropy; our lr is 1e-3,
    not the paper's 1e-4: on our validation shapes it converges in a third of the epochs, as well)."""

    n_shapes: int = 240
    noise_levels: tuple[float, ...] = (0.0, 0.0, 0.0006, 0.0012, 0.002, 0.003)
    # the generator samplings (``mslcore.synthetic.SAMPLINGS``) the shapes take in turn; add
    # "scan" for simulated scans (they keep their own range noise: noise_levels skip them)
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
