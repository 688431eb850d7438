"""Training data: generated shapes drawn as training draws them (sizes, samplings, noise
levels), balanced samples of their points, and those samples' descriptors, cached on disk.

Descriptors come from ``pipeline.compute_features``, the code inference runs, so the network
learns on exactly what ``detect`` will show it.
"""

from __future__ import annotations

import hashlib
import json
import zlib
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree
from tqdm import tqdm

from mslcore.config import FEATURE_VERSION, THIN_BAND, DetectConfig, TrainConfig
from mslcore.pipeline import compute_features
from mslcore.training.labels import LabeledCloud, sharp_labels
from mslcore.training.sampling import SAMPLINGS
from mslcore.training.synthetic import VALIDATION_SEEDS, generate_clouds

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


def training_clouds(seeds: Iterable[int], train: TrainConfig, workers: int):
    """Shapes with varied sampling, density and noise (noise level chosen per seed; a scan keeps
    its own range noise)."""
    check_samplings(train.samplings)
    seeds = list(seeds)
    kinds = train.samplings
    for k, sampling in enumerate(kinds):
        # a seed none of whose shape variants builds is skipped (with a warning), not fatal:
        # one unbuildable shape must not end a run of thousands
        for cloud in generate_clouds(
            seeds[k :: len(kinds)],
            n_points=SIZES,
            sampling=sampling,
            workers=workers,
            skip_failed=True,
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
    xs, ys, thins, groups, scans = _Rows(), [], [], [], []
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
        xs.array(),
        np.concatenate(ys),
        np.concatenate(thins),
        np.concatenate(groups),
        np.concatenate(scans),
    )


_CHUNK_BYTES = 64 << 20


class _Rows:
    """Row blocks (one shape's descriptors each) gathered into chunks of 64 MB, then stacked.

    A shape's block (~3 MB) comes from the C heap, which keeps what is freed: holding the blocks
    until the end and stacking them leaves a second, dead copy of the descriptors in the
    process. Chunks this large are mapped from the system and given back when freed, so the
    process holds the result plus at most one chunk.
    """

    def __init__(self) -> None:
        self.chunks: list[np.ndarray] = []
        self.fill = 0  # rows used in the last chunk

    def append(self, block: np.ndarray) -> None:
        start = 0
        while start < len(block):
            if not self.chunks or self.fill == len(self.chunks[-1]):
                rows = max(1, _CHUNK_BYTES // max(block[0].nbytes, 1))
                self.chunks.append(np.empty((rows, *block.shape[1:]), dtype=block.dtype))
                self.fill = 0
            chunk = self.chunks[-1]
            take = min(len(block) - start, len(chunk) - self.fill)
            chunk[self.fill : self.fill + take] = block[start : start + take]
            self.fill += take
            start += take

    def array(self) -> np.ndarray:
        """The rows appended, in order, as one array (the chunks are freed as they are copied)."""
        if self.chunks:
            self.chunks[-1] = self.chunks[-1][: self.fill]
        return _stack(self.chunks)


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


def column_stats(x: np.ndarray, chunk: int = 65_536) -> tuple[np.ndarray, np.ndarray]:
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


def validation_seeds(train: TrainConfig, n: int) -> range:
    """The first n validation seeds of a training seed (early stopping, calibration, thresholds)."""
    start = VALIDATION_SEEDS.start + train.seed * 1_000
    return range(start, start + n)


def load_or_build(cache_dir, config, train, train_seeds, val_seeds, workers, rng, quiet) -> dict:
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
        training_clouds(train_seeds, train, workers), config, train, rng=rng, progress=bar.update
    )
    xv, yv, ytv, gv, _ = build_dataset(
        training_clouds(val_seeds, train, workers),
        config,
        train,
        rng=rng,
        keep_whole=True,
        progress=bar.update,
    )
    bar.close()
    data = {"x": x, "y": y, "yt": yt, "s": scanned, "xv": xv, "yv": yv, "ytv": ytv, "gv": gv}
    if cached is not None:  # whole or not at all: a half file would be loaded by every later run
        from mslcore.io import write_atomically

        cached.parent.mkdir(parents=True, exist_ok=True)
        write_atomically(cached, lambda stream: np.savez(stream, **data))
    return data
