"""Threshold choice: scored exactly as ``mslnet eval`` scores a set."""

import numpy as np

from mslcore.evaluation.metrics import f1_score
from mslcore.training.calibration import choose_threshold


def test_threshold_f1_leaves_out_clouds_with_nothing_to_find_and_nothing_found():
    # cloud 0 has two sharp points; cloud 1 has none and one weak false alarm at 0.45
    probabilities = np.array([0.4, 0.9, 0.1, 0.1, 0.45, 0.1])
    labels = np.array([1, 1, 0, 0, 0, 0])
    groups = np.array([0, 0, 0, 0, 1, 1])
    threshold, f1 = choose_threshold(probabilities, labels, groups)
    # above 0.45 cloud 1 finds nothing and is left out (the eval's NaN), not counted 1.0
    assert threshold == 0.475 and np.isclose(f1, 2 / 3)
    per_cloud = [
        f1_score(labels[groups == g] == 1, probabilities[groups == g] >= threshold) for g in (0, 1)
    ]
    assert np.isclose(np.nanmean(per_cloud), f1)


def test_a_false_alarm_on_an_edge_free_cloud_counts_zero():
    probabilities = np.array([0.9, 0.1, 0.8])
    labels = np.array([1, 0, 0])
    groups = np.array([0, 0, 1])
    threshold, f1 = choose_threshold(probabilities, labels, groups)
    assert threshold == 0.825 and np.isclose(f1, 1.0)  # only above 0.8 is cloud 1 left alone
    assert np.isclose(choose_threshold(probabilities, labels, np.zeros(3))[1], 1.0)


def test_distillation_targets_mix_the_teachers_probability_with_the_label():
    import torch

    from mslcore.config import DetectConfig
    from mslcore.model import LoadedModel, MSLNet
    from mslcore.training.train import training_targets

    torch.manual_seed(0)
    net = MSLNet(scales=(8,), n_features=1, hidden=(8,), embed=4, thin_head=True)
    teacher = LoadedModel(net, DetectConfig(scales=(8,), features=("cnc",)), {})
    x = np.random.default_rng(0).random((5, 8)).astype(np.float32)
    y, y_thin = np.array([1, 0, 1, 0, 0]), np.array([1.0, 0, 0, 0, 0], dtype=np.float32)
    standard, thin = training_targets(x, y, y_thin, None, 0.7)  # no teacher: the labels
    assert standard.tolist() == [1, 0, 1, 0, 0] and thin.tolist() == [1, 0, 0, 0, 0]
    standard, thin = training_targets(x, y, y_thin, teacher, 0.7)
    taught = teacher.predict_bands(x, ("standard", "thin"))
    np.testing.assert_allclose(standard.numpy(), 0.7 * taught["standard"] + 0.3 * y, rtol=1e-6)
    np.testing.assert_allclose(thin.numpy(), 0.7 * taught["thin"] + 0.3 * y_thin, rtol=1e-6)
    assert not np.allclose(standard.numpy(), y)
    # a teacher teaches only the samples it knows the like of: the others keep their labels
    taught_rows = np.array([True, False, True, False, True])
    standard, _ = training_targets(x, y, y_thin, teacher, 0.7, taught_rows)
    np.testing.assert_allclose(
        standard.numpy()[taught_rows],
        0.7 * taught["standard"][taught_rows] + 0.3 * y[taught_rows],
        rtol=1e-6,
    )
    assert standard.numpy()[~taught_rows].tolist() == y[~taught_rows].tolist()


def test_feature_differences_name_what_a_network_would_see_differently():
    from mslcore.config import DetectConfig

    base = DetectConfig(normals="robust")
    assert base.feature_differences(DetectConfig(normals="auto")) == []  # auto = robust here
    assert base.feature_differences(DetectConfig(normals="pca", scales=(40, 64))) == [
        "scales",
        "normals",
    ]
    assert base.feature_differences(base.with_(threshold=0.3, device="cpu")) == []


def test_training_rows_are_gathered_in_order_across_chunks(monkeypatch):
    from mslcore.training import samples

    monkeypatch.setattr(samples, "_CHUNK_BYTES", 10 * 4 * 7)  # chunks of 10 rows of 7 floats
    rng = np.random.default_rng(0)
    blocks = [rng.random((n, 7)).astype(np.float32) for n in (3, 10, 0, 25, 1, 9)]
    rows = samples._Rows()
    for block in blocks:
        rows.append(block)
    np.testing.assert_array_equal(rows.array(), np.concatenate(blocks))
