"""Metrics against hand-computed values, the curves, the tables, and `mslnet eval --quick`."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from mslcore import DetectConfig
from mslcore.cli.eval import QUICK_SHAPES, add_eval
from mslcore.evaluation import evaluate
from mslcore.evaluation.metrics import cloud_metrics, roc_auc
from mslcore.evaluation.report import format_markdown
from mslcore.model import DEFAULT_MODEL


def test_cloud_metrics_by_hand():
    # 10 points on a line; truth: 0..3 sharp; prediction: 2..5 -> TP 2, FP 2, FN 2, TN 4
    points = np.column_stack([np.arange(10.0), np.zeros(10), np.zeros(10)])
    labels = np.arange(10) < 4
    scores = np.where((np.arange(10) >= 2) & (np.arange(10) < 6), 0.9, 0.1)
    m = cloud_metrics(points, labels, scores, 0.5)
    assert m["accuracy"] == pytest.approx(6 / 10)
    # the paper's Eq. 14 "Recall" TP/(TP+FP) is precision; recall is TP/(TP+FN)
    assert m["precision"] == pytest.approx(2 / 4)
    assert m["recall"] == pytest.approx(2 / 4)
    assert m["FPR"] == pytest.approx(2 / 6)
    assert m["F1"] == pytest.approx(0.5)
    assert m["MCC"] == pytest.approx((2 * 4 - 2 * 2) / np.sqrt(4 * 4 * 6 * 6))
    # D_P: predicted 2,3,4,5 -> nearest true 2,3,3,3: (0+0+1+2)/4 over the diagonal 9
    assert m["D_P"] == pytest.approx(3 / 4 / 9)
    # D_G: true 0,1,2,3 -> nearest predicted 2,2,2,3: (2+1+0+0)/4 / 9
    assert m["D_G"] == pytest.approx(3 / 4 / 9)
    assert m["D_mean"] == pytest.approx(3 / 4 / 9)
    # pos 0.9 beat 4 neg 0.1 and tie 2 neg 0.9; pos 0.1 tie 4 neg 0.1: (2 * 4 + 0.5 * 2 * 2 + 0.5 * 2 * 4) / 24
    assert m["AUC"] == pytest.approx(14 / 24)


def test_precision_differs_from_recall_when_it_should():
    points = np.random.default_rng(0).normal(size=(6, 3))
    labels = np.array([1, 1, 1, 1, 0, 0], bool)
    m = cloud_metrics(points, labels, np.array([1, 0, 0, 0, 0, 0.0]), 0.5)
    assert m["precision"] == 1.0 and m["recall"] == 0.25


def test_roc_curve_area_matches_rank_auc():
    rng = np.random.default_rng(3)
    labels = rng.uniform(size=3000) < 0.1
    scores = np.round(labels * 0.8 + rng.normal(size=3000), 1)  # ties on purpose
    fpr, tpr = evaluate.roc_curve(labels, scores)
    assert fpr[0] == tpr[0] == 0 and fpr[-1] == pytest.approx(1) and tpr[-1] == pytest.approx(1)
    assert np.all(np.diff(fpr) >= 0) and np.all(np.diff(tpr) >= 0)
    area = np.sum(np.diff(fpr) * (tpr[1:] + tpr[:-1]) / 2)
    assert area == pytest.approx(roc_auc(labels, scores), abs=1e-9)


def test_reliability_curve_of_a_calibrated_and_a_bad_predictor():
    rng = np.random.default_rng(4)
    p = rng.uniform(size=200_000)
    labels = rng.uniform(size=p.size) < p
    mean_p, observed, counts, ece = evaluate.reliability_curve(labels, p, bins=10)
    assert counts.sum() == p.size and ece < 0.01
    np.testing.assert_allclose(observed, mean_p, atol=0.01)
    assert evaluate.reliability_curve(labels, np.full(p.size, 0.95))[3] == pytest.approx(
        0.45, abs=0.01
    )


def test_aggregate_and_markdown_layout():
    per_cloud = [
        dict.fromkeys(evaluate.COLUMNS, 0.5),
        {**dict.fromkeys(evaluate.COLUMNS, 1.0), "D_P": float("nan")},
    ]
    row = evaluate.aggregate(per_cloud)
    assert row["F1"] == 0.75 and row["D_P"] == 0.5 and row["n_clouds"] == 2
    summary = {"set": "clean", "n_clouds": 2, "rows": {"pca": {"threshold": 0.01, **row}}}
    text = format_markdown([summary])
    header = next(line for line in text.splitlines() if line.startswith("| method"))
    assert header.split("|")[1:-1] == [
        " method ",
        " threshold ",
        " D_P ",
        " D_G ",
        " D_mean ",
        " Accuracy ",
        " Precision ",
        " Recall ",
        " FPR ",
        " F1 ",
        " MCC ",
        " AUC ",
    ]
    assert "| pca | 0.0100 |" in text and "Eq. 14" in text


def _run_eval(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="mslnet")
    add_eval(parser.add_subparsers())
    args = parser.parse_args(["eval", *argv])
    return args.func(args)


def test_eval_rejects_unknown_sets_and_methods(tmp_path, capsys):
    assert _run_eval(["--sets", "nope", "-o", str(tmp_path), "-q"]) == 2
    assert _run_eval(["--methods", "magic", "-o", str(tmp_path), "-q"]) == 2
    assert "unknown" in capsys.readouterr().err


def test_eval_without_matplotlib_says_what_to_install_before_it_runs(tmp_path):
    """On the README's install (``pip install -e .``, no matplotlib) ``mslnet eval`` scored
    every set, wrote the tables, then ended 'unexpected ModuleNotFoundError: No module named
    'matplotlib'', exit 1. matplotlib is made unimportable here as it is on that install."""
    import subprocess
    import sys

    from tests.service_fixtures import REPO

    script = "import sys; sys.modules['matplotlib'] = None; from mslcore.cli import main; "
    script += "sys.exit(main(sys.argv[1:]))"
    argv = ["eval", "--quick", "--sets", "clean", "--methods", "pca", "-o", str(tmp_path), "-q"]
    run = subprocess.run(
        [sys.executable, "-c", script, *argv], cwd=REPO, capture_output=True, text=True, timeout=120
    )
    assert run.returncode == 2, run.stdout + run.stderr
    assert "pip install -e '.[eval]', or pass --no-plots" in run.stderr, run.stderr
    assert not (tmp_path / "results.md").exists()


def _quick_eval(out, methods: str) -> dict:
    """``mslnet eval --quick`` of ``methods`` on the clean set into ``out``; its one table."""
    assert (
        _run_eval(["--quick", "--sets", "clean", "--methods", methods, "-o", str(out), "-q"]) == 0
    )
    (table,) = json.loads((out / "results.json").read_text())["sets"]
    return table


@pytest.mark.skipif(not DEFAULT_MODEL.is_file(), reason="the shipped model is not there yet")
def test_eval_quick_tables_and_shipped_model_beats_pca(tmp_path):
    out = tmp_path / "eval"
    table = _quick_eval(out, "mslnet,pca")
    assert table["set"] == "clean" and table["n_clouds"] == QUICK_SHAPES
    assert list(table["rows"]) == ["mslnet", "pca"]
    for row in table["rows"].values():
        assert set(evaluate.COLUMNS) <= set(row) and row["n_clouds"] == QUICK_SHAPES
        assert 0 <= row["F1"] <= 1 and 0.5 <= row["AUC"] <= 1
    assert table["rows"]["mslnet"]["F1"] > table["rows"]["pca"]["F1"]
    assert 0 < table["rows"]["pca"]["threshold"] < 1 / 3  # calibrated on validation seeds
    markdown = (out / "results.md").read_text()
    assert markdown.count("| mslnet |") == 1 and markdown.count("| pca |") == 1
    assert (out / "roc.png").stat().st_size > 1000 and (
        out / "reliability.png"
    ).stat().st_size > 1000
    calibration = json.loads((out / "calibration.json").read_text())
    assert any(key.startswith("pca|clean|") for key in calibration)


@pytest.mark.skipif(not DEFAULT_MODEL.is_file(), reason="the shipped model is not there yet")
def test_eval_quick_has_a_thin_band_row(tmp_path):
    from mslcore.model import load_model

    out = tmp_path / "eval"
    table = _quick_eval(out, "mslnet,mslnet-thin")
    assert list(table["rows"]) == ["mslnet", "mslnet-thin"]
    thin = table["rows"]["mslnet-thin"]
    assert "thin band (0.5 h)" in thin["note"]
    assert thin["threshold"] == pytest.approx(load_model().threshold_for("thin"))
    assert 0 <= thin["F1"] <= 1 and thin["n_clouds"] == QUICK_SHAPES
    assert "| mslnet-thin |" in (out / "results.md").read_text()


def test_eval_leaves_out_the_thin_row_of_a_model_without_one(tmp_path):
    import torch

    from mslcore.config import DetectConfig
    from mslcore.model import MSLNet, save_model

    torch.manual_seed(0)
    config = DetectConfig()
    model = tmp_path / "standard-only.pt"
    net = MSLNet(config.scales, len(config.features), n_extra=config.extra_width)
    save_model(model, net, config, {"name": "standard-only", "version": "0", "threshold": 0.5})
    out = tmp_path / "eval"
    argv = ["--quick", "--sets", "clean", "--model", str(model), "-o", str(out), "-q"]
    with pytest.warns(RuntimeWarning, match="mslnet-thin skipped"):
        assert _run_eval([*argv, "--methods", "mslnet,mslnet-thin", "--no-plots"]) == 0
    (table,) = json.loads((out / "results.json").read_text())["sets"]
    assert list(table["rows"]) == ["mslnet"]


def test_a_models_rows_share_one_detection_per_cloud():
    from mslcore.evaluation.methods import SharedDetection, model_method
    from mslcore.pipeline import detect
    from mslcore.training.synthetic import make_cloud

    shared = SharedDetection()
    standard = model_method("mslnet", shared=shared)
    thin = model_method("mslnet-thin", band="thin", shared=shared)
    first, second = make_cloud(11, n_points=3000), make_cloud(12, n_points=3000)
    p_standard = standard.score(first.points)
    kept = shared._bands
    p_thin = thin.score(first.points)
    assert shared._bands is kept  # the thin row reused the standard row's detection
    np.testing.assert_array_equal(p_standard, detect(first.points).sharpness)
    thin_alone = detect(first.points, config=DetectConfig(band="thin")).sharpness
    np.testing.assert_array_equal(p_thin, thin_alone)
    thin.score(second.points)
    assert shared._bands is not kept and shared._points is second.points
