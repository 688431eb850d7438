"""The rows of ``mslnet eval``'s tables: our model(s) at the model card's threshold, and the
classical baselines (PCA surface variation, CGAL's VCM) with their parameter and threshold
calibrated on the generator's validation seeds for each condition, never on a test set.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mslcore.evaluation.sets import validation_clouds

PCA_K = (8, 12, 16, 24, 32)
# (convolution radius r, offset radius R) in units of the nominal spacing; a coarse scan on
# validation seeds put the optimum near r = 1-2 h, R = 3-4 h (clean) and r = R = 2 h (noise030)
VCM_RADII = ((1.5, 3.0), (1.0, 4.0), (2.0, 4.0), (3.0, 6.0))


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
            if self.cache:  # whole or not at all: a half file would stop every later run
                from mslcore.io import write_atomically

                text = (json.dumps(self._stored, indent=1) + "\n").encode()
                self.cache.parent.mkdir(parents=True, exist_ok=True)
                write_atomically(self.cache, lambda stream: stream.write(text))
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
