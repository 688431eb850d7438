"""Clouds too noisy for their density are seen coarser (``mslcore.noise``): the edges found,
the same answers whole or in tiles, the choice said in every output, and off on request."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from mslcore import DetectConfig, detect
from mslcore.evaluation.metrics import f1_score
from mslcore.noise import MIN_COARSE_POINTS, ROUGH_LIMIT, TooNoisy, check_noise
from tests.service_fixtures import noisy_cube


def test_a_cloud_noisier_than_its_spacing_is_seen_coarser_and_its_edges_found():
    points, truth = noisy_cube(40_000, noise=1.5)
    seen = detect(points)
    assert seen.noise is not None and seen.noise.roughness > ROUGH_LIMIT
    assert seen.noise.factor >= 2 and seen.noise.target_points == len(points) // seen.noise.factor
    assert abs(seen.network_points - seen.noise.target_points) < 0.15 * seen.noise.target_points
    assert seen.labels.shape == (len(points),)
    # as it lies, every neighbourhood is a ball of noise: 0.12 measured, 0.45 seen coarser
    as_it_lies = detect(points, config=DetectConfig(coarsen_noisy=False))
    assert as_it_lies.noise is None and as_it_lies.network_points == len(points)
    assert f1_score(truth, seen.labels) > f1_score(truth, as_it_lies.labels) + 0.2
    # the preview it ran, bit for bit
    preview = detect(points, config=DetectConfig(target_points=seen.noise.target_points))
    assert np.array_equal(seen.labels, preview.labels) and preview.noise is None
    assert np.array_equal(seen.sharpness, preview.sharpness)


def test_a_cloud_noisy_within_its_spacing_is_seen_as_it_lies():
    points, truth = noisy_cube(40_000, noise=0.4)
    seen = detect(points)
    assert seen.noise is None and seen.network_points == len(points)
    assert f1_score(truth, seen.labels) > 0.7


def test_the_same_answer_in_tiles_and_no_coarsening_below_its_floor():
    points, _ = noisy_cube(40_000, noise=1.5, seed=1)
    whole = detect(points)
    tiled = detect(points, config=DetectConfig(tile_points=15_000))  # the survey tells it
    assert tiled.noise == whole.noise and tiled.noise.factor >= 2
    assert np.array_equal(tiled.labels, whole.labels)
    small, _ = noisy_cube(2 * MIN_COARSE_POINTS - 2, noise=1.5)
    assert detect(small).noise is None  # a copy half as dense would be too sparse


@pytest.mark.parametrize(
    ("roughness", "n", "config", "raised"),
    [
        (0.25, 40_000, DetectConfig(), True),
        (0.15, 40_000, DetectConfig(), False),
        (None, 40_000, DetectConfig(), False),
        (0.25, 19_999, DetectConfig(), False),
        (0.25, 40_000, DetectConfig(coarsen_noisy=False), False),
        (0.25, 40_000, DetectConfig(target_points=5_000), False),
    ],
)
def test_check_noise(roughness, n, config, raised):
    if raised:
        with pytest.raises(TooNoisy):
            check_noise(roughness, n, config)
    else:
        check_noise(roughness, n, config)


def test_the_command_line_says_it_and_the_json_records_it(tmp_path):
    points, _ = noisy_cube(40_000, noise=2.0)
    source = tmp_path / "scan.npy"
    np.save(source, points.astype(np.float32))
    out = tmp_path / "scan.json"
    run = subprocess.run(
        [sys.executable, "-m", "mslcore.cli", "detect", str(source), "-o", str(out)],
        capture_output=True,
        text=True,
    )
    assert run.returncode == 0, run.stderr
    assert "times coarser" in run.stderr and "--no-coarsen-noisy" in run.stderr
    summary = json.loads(out.read_text())
    assert summary["noise_factor"] >= 2 and summary["roughness"] > ROUGH_LIMIT
    assert summary["network_points"] < len(points) // 2
    off = subprocess.run(
        [sys.executable, "-m", "mslcore.cli", "detect", str(source), "-o", str(out)]
        + ["--no-coarsen-noisy", "-q"],
        capture_output=True,
        text=True,
    )
    assert off.returncode == 0, off.stderr
    summary = json.loads(out.read_text())
    assert summary["noise_factor"] == 1 and summary["roughness"] is None
    assert summary["network_points"] == len(points)
