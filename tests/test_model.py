"""The network module, the shipped model, and the reproduction of the authors' published output."""

from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from mslcore.config import DetectConfig
from mslcore.descriptors import cnc_descriptors
from mslcore.din import din_neighbourhoods
from mslcore.graph import laplace_graph
from mslcore.model import DEFAULT_MODEL, MSLNet, load_model, save_model
from tests.official_msl import OfficialMSLNet

OFFICIAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "mslnet_official"


def test_network_shapes_and_pooling_weights():
    net = MSLNet(scales=(8, 16), n_features=2, hidden=(32, 16), embed=4)
    logits = net(torch.zeros(5, (8 + 16) * 2))
    assert logits.shape == (5, 2)
    assert net.pool_weights.shape == (2,)
    with pytest.raises(ValueError):
        MSLNet(scales=(), n_features=1)


def test_checkpoint_round_trip(tmp_path):
    net = MSLNet(scales=(8,), n_features=1, hidden=(8,), embed=4)
    path = tmp_path / "m.pt"
    config = DetectConfig(
        scales=(8,), features=("cnc",), eigenvalues=False, roughness=False, edge_fit=False
    )
    save_model(path, net, config, {"name": "t", "threshold": 0.4})
    loaded = load_model(str(path))
    assert loaded.threshold == 0.4
    assert loaded.config.scales == (8,)
    x = np.random.default_rng(0).random((3, 8)).astype(np.float32)
    expected = torch.softmax(net.eval()(torch.from_numpy(x)), 1)[:, 1].detach().numpy()
    np.testing.assert_allclose(loaded.predict(x), expected, rtol=1e-5)
    assert (tmp_path / "m.json").is_file()


def test_load_model_rejects_a_file_that_is_not_a_checkpoint(tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="not an mslnet checkpoint"):
        load_model(str(bad))
    with pytest.raises(FileNotFoundError):
        load_model(str(tmp_path / "missing.pt"))


def test_shipped_model_is_trained_and_documented():
    assert DEFAULT_MODEL.is_file(), "the trained weights ship in the package"
    assert DEFAULT_MODEL.stat().st_size < 5_000_000
    model = load_model()
    card = model.card
    assert 0.05 <= model.threshold <= 0.95
    assert card["validation"]["mean_f1_at_threshold"] > 0.7
    assert "data" in card and "training" in card
    # not a random initialisation: the input statistics were fitted on training data
    stored = torch.load(DEFAULT_MODEL, weights_only=True)
    for member in stored.get("members", [stored]):
        std = member["state_dict"]["std"]
        assert not torch.allclose(std, torch.ones_like(std))


@pytest.mark.skipif(not OFFICIAL.is_dir(), reason="needs ../shared/data/mslnet_official")
def test_our_din_cnc_through_the_authors_weights_reproduces_their_output():
    """Features check: their published weights on our DIN + CNC agree with their block output."""
    data = np.loadtxt(OFFICIAL / "block_sample" / "block_xyz_mfps_normals.txt")
    points, normals = data[:, :3], data[:, 3:]
    edge = np.loadtxt(OFFICIAL / "block_sample" / "block_official_output_edge_points.txt")[:, :3]
    reference = np.zeros(len(points), bool)
    reference[cKDTree(points).query(edge)[1]] = True
    graph = laplace_graph(points)
    hoods = din_neighbourhoods(graph.adjacency, (40, 64, 96))
    descriptors = {}
    for s, hood in zip((40, 64, 96), hoods):
        x = cnc_descriptors(points, normals, hood, unit=graph.edge_length)[..., 0]
        lo, hi = x.min(0), x.max(0)  # their per-column min-max scaling over the cloud
        descriptors[s] = (x - lo) / np.where(hi > lo, hi - lo, 1.0)
    pooled, _ = OfficialMSLNet(OFFICIAL / "weights_npz").predict(descriptors)
    predicted = pooled >= 0.6
    tp = np.count_nonzero(predicted & reference)
    precision, recall = tp / predicted.sum(), tp / reference.sum()
    # measured: precision 0.70, recall 0.92 (their output came from another, single-scale
    # model plus a post-filter, so exact agreement is not expected)
    assert recall > 0.85
    assert precision > 0.6


def test_platt_calibration_is_folded_into_the_classifier():
    from mslcore.training.calibration import calibrate_logits

    rng = np.random.default_rng(0)
    x = rng.normal(size=(4000, 8)).astype(np.float32)
    y = (x[:, 0] + 0.5 * rng.normal(size=4000) > 1.2).astype(np.int64)  # ~12 % positives
    net = MSLNet(scales=(8,), n_features=1, hidden=(8,), embed=4)
    torch.manual_seed(0)
    optimiser = torch.optim.Adam(net.parameters(), lr=1e-2)
    balanced = np.concatenate([np.flatnonzero(y == 1), np.flatnonzero(y == 0)[: (y == 1).sum()]])
    for _ in range(200):  # train on balanced classes, as mslnet train does
        optimiser.zero_grad()
        loss = torch.nn.functional.cross_entropy(
            net(torch.from_numpy(x[balanced])), torch.from_numpy(y[balanced])
        )
        loss.backward()
        optimiser.step()
    from mslcore.model import LoadedModel

    before = LoadedModel(net, DetectConfig(), {}).predict(x).mean()
    info = calibrate_logits(net, x, y)
    after = LoadedModel(net, DetectConfig(), {}).predict(x).mean()
    assert abs(after - y.mean()) < 0.02 < abs(before - y.mean())
    assert info["a"] > 0


def test_a_checkpoint_of_other_descriptors_is_refused_with_what_to_do(tmp_path):
    config = DetectConfig(scales=(8,), features=("cnc",))
    net = MSLNet(scales=(8,), n_features=1, hidden=(8,), embed=4, n_extra=config.extra_width)
    path = tmp_path / "m.pt"
    save_model(path, net, config, {"name": "t"})
    stored = torch.load(path, weights_only=True)
    stored["feature_version"] = 1
    torch.save(stored, path)
    with pytest.raises(ValueError, match="feature version 1.*retrain"):
        load_model(str(path))
    # a network whose extra inputs do not match its config
    save_model(path, MSLNet(scales=(8,), n_features=1, hidden=(8,), embed=4), config, {})
    with pytest.raises(ValueError, match="extra inputs"):
        load_model(str(path))


def test_the_thin_head_is_a_third_logit_with_its_own_calibrated_probability(tmp_path):
    net = MSLNet(scales=(8,), n_features=1, hidden=(8,), embed=4, thin_head=True)
    assert net(torch.zeros(3, 8)).shape == (3, 3)
    config = DetectConfig(
        scales=(8,), features=("cnc",), eigenvalues=False, roughness=False, edge_fit=False
    )
    path = tmp_path / "m.pt"
    save_model(path, net, config, {"threshold": 0.4, "thin": {"threshold": 0.7}})
    loaded = load_model(str(path))
    assert loaded.has_thin and loaded.threshold_for("thin") == 0.7
    x = np.random.default_rng(0).random((4, 8)).astype(np.float32)
    expected = torch.sigmoid(net.eval()(torch.from_numpy(x))[:, 2]).detach().numpy()
    np.testing.assert_allclose(loaded.predict(x, band="thin"), expected, rtol=1e-5)


def test_the_shipped_model_has_a_calibrated_thin_band():
    model = load_model()
    assert model.has_thin
    thin = model.card["thin"]
    assert thin["band"] == 0.5 and 0.05 <= thin["threshold"] <= 0.95
    assert thin["validation_mean_f1_at_threshold"] > 0.6


def _tiny(seed: int, thin_head: bool = True) -> MSLNet:
    torch.manual_seed(seed)
    return MSLNet(scales=(8,), n_features=1, hidden=(8,), embed=4, thin_head=thin_head)


TINY = DetectConfig(
    scales=(8,), features=("cnc",), eigenvalues=False, roughness=False, edge_fit=False
)


def test_an_ensemble_predicts_the_mean_of_its_members_probabilities(tmp_path):
    members = [_tiny(1), _tiny(2)]
    x = np.random.default_rng(0).random((6, 8)).astype(np.float32)
    singles = []
    for k, net in enumerate(members):
        save_model(tmp_path / f"m{k}.pt", net, TINY, {"threshold": 0.5, "thin": {}})
        singles.append(load_model(str(tmp_path / f"m{k}.pt")))
    # one network keeps the single-network layout; several are stored as members
    assert "state_dict" in torch.load(tmp_path / "m0.pt", weights_only=True)
    save_model(tmp_path / "e.pt", members, TINY, {"threshold": 0.5, "thin": {"threshold": 0.4}})
    assert len(torch.load(tmp_path / "e.pt", weights_only=True)["members"]) == 2
    ensemble = load_model(str(tmp_path / "e.pt"))
    assert len(ensemble.nets) == 2 and ensemble.has_thin
    for band in ("standard", "thin"):
        expected = (singles[0].predict(x, band=band) + singles[1].predict(x, band=band)) / 2
        np.testing.assert_allclose(ensemble.predict(x, band=band), expected, rtol=1e-5)
        assert not np.allclose(singles[0].predict(x, band=band), expected)
    # an ensemble with one member lacking the thin head has no thin band
    save_model(tmp_path / "mixed.pt", [_tiny(1), _tiny(2, thin_head=False)], TINY, {})
    assert not load_model(str(tmp_path / "mixed.pt")).has_thin


def test_a_checkpoint_that_cannot_be_written_leaves_the_old_one_and_no_temporary(tmp_path):
    """A disk that fills mid-save (here RLIMIT_FSIZE: EFBIG, Python ignores SIGXFSZ) left a half
    ``model.pt.tmp`` beside the old checkpoint."""
    import resource
    import shutil

    from mslcore.model import DEFAULT_MODEL, rewrite_card

    model = tmp_path / "m.pt"
    shutil.copy(DEFAULT_MODEL, model)
    before = model.read_bytes()
    limits = resource.getrlimit(resource.RLIMIT_FSIZE)
    resource.setrlimit(resource.RLIMIT_FSIZE, (100_000, limits[1]))
    try:
        with pytest.raises((RuntimeError, OSError)):  # torch's, or the write's own
            rewrite_card(model, {"name": "changed"})
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, limits)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.pt"]
    assert model.read_bytes() == before
