"""The mslnet command line, run as users run it: a subprocess on real files."""

import json
import subprocess
import sys

import numpy as np
import pytest
import torch
from plyfile import PlyData, PlyElement

from mslcore.evaluation.metrics import f1_score
from mslcore.training.synthetic import TEST_SETS, make_cloud
from tests.io_files import cube_points


def mslnet(*args, cwd=None):
    return subprocess.run(
        [sys.executable, "-m", "mslcore.cli", *map(str, args)],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=300,
    )


@pytest.fixture(scope="module")
def shape(tmp_path_factory):
    cloud = make_cloud(TEST_SETS["clean"]["seeds"][5], n_points=10_000)
    folder = tmp_path_factory.mktemp("cli")
    path = folder / "part.xyz"
    np.savetxt(path, cloud.points, fmt="%.6f")
    return cloud, path


def test_detect_writes_a_labeled_ply_that_matches_ground_truth(shape, tmp_path):
    cloud, source = shape
    target = tmp_path / "part.ply"
    run = mslnet("detect", source, "-o", target, "--quiet")
    assert run.returncode == 0, run.stderr
    vertex = PlyData.read(str(target))["vertex"]
    assert vertex.count == len(cloud.points)
    names = [p.name for p in vertex.properties]
    assert names[:3] == ["x", "y", "z"] and {"nx", "ny", "nz", "sharp", "sharpness"} <= set(names)
    np.testing.assert_allclose(
        np.column_stack([vertex["x"], vertex["y"], vertex["z"]]), cloud.points, atol=1e-5
    )
    assert f1_score(cloud.labels, vertex["sharp"] == 1) > 0.7


@pytest.mark.parametrize("fmt", ["ply", "json"])
def test_a_ply_vertex_list_property_left_out_of_the_outputs_is_said_so(tmp_path, fmt):
    """A PLY vertex element's list property (``property list uchar float tags``) was read and
    left out of every output without a word, where each scalar property is written back: no
    output holds a list a point. Now a warning line says so, and the output records it (PLY:
    a header comment, JSON: ``left_out``); the scalar properties are kept as before."""
    points = cube_points(3000, seed=32)[0]
    vertex = np.empty(
        len(points), [("x", "f4"), ("y", "f4"), ("z", "f4"), ("confidence", "f4"), ("tags", "O")]
    )
    for axis, name in enumerate("xyz"):
        vertex[name] = points[:, axis]
    vertex["confidence"] = 0.5
    vertex["tags"] = [np.arange(i % 3, dtype=np.float32) for i in range(len(points))]
    source = tmp_path / "tagged.ply"
    PlyData([PlyElement.describe(vertex, "vertex")]).write(str(source))
    target = tmp_path / f"out.{fmt}"
    run = mslnet("detect", source, "-o", target, "-q")
    assert run.returncode == 0, run.stderr
    assert run.stderr.splitlines() == [
        "mslnet: warning: 'tagged.ply': the vertex list properties 'tags' are not in the "
        "outputs, which hold one value a point per property"
    ], run.stderr
    if fmt == "json":
        assert json.loads(target.read_text())["left_out"] == ["tags"]
    else:
        written = PlyData.read(str(target))
        assert "mslnet left out the vertex list property tags" in written.comments
        assert (written["vertex"]["confidence"] == 0.5).all()


@pytest.mark.parametrize("flag", ["-o", "--out-dir"])
def test_an_empty_output_path_is_refused_as_empty(shape, tmp_path, flag):
    """``-o ""`` was tried as a file named ``.`` (``Path("")``): "cannot write .: Device or
    resource busy"; ``--out-dir ""`` wrote into the working folder."""
    run = mslnet("detect", shape[1], flag, "", cwd=tmp_path)
    assert run.returncode == 2
    last = run.stderr.splitlines()[-1]
    assert flag in last and last.endswith(": the path is empty"), run.stderr
    assert not list(tmp_path.iterdir())


def test_out_dir_takes_many_inputs_and_a_format(shape, tmp_path):
    cloud, source = shape
    second = tmp_path / "copy.npy"
    np.save(second, cloud.points)
    run = mslnet("detect", source, second, "--out-dir", tmp_path / "out", "--format", "json")
    assert run.returncode == 0, run.stderr
    for stem in ("part", "copy"):
        summary = json.loads((tmp_path / "out" / f"{stem}.json").read_text())
        assert summary["n_points"] == len(cloud.points)
        assert summary["n_sharp"] == len(summary["sharp_indices"]) > 0
    assert "sharp" in run.stderr  # the per-file summary line


def test_out_dir_names_a_copc_inputs_output_without_copc(tmp_path):
    """``scan.copc.laz --out-dir D --format laz`` wrote ``D/scan.copc.laz``, a plain LAZ that
    QGIS and PDAL take for a COPC file by its name: it is ``D/scan.laz``, and beside a
    ``scan.laz`` input the two are refused as one target."""
    from argparse import Namespace
    from pathlib import Path

    from mslcore.cli.detect import _out_dir_clash, output_path

    args = Namespace(output=None, out_dir=tmp_path, format="laz", curves=None)
    assert output_path(args, Path("in/scan.copc.laz")) == tmp_path / "scan.laz"
    assert output_path(args, Path("in/Scan.COPC.LAZ")) == tmp_path / "Scan.laz"
    assert output_path(args, Path("in/scan.laz")) == tmp_path / "scan.laz"
    args.inputs = [Path("in/scan.copc.laz"), Path("in/scan.laz")]
    assert "would both be written to" in _out_dir_clash(args)


@pytest.mark.parametrize(
    "content",
    [
        b"ply\nformat binary_little_endian 1.0\nelement vertex 1000\nproperty float x\n"
        b"property float y\nproperty float z\nend_header\n" + b"\x00" * 100,
        b"1 2 3\nnan 4 5\n6 7 8\n" * 10,
        b"0 0 0\n1 1 1\n2 2 2\n",
        b"\x89garbage\x00\x01",
    ],
    ids=["truncated-ply", "nan", "three-points", "garbage"],
)
def test_bad_input_exits_2_with_one_line_and_no_traceback(tmp_path, content):
    source = tmp_path / "bad.ply" if content.startswith(b"ply") else tmp_path / "bad.xyz"
    source.write_bytes(content)
    run = mslnet("detect", source, "-o", tmp_path / "out.ply")
    assert run.returncode == 2
    assert "Traceback" not in run.stderr
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mslnet: error:")
    assert not (tmp_path / "out.ply").exists()


def test_max_points_sets_the_largest_cloud_read(shape, tmp_path):
    cloud, _ = shape
    source = tmp_path / "part.ply"
    vertex = np.empty(len(cloud.points), dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    vertex["x"], vertex["y"], vertex["z"] = cloud.points.T
    PlyData([PlyElement.describe(vertex, "vertex")]).write(str(source))
    run = mslnet("detect", source, "-o", tmp_path / "out.ply", "--max-points", 9_999)
    assert run.returncode == 2 and "Traceback" not in run.stderr
    assert "declares 10000 points; at most 9999" in run.stderr and "--max-points" in run.stderr
    run = mslnet("detect", source, "-o", tmp_path / "out.ply", "--max-points", 3)
    assert run.returncode == 2 and ">= 16" in run.stderr and "Traceback" not in run.stderr


def test_a_file_name_with_a_line_break_still_gets_one_line(tmp_path):
    source = tmp_path / "two\nlines.xyz"  # the CLI printed the path raw: two lines
    source.write_bytes(b"0 0 0\n1 1 1\n2 2 2\n")
    run = mslnet("detect", source, "-o", tmp_path / "out.ply")
    assert run.returncode == 2
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and "two\\nlines.xyz" in lines[0], run.stderr


def test_missing_file_and_bad_model_are_bad_input(shape, tmp_path):
    """What an input's header shows is said before torch loads (a typo answered in a blink,
    not after the model), every input checked; a missing model is said before any input is
    read."""
    _, source = shape
    code = (
        "import sys; from mslcore.cli import main; "
        f"status = main(['detect', {str(tmp_path / 'nope.ply')!r}, {str(tmp_path)!r}, "
        f"'--out-dir', {str(tmp_path / 'out')!r}]); print(status, 'torch' in sys.modules)"
    )
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert run.stdout.strip() == "2 False", run.stderr
    lines = run.stderr.strip().splitlines()
    assert "no such file: 'nope.ply'" in lines[0] and "is a folder" in lines[1], run.stderr
    assert len(lines) == 2 and "Traceback" not in run.stderr
    run = mslnet("detect", source, "-o", tmp_path / "o.ply", "--model", tmp_path / "m.pt")
    assert run.returncode == 2 and "model file not found" in run.stderr
    assert not (tmp_path / "o.ply").exists()


def test_thin_band_labels_fewer_points_than_standard(shape, tmp_path):
    _, source = shape
    counts = {}
    for band in ("standard", "thin"):
        run = mslnet("detect", source, "-o", tmp_path / f"{band}.json", "--band", band, "-q")
        assert run.returncode == 0, run.stderr
        counts[band] = json.loads((tmp_path / f"{band}.json").read_text())["n_sharp"]
    assert 0 < counts["thin"] < counts["standard"], counts


def test_thin_band_of_a_model_without_one_is_bad_input(shape, tmp_path):
    import torch

    from mslcore.config import DetectConfig
    from mslcore.model import MSLNet, save_model

    _, source = shape
    torch.manual_seed(0)
    config = DetectConfig()
    model = tmp_path / "standard-only.pt"
    net = MSLNet(config.scales, len(config.features), n_extra=config.extra_width, thin_head=False)
    save_model(model, net, config, {"name": "standard-only", "version": "0", "threshold": 0.5})
    run = mslnet("detect", source, "-o", tmp_path / "o.ply", "--band", "thin", "--model", model)
    assert run.returncode == 2 and "Traceback" not in run.stderr
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and "no thin-band output" in lines[0], run.stderr
    assert not (tmp_path / "o.ply").exists()
    assert mslnet("detect", source, "-o", tmp_path / "o.ply", "--band", "wide").returncode == 2


def test_an_unwritable_output_is_a_clear_error(shape, tmp_path):
    _, source = shape
    run = mslnet("detect", source, "-o", tmp_path / "missing" / "out.ply", "-q")
    assert run.returncode == 2 and "cannot write" in run.stderr and "Traceback" not in run.stderr


def test_help_is_fast_because_torch_loads_lazily():
    code = "import sys; from mslcore.cli import build_parser; build_parser(); print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
    assert mslnet("--help").returncode == 0


def test_detect_never_loads_the_training_or_evaluation_harness(shape, tmp_path):
    _, source = shape
    code = (
        "import sys; from mslcore.cli import main; "
        f"status = main(['detect', {str(source)!r}, '-o', {str(tmp_path / 'o.ply')!r}, '-q']); "
        "print(status, sorted(m for m in sys.modules if m.startswith("
        "('mslcore.training', 'mslcore.evaluation'))))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "0 []"


def test_train_writes_a_checkpoint_and_card_that_detect_can_use(tmp_path, shape):
    cloud, source = shape
    model = tmp_path / "tiny.pt"
    run = mslnet(
        "train",
        "-o",
        model,
        "--shapes",
        3,
        "--epochs",
        2,
        "--validation-shapes",
        2,
        "--threshold-shapes",
        2,
        "--hidden",
        "16,8",
        "--lr",
        "2e-3",
        "--quiet",
    )
    assert run.returncode == 0, run.stderr
    card = json.loads(model.with_suffix(".json").read_text())
    assert card["command"].startswith("mslnet train")
    assert 0.0 < card["threshold"] < 1.0 and len(card["history"]) >= 1
    assert 0.0 < card["thin"]["threshold"] < 1.0 and card["thin"]["band"] == 0.5
    run = mslnet("detect", source, "-o", tmp_path / "o.npz", "--model", model, "--quiet")
    assert run.returncode == 0, run.stderr
    assert len(np.load(tmp_path / "o.npz")["sharp"]) == len(cloud.points)
    # re-pick its thresholds on other validation clouds: the card changes, the weights don't
    weights = torch.load(model, weights_only=True)["state_dict"]
    run = mslnet("threshold", model, "--shapes", 3, "--quiet")
    assert run.returncode == 0, run.stderr
    card = json.loads(model.with_suffix(".json").read_text())
    assert card["threshold_command"].startswith("mslnet threshold")
    assert "3 whole validation clouds" in card["validation"]["thresholds"]
    assert 0.0 < card["threshold"] < 1.0 and 0.0 < card["thin"]["threshold"] < 1.0
    after = torch.load(model, weights_only=True)
    assert after["card"] == card
    assert all(torch.equal(weights[k], after["state_dict"][k]) for k in weights)
    run = mslnet("threshold", tmp_path / "missing.pt")
    assert run.returncode == 2 and "not found" in run.stderr and "Traceback" not in run.stderr

    # distillation: a student learns the trained model's probabilities mixed with the labels
    student = tmp_path / "student.pt"
    common = ("--shapes", 2, "--epochs", 1, "--validation-shapes", 2, "--threshold-shapes", 2)
    run = mslnet("train", "-o", student, *common, "--hidden", "8", "--teacher", model, "-q")
    assert run.returncode == 0, run.stderr
    taught = json.loads(student.with_suffix(".json").read_text())
    assert taught["teacher"] == {
        "file": "tiny.pt",
        "command": card["command"],
        "networks": 1,
        "mix": 0.7,
    }
    run = mslnet("train", "-o", student, *common, "--teacher", tmp_path / "none.pt", "-q")
    assert run.returncode == 2 and "not found" in run.stderr and "Traceback" not in run.stderr
    run = mslnet("train", "-o", student, *common, "--teacher", model, "--normals", "pca", "-q")
    assert run.returncode == 2 and "normals" in run.stderr and "Traceback" not in run.stderr


def test_train_refuses_an_unknown_sampling_before_any_data(tmp_path):
    run = mslnet("train", "-o", tmp_path / "m.pt", "--samplings", "uniform,poisson", "-q")
    assert run.returncode == 2 and "samplings" in run.stderr and "Traceback" not in run.stderr
    assert not (tmp_path / "m.pt").exists()


def test_bench_reports_stage_times_and_the_kdtree_ratio(tmp_path):
    run = mslnet("bench", "--sizes", "3000", "--repeats", 1, "--json", tmp_path / "b.json")
    assert run.returncode == 0, run.stderr
    result = json.loads((tmp_path / "b.json").read_text())[0]
    assert result["n_points"] == 3000 and result["ratio_to_kdtree"] > 1
    assert {"read", "graph", "inference", "write"} <= set(result["stages"])
    assert "| points |" in run.stdout


def test_ensemble_averages_models_and_picks_thresholds_on_unseen_seeds(tmp_path, shape):
    from mslcore.config import DetectConfig
    from mslcore.model import MSLNet, save_model

    config = DetectConfig(
        scales=(8,), features=("cnc",), eigenvalues=False, roughness=False, edge_fit=False
    )
    for seed in (1, 2):
        torch.manual_seed(seed)
        net = MSLNet(scales=(8,), n_features=1, hidden=(8,), embed=4, thin_head=True)
        training = {"seed": seed, "noise_levels": [0.0]}
        card = {"name": "tiny", "training": training, "thin": {"band": 0.5}}
        save_model(tmp_path / f"s{seed}.pt", net, config, card)
    out = tmp_path / "both.pt"
    run = mslnet("ensemble", tmp_path / "s1.pt", tmp_path / "s2.pt", "-o", out, "--shapes", 2, "-q")
    assert run.returncode == 0, run.stderr
    assert f"wrote {out}" in run.stderr
    card = json.loads(out.with_suffix(".json").read_text())
    assert [m["file"] for m in card["members"]] == ["s1.pt", "s2.pt"]
    assert card["training"]["seed"] == 3  # thresholds on validation seeds neither member saw
    assert "seeds 903000-903001" in card["validation"]["thresholds"]
    assert 0.0 < card["threshold"] < 1.0 and 0.0 < card["thin"]["threshold"] < 1.0
    assert len(torch.load(out, weights_only=True)["members"]) == 2
    cloud, source = shape
    run = mslnet("detect", source, "-o", tmp_path / "o.npz", "--model", out, "-q")
    assert run.returncode == 0, run.stderr
    assert len(np.load(tmp_path / "o.npz")["sharp"]) == len(cloud.points)

    # members that describe points differently, or one model alone: one line, exit 2
    other = DetectConfig(scales=(8,), features=("cnc",), eigenvalues=False, roughness=False)
    net = MSLNet(scales=(8,), n_features=1, hidden=(8,), embed=4, n_extra=other.extra_width)
    save_model(tmp_path / "other.pt", net, other, {"name": "tiny"})
    run = mslnet("ensemble", tmp_path / "s1.pt", tmp_path / "other.pt", "-o", out, "-q")
    assert run.returncode == 2 and "edge_fit" in run.stderr and "Traceback" not in run.stderr
    run = mslnet("ensemble", tmp_path / "s1.pt", "-o", out, "-q")
    assert run.returncode == 2 and "two models or more" in run.stderr
    run = mslnet("ensemble", tmp_path / "s1.pt", tmp_path / "missing.pt", "-o", out, "-q")
    assert run.returncode == 2 and "not found" in run.stderr


def test_a_folder_or_a_fifo_as_input_is_named_for_what_it_is(tmp_path):
    import os

    os.mkfifo(tmp_path / "pipe.xyz")
    for given, reason in ((tmp_path, "is a folder"), (tmp_path / "pipe.xyz", "not a regular")):
        run = mslnet("detect", given, "-o", tmp_path / "out.ply")
        assert run.returncode == 2 and reason in run.stderr, run.stderr
        assert run.stderr.count("\n") == 1 and "Traceback" not in run.stderr


def test_floating_point_warnings_do_not_reach_the_users_screen(tmp_path):
    """A mesh whose coordinates overflow every area: one line, the reason, nothing else."""
    mesh = tmp_path / "huge.obj"
    mesh.write_text("v 0 0 0\nv 1e300 0 0\nv 0 1e300 0\nv 0 0 1e300\nf 1 2 3\nf 1 3 4\n")
    run = mslnet("detect", mesh, "--mesh-sampling", "surface", "-o", tmp_path / "out.ply")
    assert run.returncode == 2, run.stderr
    assert run.stderr.count("\n") == 1 and "Warning" not in run.stderr, run.stderr


# -- --out-dir refuses, with one line and exit 2 before any work, what would lose a file
# silently: a folder that cannot be made, two inputs written to one output, an output that is
# its own input
@pytest.fixture()
def small_cloud(tmp_path):
    points, _ = cube_points(2000, 0)
    path = tmp_path / "a.xyz"
    np.savetxt(path, points, fmt="%.6f")
    return path


def _one_line(run):
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mslnet: error: "), run.stderr
    assert "unexpected" not in lines[0], lines[0]
    return lines[0]


def test_an_out_dir_that_is_a_file_is_a_bad_input(small_cloud, tmp_path):
    (tmp_path / "taken").write_text("not a folder")
    for where in (tmp_path / "taken", tmp_path / "taken" / "sub"):
        run = mslnet("detect", small_cloud, "--out-dir", where, "-q")
        assert run.returncode == 2, run.stderr
        assert "cannot create --out-dir" in _one_line(run)


def test_two_inputs_with_one_output_name_are_refused_before_any_work(small_cloud, tmp_path):
    other = tmp_path / "b"
    other.mkdir()
    second = other / "a.npy"
    np.save(second, np.loadtxt(small_cloud))
    run = mslnet("detect", small_cloud, second, "--out-dir", tmp_path / "out", "--format", "json")
    assert run.returncode == 2, run.stderr
    assert "would both be written to" in _one_line(run)
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


def test_a_curves_file_that_is_another_files_output_or_an_input_is_refused(small_cloud, tmp_path):
    """``a.curves.xyz a.xyz --out-dir D --curves json --format json``: a.xyz's curves replaced
    a.curves.xyz's output D/a.curves.json, exit 0; ``t.curves.obj -o t.ply --curves obj``
    wrote its curves over its input."""
    twin = tmp_path / "a.curves.xyz"
    twin.write_bytes(small_cloud.read_bytes())
    out = tmp_path / "out"
    run = mslnet(
        "detect", twin, small_cloud, "--out-dir", out, "--format", "json", "--curves", "json"
    )
    assert run.returncode == 2, run.stderr
    assert "would both be written to" in _one_line(run) and "a.curves.json" in run.stderr
    assert not out.exists()
    mesh = tmp_path / "t.curves.obj"
    mesh.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 3 4\nf 1 2 4\nf 2 3 4\n")
    before = mesh.read_bytes()
    run = mslnet("detect", mesh, "-o", tmp_path / "t.ply", "--curves", "obj", "-q")
    assert run.returncode == 2, run.stderr
    assert "the curves file" in _one_line(run) and "is the input itself" in run.stderr
    assert mesh.read_bytes() == before and not (tmp_path / "t.ply").exists()


def _broken_checkpoint(path, **changes):
    """The shipped checkpoint with ``changes`` to its entries (None: the entry removed)."""
    from mslcore.model import DEFAULT_MODEL

    stored = torch.load(DEFAULT_MODEL, weights_only=True)
    for key, value in changes.items():
        stored.pop(key) if value is None else stored.__setitem__(key, value)
    torch.save(stored, path)
    return path


def _detect_with_model(cloud, model, out, capsys) -> str:
    """``mslnet detect cloud -o out --model model`` in this process: it must refuse (exit 2,
    no output); its stderr line."""
    from mslcore.cli import main

    assert main(["detect", str(cloud), "-o", str(out), "--model", str(model), "-q"]) == 2
    assert not out.exists()
    return capsys.readouterr().err.strip()


@pytest.mark.parametrize("config", [None, "nonsense", {"scales": 5}], ids=["none", "str", "int"])
def test_a_checkpoint_with_a_broken_config_is_a_bad_input(small_cloud, tmp_path, capsys, config):
    """A checkpoint without its config, or with one that is not a dict of the right values,
    ended 'unexpected KeyError' / 'AttributeError' / 'TypeError', exit 1."""
    model = _broken_checkpoint(tmp_path / "m.pt", config=config)
    line = _detect_with_model(small_cloud, model, tmp_path / "o.json", capsys)
    assert line.count("\n") == 0 and "is not an mslnet checkpoint (its config" in line, line


def test_a_checkpoint_with_nan_weights_is_a_bad_input(small_cloud, tmp_path, capsys):
    """Its PLY output was written, exit 0, with sharpness NaN on 1922 of 2000 points and none
    sharp; its JSON output ended 'unexpected ValueError: Out of range float values', exit 1."""
    from mslcore.model import DEFAULT_MODEL

    state = torch.load(DEFAULT_MODEL, weights_only=True)["state_dict"]
    first = next(iter(state))
    state[first] = torch.full_like(state[first], float("nan"))
    model = _broken_checkpoint(tmp_path / "m.pt", state_dict=state)
    line = _detect_with_model(small_cloud, model, tmp_path / "o.ply", capsys)
    assert line.count("\n") == 0 and "weights hold NaN or infinite values" in line, line


def test_a_plain_pickle_as_model_is_one_line_and_never_run(small_cloud, tmp_path, capsys):
    """A pickle that is no checkpoint was refused, but torch's UserWarning on its protocol
    came first (three lines on stderr), and the reason advised loading it with
    ``weights_only=False``, which runs its code."""
    import pickle

    model = tmp_path / "m.pt"
    model.write_bytes(pickle.dumps(subprocess.CompletedProcess(["x"], 0), protocol=4))
    import warnings

    from mslcore.cli import main

    argv = ["detect", str(small_cloud), "-o", str(tmp_path / "o.ply"), "--model", str(model)]
    with warnings.catch_warnings(record=True) as shown:  # what a terminal would show
        warnings.simplefilter("always")
        assert main([*argv, "-q"]) == 2
    assert [str(w.message) for w in shown] == []
    line = capsys.readouterr().err.strip()
    assert line.count("\n") == 0, line
    assert "is not an mslnet checkpoint (a pickle of more than tensors" in line, line


@pytest.mark.parametrize("command", ["train", "ensemble"])
def test_train_and_ensemble_refuse_an_output_they_cannot_write_before_any_work(
    tmp_path, capsys, command
):
    """``train -o missing/m.pt`` generated, trained and picked thresholds (47 s at --shapes 2
    --epochs 1 --threshold-shapes 2; hours at the defaults), then ended 'unexpected
    FileNotFoundError', exit 1; ``ensemble`` picked its thresholds first, then exit 2."""
    from mslcore.cli import main
    from mslcore.model import DEFAULT_MODEL

    output = str(tmp_path / "missing" / "m.pt")
    argv = {
        "train": ["train", "-o", output, "--shapes", "2", "--epochs", "1"],
        "ensemble": ["ensemble", str(DEFAULT_MODEL), str(DEFAULT_MODEL), "-o", output],
    }[command]
    assert main([*argv, "--threshold-shapes" if command == "train" else "--shapes", "2"]) == 2
    line = capsys.readouterr().err.strip()
    assert line == f"mslnet: error: cannot write {output}: its folder {tmp_path / 'missing'} " + (
        "does not exist"
    )


def test_an_output_that_is_its_own_input_is_refused_and_the_input_kept(tmp_path):
    points, _ = cube_points(2000, 0)
    path = tmp_path / "a.ply"
    header = "ply\nformat ascii 1.0\nelement vertex 2000\n"
    header += "property float x\nproperty float y\nproperty float z\nend_header\n"
    path.write_text(header + "\n".join(" ".join(f"{v:.6f}" for v in p) for p in points) + "\n")
    before = path.read_bytes()
    run = mslnet("detect", "a.ply", "--out-dir", ".", "-q", cwd=tmp_path)
    assert run.returncode == 2, run.stderr
    assert "is an input" in _one_line(run)
    assert path.read_bytes() == before


def test_a_curves_file_that_cannot_be_written_is_named_not_its_output(
    small_cloud, tmp_path, capsys
):
    from mslcore.cli import main

    (tmp_path / "o.curves.obj").mkdir()  # a folder where the curves go
    out = tmp_path / "o.json"
    assert main(["detect", str(small_cloud), "-o", str(out), "--curves", "obj", "-q"]) == 2
    line = capsys.readouterr().err.strip()
    assert line.count("\n") == 0 and line.startswith("mslnet: error: cannot write the curves")
    assert "o.curves.obj" in line, line
    assert json.loads(out.read_text())["n_points"] == 2000


def test_an_output_that_is_its_input_is_refused_and_the_input_kept(small_cloud, capsys):
    """``-o`` naming the input (or a link to it) replaced the scan with its labels (a LAS
    scan's sharp points lose their class); ``--out-dir`` refused it already."""
    from mslcore.cli import main

    before = small_cloud.read_bytes()
    link = small_cloud.with_name("link.xyz")
    link.symlink_to(small_cloud.name)
    for output in (small_cloud, link):
        assert main(["detect", str(small_cloud), "-o", str(output), "--format", "ply"]) == 2
        line = capsys.readouterr().err.strip()
        assert "is the input itself" in line and line.count("\n") == 0, line
    assert small_cloud.read_bytes() == before


def test_a_file_of_no_known_format_is_told_to_take_an_extension(tmp_path, capsys):
    from mslcore.cli import main

    source = tmp_path / "scan"
    source.write_bytes(b"\x00\x01 not a cloud")
    assert main(["detect", str(source), "-o", str(tmp_path / "o.ply")]) == 2
    line = capsys.readouterr().err.strip()
    assert "format=" not in line and ".ply" in line, line  # mslnet detect has no format=


@pytest.mark.parametrize(
    "argv",
    [
        ["bench", "--sizes", "0"],  # was "unexpected CalledProcessError", exit 1
        ["bench", "--sizes", "abc"],  # was "unexpected ValueError", exit 1
        ["train", "--lr", "-1"],  # trained uphill, silently
        ["train", "--lr", "0"],
        ["train", "--hidden", "0,-1"],  # failed after minutes of shape generation
        ["train", "--hard-negatives", "1.5"],
        ["eval", "--shapes", "0"],  # ran every shape of every set (0 read as "all")
        ["eval", "--calibration-shapes", "-1"],
        ["eval", "--workers", "0"],
    ],
    ids=[
        "sizes_0",
        "sizes_text",
        "lr_negative",
        "lr_0",
        "hidden",
        "hard_negatives",
        "eval_shapes_0",
        "eval_calibration_negative",
        "eval_workers_0",
    ],
)
def test_a_bad_number_is_refused_by_the_parser_before_any_work(argv, capsys):
    from mslcore.cli import main

    with pytest.raises(SystemExit) as stopped:
        main(argv)
    assert stopped.value.code == 2
    assert f"argument {argv[1]}" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        (["bench", "--sizes", "50"], "a cloud needs 97 points or more"),
        (["bench", "--sizes", "2000", "--json", "{missing}/b.json"], "its folder"),
    ],
    ids=["sizes_50", "json_folder_missing"],
)
def test_bench_refuses_what_it_cannot_run_or_write_before_any_work(tmp_path, capsys, argv, says):
    """``--sizes 50`` (a cloud smaller than the largest neighbourhood) ended 'unexpected
    CalledProcessError', exit 1; ``--json missing/b.json`` ran the benchmark, printed it and
    ended 'unexpected FileNotFoundError', exit 1."""
    from mslcore.cli import main

    argv = [a.replace("{missing}", str(tmp_path / "missing")) for a in argv]
    assert main(argv) == 2
    line = capsys.readouterr().err.strip()
    assert line.startswith("mslnet: error: ") and says in line and "\n" not in line, line


@pytest.mark.parametrize("where", ["output", "cache"])
def test_eval_refuses_an_output_or_cache_it_cannot_write_before_any_work(tmp_path, capsys, where):
    """``-o a-file/sub`` ended 'unexpected NotADirectoryError', exit 1, and ``--cache
    a-file/c.json`` alike (``--cache /proc/c`` once the baselines were calibrated)."""
    from mslcore.cli import main

    (tmp_path / "a-file").write_text("not a folder")
    argv = ["eval", "--quick", "--no-plots", "-q", "-o"]
    if where == "output":
        argv += [str(tmp_path / "a-file" / "sub")]
    else:
        argv += [str(tmp_path / "out"), "--cache", str(tmp_path / "a-file" / "c.json")]
    assert main(argv) == 2
    line = capsys.readouterr().err.strip()
    says = "cannot create -o" if where == "output" else "cannot create --cache"
    assert line.startswith("mslnet: error: ") and says in line and "\n" not in line, line


def test_an_interrupt_inside_a_compiled_kernel_still_reads_as_one(capsys):
    """A signal whose handler runs inside a numba dispatcher comes out as SystemError ("returned
    a result with an exception set"), the interrupt its cause: it read "unexpected
    SystemError", exit 1, for a SIGTERM during training."""
    from mslcore.cli import exit_for_interruption
    from mslcore.cli.common import Terminated

    for cause, status in ((Terminated(15), 143), (KeyboardInterrupt(), 130)):
        wrapped = SystemError("CPUDispatcher(<function k>) returned a result with an exception set")
        wrapped.__cause__ = cause
        assert exit_for_interruption(wrapped) == status
    assert exit_for_interruption(SystemError("a real bug")) is None
    assert capsys.readouterr().err.count("\n") == 2  # one line each


def test_a_closed_stderr_does_not_stop_the_detection(small_cloud, tmp_path, monkeypatch):
    """``mslnet detect ... 2>&1 | head -1``: once the reader is gone, the progress bar's or the
    summary's next write raised BrokenPipeError, which ended the run (exit 1), before its
    output was written where the bar wrote first."""
    import contextlib
    import os

    from mslcore.cli import main

    reader, writer = os.pipe()
    os.close(reader)  # the reader left before the first byte
    broken = open(writer, "w", buffering=1)  # noqa: SIM115 (closed below)
    monkeypatch.setattr(sys, "stderr", broken)
    out = tmp_path / "o.ply"
    try:
        assert main(["detect", str(small_cloud), "-o", str(out)]) == 0
    finally:
        monkeypatch.undo()
        with contextlib.suppress(OSError):
            broken.close()
    assert PlyData.read(str(out))["vertex"].count == 2000
