"""``mslnet eval``: the accuracy tables of BENCHMARK.md, one per test set, a row per method.

Sets: the generated ones (``mslcore.training.synthetic.TEST_SETS``, fixed seeds) and the labeled real
models of ``../shared/data`` (``mslcore.evaluation.datasets``). Methods: our model(s) at the model card's
threshold (``mslnet-thin``: the thin-band output, when the model has one), PCA surface variation
and CGAL's VCM (parameter and threshold calibrated on the generator's *validation* seeds, never
on a test set), and the stored predictions of other methods where a set has them, all scored by
``mslcore.evaluation.metrics.cloud_metrics`` on the same points.

Columns follow the paper's Table II (D_P, D_G, D_mean, Accuracy, Precision, Recall, FPR) plus F1,
MCC and AUC, each the mean over the clouds of a set. Precision is TP/(TP+FP), what the paper's
Eq. 14 calls "Recall"; Recall here is TP/(TP+FN).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

from mslcore.evaluation.metrics import cloud_metrics

__all__ = [
    "COLUMNS",
    "EvalCloud",
    "Method",
    "add_eval_command",
    "aggregate",
    "evaluate",
    "format_markdown",
    "reliability_curve",
    "roc_curve",
]

COLUMNS = ("D_P", "D_G", "D_mean", "accuracy", "precision", "recall", "FPR", "F1", "MCC", "AUC")
"""Table columns, in order: Table II of the paper, then F1, MCC, AUC."""

HEADERS = {"accuracy": "Accuracy", "precision": "Precision", "recall": "Recall"}
QUICK_POINTS = 4_000
QUICK_SHAPES = 2
CALIBRATION_OFFSET = 50_000
"""Baseline calibration uses validation seeds from ``VALIDATION_SEEDS.start + CALIBRATION_OFFSET``
on, clear of the ranges training uses for its own validation."""
CURVE_POINTS_PER_CLOUD = 5_000
PCA_K = (8, 12, 16, 24, 32)
# (convolution radius r, offset radius R) in units of the nominal spacing; a coarse scan on
# validation seeds put the optimum near r = 1-2 h, R = 3-4 h (clean) and r = R = 2 h (noise030)
VCM_RADII = ((1.5, 3.0), (1.0, 4.0), (2.0, 4.0), (3.0, 6.0))


class EvalCloud(NamedTuple):
    """A cloud to score: name, points (n, 3), labels (n,) bool, peers {method: (n,) scores}."""

    name: str
    points: np.ndarray
    labels: np.ndarray
    peers: dict


@dataclass
class Method:
    """A row of the tables: ``score(points) -> (n,) scores`` and the threshold that labels them.

    ``probabilistic`` marks scores that are probabilities (they get a reliability curve).
    """

    name: str
    score: Callable[[np.ndarray], np.ndarray]
    threshold: float
    probabilistic: bool = False
    note: str = ""
    label: Callable[[np.ndarray], np.ndarray] | None = None  # labels, when not score >= threshold


@dataclass
class SetResult:
    """Per-cloud metrics of every method on one set, and subsamples for the curves."""

    name: str
    clouds: list[str] = field(default_factory=list)
    metrics: dict[str, list[dict]] = field(default_factory=dict)
    thresholds: dict[str, float] = field(default_factory=dict)
    notes: dict[str, str] = field(default_factory=dict)
    curve_scores: dict[str, list[np.ndarray]] = field(default_factory=dict)
    curve_labels: dict[str, list[np.ndarray]] = field(default_factory=dict)
    probabilistic: set = field(default_factory=set)
    seconds: float = 0.0


# --------------------------------------------------------------------------- curves


def roc_curve(labels: np.ndarray, scores: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """ROC points (FPR, TPR) at every distinct score, from (0, 0) to (1, 1).

    Parameters
    ----------
    labels : (n,) bool
    scores : (n,) float, higher = more likely sharp

    Returns
    -------
    fpr, tpr : (m,) float64
    """
    labels, scores = np.asarray(labels, bool), np.asarray(scores, dtype=np.float64)
    if labels.shape != scores.shape or labels.ndim != 1:
        raise ValueError(
            f"labels and scores must be equal-length vectors, got {labels.shape}, {scores.shape}"
        )
    order = np.argsort(-scores, kind="stable")
    s, y = scores[order], labels[order]
    last = np.r_[np.flatnonzero(np.diff(s)), len(s) - 1]  # last index of each distinct score
    tp = np.cumsum(y)[last]
    fp = (last + 1) - tp
    n_pos, n_neg = max(int(y.sum()), 1), max(int((~y).sum()), 1)
    return np.r_[0.0, fp / n_neg], np.r_[0.0, tp / n_pos]


def reliability_curve(
    labels: np.ndarray, probabilities: np.ndarray, *, bins: int = 10
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Reliability diagram data: per probability bin, the mean prediction and the sharp fraction.

    Parameters
    ----------
    labels : (n,) bool
    probabilities : (n,) float in [0, 1]
    bins : int
        Equal-width bins over [0, 1].

    Returns
    -------
    mean_probability, observed_fraction, counts : (bins,) arrays (NaN in empty bins)
    ece : float, expected calibration error (count-weighted mean |observed - predicted|).
    """
    labels = np.asarray(labels, bool)
    p = np.clip(np.asarray(probabilities, dtype=np.float64), 0.0, 1.0)
    which = np.minimum((p * bins).astype(np.int64), bins - 1)
    counts = np.bincount(which, minlength=bins).astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_p = np.bincount(which, weights=p, minlength=bins) / counts
        observed = np.bincount(which, weights=labels.astype(np.float64), minlength=bins) / counts
    filled = counts > 0
    ece = float(
        np.sum(counts[filled] * np.abs(observed[filled] - mean_p[filled])) / max(counts.sum(), 1)
    )
    return mean_p, observed, counts, ece


# --------------------------------------------------------------------------- sets


def synthetic_clouds(
    name: str, *, n_shapes: int | None, n_points: int | None = None, workers: int = 1
) -> Iterator[EvalCloud]:
    """A generated test set (``TEST_SETS[name]``); ``n_points`` overrides its size (``--quick``)."""
    from mslcore.training.synthetic import TEST_SETS

    spec = TEST_SETS[name]
    for cloud in _spec_clouds(spec, list(spec["seeds"])[:n_shapes], n_points, workers):
        yield EvalCloud(cloud.name, cloud.points, cloud.labels, {})


def _spec_clouds(spec: dict, seeds, n_points: int | None, workers: int):
    """Generated clouds of a ``TEST_SETS`` spec on the given seeds (a failed shape is skipped)."""
    from mslcore.training.synthetic import generate_clouds

    return generate_clouds(
        seeds,
        n_points=n_points or spec["n_points"],
        sampling=spec["sampling"],
        noise=spec["noise"],
        workers=workers,
        skip_failed=True,
    )


def validation_clouds(
    condition: str, *, n_shapes: int, n_points: int | None = None, workers: int = 1
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Calibration clouds: the generator spec of a test set on validation seeds (never test seeds).

    ``condition`` is a ``TEST_SETS`` name, or ``"mixed"``: the clean, noise012, sparse and
    nonuniform specs in turn (for the real sets, whose conditions are unknown).
    """
    from mslcore.training.synthetic import TEST_SETS, VALIDATION_SEEDS

    names = ("clean", "noise012", "sparse", "nonuniform") if condition == "mixed" else (condition,)
    start = VALIDATION_SEEDS.start + CALIBRATION_OFFSET
    clouds = []
    for i, name in enumerate(names):
        spec = TEST_SETS[name]
        count = max(1, -(-n_shapes // len(names)))
        seeds = range(start + 1_000 * i, start + 1_000 * i + count)
        clouds += [
            (cloud.points, cloud.labels) for cloud in _spec_clouds(spec, seeds, n_points, workers)
        ]
    return clouds


def set_clouds(
    name: str,
    *,
    n_shapes: int | None,
    quick: bool,
    workers: int = 1,
    data_root: str | Path | None = None,
) -> Iterator[EvalCloud]:
    """The clouds of a generated or real set."""
    from mslcore.evaluation.datasets import real_set
    from mslcore.training.synthetic import TEST_SETS

    if name in TEST_SETS:
        yield from synthetic_clouds(
            name, n_shapes=n_shapes, n_points=QUICK_POINTS if quick else None, workers=workers
        )
        return
    for cloud in real_set(name, root=data_root, limit=n_shapes):
        yield EvalCloud(*cloud)


def calibration_condition(set_name: str) -> str:
    """The generator condition whose validation seeds calibrate the baselines for a set."""
    from mslcore.training.synthetic import TEST_SETS

    return set_name if set_name in TEST_SETS else "mixed"


# --------------------------------------------------------------------------- methods


class SharedDetection:
    """One detection per cloud for all of a model's rows: the standard and thin outputs are
    heads of one network, so ``detect_bands`` scores both in one pass; the last cloud's
    probabilities are kept until a different points array comes."""

    def __init__(self, path: str | None = None, device: str = "cpu") -> None:
        from mslcore.model import load_model

        self.model = load_model(path, device)
        normals = self.model.config.normals
        self.normals = normals if normals in ("robust", "pca") else "robust"
        self.device = device
        self._points, self._bands = None, None

    def __call__(self, points: np.ndarray, band: str) -> np.ndarray:
        return self.scores(points).probability[band]

    def labels(self, points: np.ndarray, band: str) -> np.ndarray:
        """The band's labels at the card's threshold, as ``detect`` gives them."""
        return self.scores(points).labels(band, self.model.threshold_for(band))

    def scores(self, points: np.ndarray):
        from mslcore.config import DetectConfig
        from mslcore.pipeline import detect_bands

        if points is not self._points:
            config = DetectConfig(normals=self.normals, device=self.device)
            self._bands = detect_bands(points, config=config, model=self.model)
            self._points = points
        return self._bands


def model_method(
    name: str,
    path: str | None = None,
    *,
    device: str = "cpu",
    band: str = "standard",
    shared: SharedDetection | None = None,
) -> Method:
    """Our network at its model card's threshold (xyz only: it estimates its own normals).

    band : the output scored ("thin": the thin-band head; ValueError when the model has none).
    shared : the model's ``SharedDetection``, when several of its bands are rows.
    """
    from mslcore.config import THIN_BAND

    shared = shared or SharedDetection(path, device)
    model = shared.model
    model.require(band)

    def score(points: np.ndarray) -> np.ndarray:
        return shared(points, band)

    card = model.card
    note = f"{card.get('name', 'model')} {card.get('version', '')}, normals {shared.normals}"
    note = note.strip()
    if len(model.nets) > 1:
        note += f", mean of {len(model.nets)} networks"
    if band == "thin":
        note += f", thin band ({THIN_BAND:g} h)"

    def label(points: np.ndarray) -> np.ndarray:
        return shared.labels(points, band)

    return Method(
        name, score, model.threshold_for(band), probabilistic=True, note=note, label=label
    )


class Calibrator:
    """Calibrates baselines per condition once, caching the choices in a JSON file."""

    def __init__(
        self, cache: Path | None, *, n_shapes: int, n_points: int | None, workers: int, quick: bool
    ) -> None:
        self.cache, self.n_shapes, self.n_points = cache, n_shapes, n_points
        self.workers, self.quick = workers, quick
        self._clouds: dict[str, list] = {}
        self._stored = json.loads(cache.read_text()) if cache and cache.is_file() else {}

    def clouds(self, condition: str) -> list:
        if condition not in self._clouds:
            self._clouds[condition] = validation_clouds(
                condition, n_shapes=self.n_shapes, n_points=self.n_points, workers=self.workers
            )
        return self._clouds[condition]

    def choose(self, method: str, condition: str, score, parameters) -> dict:
        from mslcore.evaluation.baselines import calibrate

        key = f"{method}|{condition}|{self.n_shapes}|{self.n_points or 'full'}|{list(parameters)}"
        if key not in self._stored:
            cal = calibrate(score, parameters, self.clouds(condition))
            self._stored[key] = cal._asdict()
            if self.cache:
                self.cache.parent.mkdir(parents=True, exist_ok=True)
                self.cache.write_text(json.dumps(self._stored, indent=1) + "\n")
        return self._stored[key]


def baseline_method(name: str, condition: str, calibrator: Calibrator) -> Method:
    """PCA surface variation (``"pca"``) or CGAL VCM (``"vcm"``), calibrated for a condition."""
    from mslcore.evaluation import baselines

    if name == "pca":
        grid = PCA_K[2:3] if calibrator.quick else PCA_K

        def raw(points, k):
            return baselines.surface_variation(points, k=int(k))

        def describe(k):
            return f"k={k:g}"
    elif name == "vcm":
        tool = baselines.build_vcm_tool()
        grid = VCM_RADII[:1] if calibrator.quick else VCM_RADII

        def raw(points, radii):
            return baselines.vcm_scores(points, radius=radii[0], offset=radii[1], tool=tool)

        def describe(radii):
            return f"r={radii[0]:g} h, R={radii[1]:g} h"
    else:
        raise ValueError(f"unknown baseline {name!r}")
    cal = calibrator.choose(name, condition, raw, grid)
    parameter = cal["parameter"]
    note = (
        f"{describe(parameter)}; parameters and threshold chosen on {cal['n_clouds']} validation "
        f"clouds ({condition}; validation F1 {cal['f1']:.3f})"
    )
    return Method(name, lambda points: raw(points, parameter), cal["threshold"], note=note)


# --------------------------------------------------------------------------- evaluation


def _record(
    result: SetResult,
    method: str,
    cloud: EvalCloud,
    scores: np.ndarray,
    threshold: float,
    rng: np.random.Generator,
    predicted: np.ndarray | None = None,
) -> None:
    scores = np.asarray(scores, dtype=np.float64)
    metrics = cloud_metrics(cloud.points, cloud.labels, scores, threshold, predicted)
    result.metrics.setdefault(method, []).append({"cloud": cloud.name, **metrics})
    result.thresholds[method] = float(threshold)
    pick = np.arange(len(scores))
    if len(pick) > CURVE_POINTS_PER_CLOUD:
        pick = rng.choice(len(scores), CURVE_POINTS_PER_CLOUD, replace=False)
    result.curve_scores.setdefault(method, []).append(scores[pick].astype(np.float32))
    result.curve_labels.setdefault(method, []).append(cloud.labels[pick])


def evaluate(
    set_name: str,
    clouds: Iterator[EvalCloud],
    methods: Sequence[Method],
    *,
    peers: bool = True,
    progress: bool = True,
    total: int | None = None,
) -> SetResult:
    """Score every method (and the stored peer predictions) on every cloud of a set.

    Parameters
    ----------
    set_name : str
    clouds : iterable of EvalCloud
    methods : the rows to compute
    peers : also score the clouds' stored predictions (rows ``peer:<method>``, threshold 0.5)
    progress : show a tqdm bar
    total : number of clouds, for the bar

    Returns
    -------
    SetResult
    """
    from tqdm import tqdm

    result = SetResult(set_name)
    rng = np.random.default_rng(0)
    start = time.perf_counter()
    for cloud in tqdm(
        clouds, desc=set_name, total=total, unit="cloud", disable=not progress, file=sys.stderr
    ):
        result.clouds.append(cloud.name)
        for method in methods:
            scores = method.score(cloud.points)
            predicted = None if method.label is None else method.label(cloud.points)
            _record(result, method.name, cloud, scores, method.threshold, rng, predicted)
            result.notes[method.name] = method.note
            if method.probabilistic:
                result.probabilistic.add(method.name)
        if peers:
            for peer, scores in cloud.peers.items():
                _record(result, f"peer:{peer}", cloud, scores, 0.5, rng)
    result.seconds = time.perf_counter() - start
    return result


def aggregate(per_cloud: list[dict]) -> dict:
    """Mean of every column over the clouds (NaN-aware), plus ``n_clouds``."""
    row = {}
    for column in COLUMNS:
        values = np.array([m[column] for m in per_cloud], dtype=np.float64)
        row[column] = float(np.nanmean(values)) if np.isfinite(values).any() else float("nan")
    row["n_clouds"] = len(per_cloud)
    return row


def summary(result: SetResult) -> dict:
    """JSON-ready table of a set: rows per method, with thresholds, notes and ECE."""
    rows = {}
    for method, per_cloud in result.metrics.items():
        row = {"threshold": result.thresholds[method], **aggregate(per_cloud)}
        if method in result.probabilistic:
            row["ECE"] = reliability_curve(
                np.concatenate(result.curve_labels[method]),
                np.concatenate(result.curve_scores[method]),
            )[3]
        if result.notes.get(method):
            row["note"] = result.notes[method]
        rows[method] = row
    return {
        "set": result.name,
        "n_clouds": len(result.clouds),
        "seconds": round(result.seconds, 1),
        "rows": rows,
        "per_cloud": result.metrics,
    }


def _json_ready(value):
    """NaN and infinities become None (strict JSON), numpy scalars plain numbers."""
    if isinstance(value, dict):
        return {k: _json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_ready(v) for v in value]
    if isinstance(value, (float, np.floating)):
        return float(value) if np.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    return value


def _cell(value) -> str:
    if isinstance(value, float):
        return (
            "–"
            if not np.isfinite(value)
            else f"{value:.4f}"
            if abs(value) < 0.1
            else f"{value:.3f}"
        )
    return str(value)


def format_markdown(summaries: Sequence[dict], *, header: str = "") -> str:
    """One markdown table per set, in the paper's Table II layout plus F1, MCC and AUC."""
    from mslcore.evaluation.datasets import CONVENTIONS, PEER_NAMES

    lines = [header] if header else []
    lines.append(
        'Precision = TP/(TP+FP) (the paper\'s Eq. 14 calls it "Recall"); Recall = TP/(TP+FN). '
        "D_* in units of the bbox diagonal. Every column is the mean over the clouds of a set."
    )
    for s in summaries:
        label = CONVENTIONS.get(s["set"], "BENCHMARK rule (within 1.0 h of a sharp curve)")
        lines += ["", f"### {s['set']} ({s['n_clouds']} clouds; labels: {label})", ""]
        cols = ["method", "threshold", *(HEADERS.get(c, c) for c in COLUMNS)]
        lines.append("| " + " | ".join(cols) + " |")
        lines.append("|" + "---|" * len(cols))
        for method, row in s["rows"].items():
            lines.append(
                "| "
                + " | ".join([method, _cell(row["threshold"]), *(_cell(row[c]) for c in COLUMNS)])
                + " |"
            )
        notes = [f"{m}: {r['note']}" for m, r in s["rows"].items() if r.get("note")]
        notes += [f"{m}: ECE {r['ECE']:.3f}" for m, r in s["rows"].items() if "ECE" in r]
        peers = [m.split(":", 1)[1] for m in s["rows"] if m.startswith("peer:")]
        if peers:
            notes.append(
                "peer:* = stored predictions on the same points, threshold 0.5: "
                + "; ".join(f"{p} {PEER_NAMES[p]}" for p in peers if p in PEER_NAMES)
            )
        if notes:
            lines += ["", *(f"- {n}" for n in notes)]
    return "\n".join(lines) + "\n"


def plot_curves(results: Sequence[SetResult], roc_path: Path, reliability_path: Path) -> None:
    """ROC curves (one panel per set) and a reliability diagram of the probabilistic methods."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(results)
    cols = min(n, 4)
    rows = -(-n // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 4 * rows), squeeze=False)
    for ax, result in zip(axes.flat, results):
        for method in result.metrics:
            labels = np.concatenate(result.curve_labels[method])
            scores = np.concatenate(result.curve_scores[method])
            fpr, tpr = roc_curve(labels, scores)
            auc = float(np.sum(np.diff(fpr) * (tpr[1:] + tpr[:-1]) / 2))
            ax.plot(
                fpr,
                tpr,
                lw=1.2,
                label=f"{method} ({auc:.3f})",
                ls="-" if not method.startswith("peer:") else ":",
            )
        ax.plot([0, 1], [0, 1], color="0.8", lw=0.8)
        ax.set(title=result.name, xlabel="FPR", ylabel="TPR", xlim=(0, 1), ylim=(0, 1))
        ax.legend(fontsize=6, loc="lower right")
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(roc_path, dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(5, 5))
    for result in results:
        for method in sorted(result.probabilistic):
            mean_p, observed, counts, ece = reliability_curve(
                np.concatenate(result.curve_labels[method]),
                np.concatenate(result.curve_scores[method]),
            )
            ok = counts > 0
            ax.plot(
                mean_p[ok],
                observed[ok],
                marker="o",
                ms=3,
                lw=1,
                label=f"{result.name} {method} (ECE {ece:.3f})",
            )
    ax.plot([0, 1], [0, 1], color="0.6", ls="--", lw=0.8)
    ax.set(
        xlabel="predicted probability",
        ylabel="observed sharp fraction",
        xlim=(0, 1),
        ylim=(0, 1),
        title="reliability",
    )
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(reliability_path, dpi=110)
    plt.close(fig)


# --------------------------------------------------------------------------- CLI


def _all_sets() -> tuple[str, ...]:
    from mslcore.evaluation.datasets import REAL_SETS
    from mslcore.training.synthetic import TEST_SETS

    return (*TEST_SETS, *REAL_SETS)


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


def add_eval_command(subparsers) -> None:
    """Register ``mslnet eval`` on an argparse subparsers object."""
    p = subparsers.add_parser(
        "eval",
        help="accuracy tables on the BENCHMARK.md test sets",
        description="Score our model, the classical baselines (PCA surface variation, CGAL VCM) and the stored "
        "predictions of other methods on the generated test sets and the labeled real models; one table per set "
        "(Table II of the paper + F1, MCC, AUC), markdown + JSON, ROC curves and a reliability diagram.",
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
        type=int,
        default=None,
        help="clouds per set (default: all; 100 per generated set; --quick: 2)",
    )
    p.add_argument(
        "--calibration-shapes",
        type=int,
        default=None,
        help="validation clouds per baseline calibration (default 12; --quick: 2)",
    )
    p.add_argument(
        "--quick",
        action="store_true",
        help=f"{QUICK_SHAPES} small ({QUICK_POINTS}-point) shapes per set, one baseline parameter: for tests",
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
    p.add_argument("--workers", type=int, default=1, help="shape-generation processes")
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    p.add_argument(
        "--curves",
        action="store_true",
        help="also trace the mslnet detections of the generated sets into curves and score them "
        "against the exact edges (distance, completeness, fragmentation, corners)",
    )
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar, no table on stdout")
    p.set_defaults(func=run)


def build_methods(args, condition: str, calibrator: Calibrator, models: dict) -> list[Method]:
    """The rows of one set (models load once; baselines calibrate once per condition)."""
    methods = list(models.values())
    for name in ("pca", "vcm"):
        if name in args.method_names:
            try:
                methods.append(baseline_method(name, condition, calibrator))
            except RuntimeError as exc:  # VCM without CGAL: the row is left out, and said so
                warnings.warn(f"{name} skipped: {exc}", RuntimeWarning, stacklevel=2)
                args.method_names.remove(name)
    return methods


def _curve_tables(args, sets, n_shapes, model_path, out: Path, started: str) -> str:
    """``--curves``: score traced curves on the generated sets; writes curves.json, answers the
    markdown table."""
    from mslcore.evaluation.curve_eval import curve_sets, format_curves_markdown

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
    payload = {"date": started, "command": "mslnet " + " ".join(sys.argv[1:]), "sets": tables}
    (out / "curves.json").write_text(json.dumps(_json_ready(payload), indent=1) + "\n")
    return format_curves_markdown(tables)


def run(args) -> int:
    """Run ``mslnet eval``; returns the exit status."""
    try:
        sets = _names(args.sets or ("clean" if args.quick else "all"), _all_sets(), "set")
        args.method_names = _names(args.methods, METHODS, "method")
        extra = [e.split("=", 1) for e in args.extra_model]
        if any(len(e) != 2 or not e[0] for e in extra):
            raise argparse.ArgumentTypeError("--extra-model takes NAME=PATH")
    except argparse.ArgumentTypeError as exc:
        print(f"mslnet eval: error: {exc}", file=sys.stderr)
        return 2
    n_shapes = args.shapes or (QUICK_SHAPES if args.quick else None)
    n_cal = args.calibration_shapes or (QUICK_SHAPES if args.quick else 12)
    out = args.output_dir
    out.mkdir(parents=True, exist_ok=True)
    calibrator = Calibrator(
        args.cache or out / "calibration.json",
        n_shapes=n_cal,
        n_points=QUICK_POINTS if args.quick else None,
        workers=args.workers,
        quick=args.quick,
    )
    models: dict[str, Method] = {}
    model_path = str(args.model) if args.model else None
    try:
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
        for name, path in extra:
            models[name] = model_method(name, path, device=args.device)
    except (FileNotFoundError, ValueError) as exc:
        print(f"mslnet eval: error: {exc}", file=sys.stderr)
        return 2

    from mslcore.training.synthetic import TEST_SETS

    results, summaries = [], []
    started = time.strftime("%Y-%m-%d %H:%M")
    for set_name in sets:
        methods = build_methods(args, calibration_condition(set_name), calibrator, models)
        total = n_shapes if set_name in TEST_SETS else None
        if set_name in TEST_SETS:
            total = min(
                n_shapes or len(TEST_SETS[set_name]["seeds"]), len(TEST_SETS[set_name]["seeds"])
            )
        try:
            clouds = set_clouds(
                set_name,
                n_shapes=n_shapes,
                quick=args.quick,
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
        (out / "results.json").write_text(
            json.dumps(
                _json_ready(
                    {
                        "date": started,
                        "command": "mslnet " + " ".join(sys.argv[1:]),
                        "quick": args.quick,
                        "sets": summaries,
                    }
                ),
                indent=1,
            )
            + "\n"
        )
    header = f"## mslnet eval, {started}\n\n`mslnet {' '.join(sys.argv[1:])}`\n"
    markdown = format_markdown(summaries, header=header)
    if getattr(args, "curves", False):
        markdown += _curve_tables(args, sets, n_shapes, model_path, out, started)
    (out / "results.md").write_text(markdown)
    if results and not args.no_plots:
        plot_curves(results, out / "roc.png", out / "reliability.png")
    if not args.quiet:
        print(markdown)
    return 0
