"""Tracing sharp points into curves: on generated parts with exact edges, through the writers
(read back by real readers: json, trimesh, ezdxf) and through the command line."""

import json
import subprocess
import sys

import ezdxf
import numpy as np
import pytest
import trimesh

from mslcore import InputError, trace_curves
from mslcore.curves_io import CURVE_FORMATS, curves_path, write_curves
from mslcore.evaluation.curve_eval import curve_metrics, true_curves
from mslcore.pipeline import detect
from mslcore.result import Detection
from mslcore.training.synthetic import TEST_SETS, make_cloud


@pytest.fixture(scope="module")
def part():
    """A generated 10k-point part, its detection and its curves."""
    cloud = make_cloud(TEST_SETS["clean"]["seeds"][5], n_points=10_000)
    detection = detect(cloud.points)
    return cloud, detection, trace_curves(cloud.points, detection)


def _labeled(points, sharp):
    """A Detection whose sharp points are ``sharp`` (for geometry with known curves)."""
    n = len(points)
    return Detection(
        points=points,
        normals=np.tile([0.0, 0.0, 1.0], (n, 1)).astype(np.float32),
        sharpness=sharp.astype(np.float32),
        labels=sharp,
        threshold=0.5,
        spacing=None,
    )


def test_traced_curves_lie_on_the_true_edges(part):
    cloud, detection, curves = part
    assert curves.spacing == pytest.approx(detection.spacing)
    assert 0 < len(curves) and {c.kind for c in curves} <= {"line", "arc", "circle", "polyline"}
    scores = curve_metrics(curves, cloud.sharp_segments, cloud.spacing)
    assert scores["accuracy_h"] < 0.6
    assert scores["completeness"] > 0.7
    explained = np.concatenate([c.indices for c in curves])
    assert np.isin(explained, np.flatnonzero(detection.labels)).all()
    assert len(np.unique(explained)) == len(explained)  # each point explained once


def test_a_cloud_holding_every_point_twice_gives_the_same_curves(part):
    """Copies share their first copy's answer (``detect``), and are traced once: the same
    curves, each explaining both copies of its points."""
    cloud, _, curves = part
    twice = np.vstack([cloud.points, cloud.points])
    doubled = trace_curves(twice, detect(twice))
    assert len(doubled) == len(curves)
    n = len(cloud.points)
    for a, b in zip(doubled, curves):
        np.testing.assert_array_equal(a.points, b.points)
        np.testing.assert_array_equal(a.indices, np.concatenate([b.indices, b.indices + n]))


def test_a_box_frame_gives_twelve_lines_and_eight_corners():
    rng = np.random.default_rng(0)
    h = 0.01
    # 3 points per h, evenly spread with jitter, in a tube about 1 h thick around each of a
    # cube's 12 edges
    corners = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
    edges = [
        (a, b)
        for a in range(8)
        for b in range(a + 1, 8)
        if np.abs(corners[a] - corners[b]).sum() == 1
    ]
    parts = []
    for a, b in edges:
        t = (np.arange(300) + rng.uniform(0, 1, 300)) / 300
        offset = rng.normal(scale=0.4 * h, size=(300, 3))
        parts.append(corners[a] + t[:, None] * (corners[b] - corners[a]) + offset)
    points = np.concatenate(parts)
    curves = trace_curves(points, _labeled(points, np.ones(len(points), bool)), spacing=h)
    lines = [c for c in curves if c.kind == "line"]
    assert len(lines) == 12 and len(curves) == 12
    assert len(curves.corners) == 8
    assert np.abs(np.sort(curves.corners, axis=0) - np.sort(corners, axis=0)).max() < 3 * h
    for c in lines:
        assert c.length == pytest.approx(1.0, abs=4 * h)


def test_a_circle_is_one_closed_circle_with_its_centre_and_radius():
    rng = np.random.default_rng(1)
    h, radius = 0.01, 0.3
    angle = rng.uniform(0, 2 * np.pi, 600)
    points = np.column_stack([radius * np.cos(angle), radius * np.sin(angle), np.zeros(600)])
    points += rng.normal(scale=0.3 * h, size=points.shape)
    curves = trace_curves(points, _labeled(points, np.ones(600, bool)), spacing=h)
    assert len(curves) == 1
    circle = curves.curves[0]
    assert circle.kind == "circle" and circle.closed
    assert circle.radius == pytest.approx(radius, abs=h)
    assert np.linalg.norm(circle.center) < h
    assert abs(abs(circle.normal[2]) - 1) < 1e-3


def _tube(a, b, h, rng, per_h=3):
    """Points along the segment a-b, ``per_h`` per h with jitter, in a tube about 1 h thick."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    n = max(int(per_h * np.linalg.norm(b - a) / h), 2)
    t = (np.arange(n) + rng.uniform(0, 1, n)) / n
    return a + t[:, None] * (b - a) + rng.normal(scale=0.4 * h, size=(n, 3))


def _corners_of(curves, k):
    """(curve, side) pairs of the curves that end at corner ``k``."""
    return [(c, side) for c in curves for side in (0, 1) if c.corners[side] == k]


@pytest.mark.parametrize("gap", [2.0, 7.0])
def test_a_gap_in_a_straight_edge_is_bridged_into_one_line(gap):
    rng = np.random.default_rng(2)
    h = 0.01
    points = np.vstack(
        [_tube([0, 0, 0], [0.5, 0, 0], h, rng), _tube([0.5 + gap * h, 0, 0], [1, 0, 0], h, rng)]
    )
    curves = trace_curves(points, _labeled(points, np.ones(len(points), bool)), spacing=h)
    assert len(curves) == 1 and curves.curves[0].kind == "line"
    assert curves.curves[0].length == pytest.approx(1.0, abs=3 * h)


def test_edges_side_by_side_are_not_bridged_across_a_long_gap():
    rng = np.random.default_rng(3)
    h = 0.01
    # the second half runs 4 h beside the first's line, 7 h on: two edges, not one
    points = np.vstack(
        [_tube([0, 0, 0], [0.5, 0, 0], h, rng), _tube([0.57, 0.04, 0], [1, 0.04, 0], h, rng)]
    )
    curves = trace_curves(points, _labeled(points, np.ones(len(points), bool)), spacing=h)
    assert len(curves) == 2


@pytest.mark.parametrize(("offset", "paired"), [(0.0, True), (0.04, False)])
def test_fitted_free_ends_facing_across_a_gap_are_paired(offset, paired):
    from mslcore.curve_fit import bridge_free_ends
    from mslcore.curves import Curve

    h = 0.01
    ends = [([0, 0, 0], [0.5, 0, 0]), ([0.56, offset, 0], [1, offset, 0])]  # 6 h on
    fitted = [Curve(np.array(e, dtype=float), False, "line", np.arange(2)) for e in ends]
    curves = [(np.arange(2), False, (-1, -1)) for _ in ends]
    cos = np.cos(np.radians([30.0, 40.0]))
    corners = bridge_free_ends(
        curves, fitted, np.zeros((0, 3)), h=h, gap=10.0, cos_gap=cos[0], cos_corner=cos[1]
    )
    if paired:  # a corner of their own between them, for merge_smooth to join through
        assert np.allclose(corners, [[0.53, 0, 0]])
        assert [c.corners for c in fitted] == [(-1, 0), (0, -1)] == [c[2] for c in curves]
    else:  # 4 h beside the first's line: two edges
        assert len(corners) == 0 and [c.corners for c in fitted] == [(-1, -1)] * 2


def test_three_edges_stopping_short_of_a_cube_corner_meet_at_it():
    rng = np.random.default_rng(4)
    h = 0.01
    # the last 3 h before the corner undetected on each edge, as near a real corner
    points = np.vstack([_tube(3 * h * e, 0.4 * e, h, rng) for e in np.eye(3)])
    curves = trace_curves(points, _labeled(points, np.ones(len(points), bool)), spacing=h)
    assert len(curves) == 3 and len(curves.corners) == 1
    assert np.linalg.norm(curves.corners[0]) < h
    assert len(_corners_of(curves, 0)) == 3
    for c in curves:
        assert c.kind == "line" and c.length == pytest.approx(0.4, abs=h)


def test_an_edge_ending_short_of_another_meets_it_at_a_t_junction():
    rng = np.random.default_rng(5)
    h = 0.01
    through = _tube([-0.3, 0, 0], [0.3, 0, 0], h, rng)
    stem = _tube([0, 3 * h, 0], [0, 0.3, 0], h, rng)
    points = np.vstack([through, stem])
    curves = trace_curves(points, _labeled(points, np.ones(len(points), bool)), spacing=h)
    assert len(curves.corners) == 1 and np.linalg.norm(curves.corners[0]) < h
    assert len(curves) == 3 and len(_corners_of(curves, 0)) == 3
    assert sorted(round(c.length / 0.3, 1) for c in curves) == [1.0, 1.0, 1.0]


def test_a_hole_a_few_h_across_is_one_circle():
    rng = np.random.default_rng(6)
    h, radius = 0.01, 0.025  # 5 h across: too tight for the chains' turn test
    angle = rng.uniform(0, 2 * np.pi, 50)
    points = np.column_stack([radius * np.cos(angle), radius * np.sin(angle), np.zeros(50)])
    points += rng.normal(scale=0.2 * h, size=points.shape)
    curves = trace_curves(points, _labeled(points, np.ones(50, bool)), spacing=h)
    assert len(curves) == 1 and curves.curves[0].kind == "circle"
    assert curves.curves[0].radius == pytest.approx(radius, abs=0.3 * h)


def test_a_free_end_is_led_on_by_points_below_the_threshold():
    rng = np.random.default_rng(7)
    h = 0.01
    points = np.vstack(
        [_tube([0, 0, 0], [0.8, 0, 0], h, rng), _tube([0.8, 0, 0], [0.84, 0, 0], h, rng)]
    )
    sharp = np.arange(len(points)) < len(points) - 12
    detection = _labeled(points, sharp)
    detection.sharpness = np.where(sharp, 1.0, 0.4).astype(np.float32)  # threshold 0.5
    curves = trace_curves(points, detection, spacing=h)
    assert len(curves) == 1 and curves.curves[0].length == pytest.approx(0.84, abs=h)
    assert np.isin(curves.curves[0].indices, np.flatnonzero(sharp)).all()


def test_no_sharp_points_give_no_curves_and_bad_input_is_refused(part):
    cloud, detection, _ = part
    none = _labeled(cloud.points, np.zeros(len(cloud.points), bool))
    empty = trace_curves(cloud.points, none, spacing=cloud.spacing)
    assert len(empty) == 0 and empty.corners.shape == (0, 3)
    with pytest.raises(InputError, match="differ in length"):
        trace_curves(cloud.points[:10], detection)
    with pytest.raises(InputError, match="gap"):
        trace_curves(cloud.points, detection, gap=-1)


def test_true_curves_split_a_square_at_its_corners():
    square = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    segments = np.stack([square, np.roll(square, -1, axis=0)], axis=1)
    truth = true_curves(segments)
    assert truth.n_curves == 4 and len(truth.corners) == 4


def test_every_format_is_read_back_by_a_real_reader(part, tmp_path):
    _, _, curves = part
    for fmt in CURVE_FORMATS:
        write_curves(tmp_path / f"part.curves.{fmt}", curves)
    data = json.loads((tmp_path / "part.curves.json").read_text())
    assert len(data["curves"]) == len(curves) and len(data["corners"]) == len(curves.corners)
    first = data["curves"][0]
    assert {"kind", "closed", "points", "indices"} <= set(first)
    np.testing.assert_allclose(first["points"], curves.curves[0].points, atol=1e-8)

    geo = json.loads((tmp_path / "part.curves.geojson").read_text())
    assert geo["type"] == "FeatureCollection"
    lines = [f for f in geo["features"] if f["geometry"]["type"] == "LineString"]
    assert len(lines) == len(curves)
    assert all(len(xyz) == 3 for f in lines for xyz in f["geometry"]["coordinates"])

    doc = ezdxf.readfile(tmp_path / "part.curves.dxf")
    polylines = doc.modelspace().query("POLYLINE")
    assert len(polylines) == len(curves) and all(p.is_3d_polyline for p in polylines)
    assert len(doc.modelspace().query("POINT")) == len(curves.corners)
    np.testing.assert_allclose(
        [tuple(v.dxf.location) for v in polylines[0].vertices], curves.curves[0].points, atol=1e-9
    )

    # trimesh reads the vertices (it skips OBJ's `l` elements); the `l` lines index them
    obj = trimesh.load(tmp_path / "part.curves.obj", process=False)
    vertices = np.asarray(obj.vertices)
    n_curve_vertices = sum(len(c.points) for c in curves)
    assert len(vertices) == n_curve_vertices + len(curves.corners)
    text = (tmp_path / "part.curves.obj").read_text().splitlines()
    polylines = [[int(i) - 1 for i in line.split()[1:]] for line in text if line.startswith("l ")]
    assert len(polylines) == len(curves)
    for ids, curve in zip(polylines, curves):
        ring = np.vstack([curve.points, curve.points[:1]]) if curve.closed else curve.points
        np.testing.assert_allclose(vertices[ids], ring, atol=1e-6)


def test_curves_path_sits_beside_the_output():
    assert curves_path("out/part.sharp.ply", "json").as_posix() == "out/part.sharp.curves.json"
    assert curves_path("D/part.ply", "dxf").as_posix() == "D/part.curves.dxf"


def test_cli_writes_curves_beside_each_output(part, tmp_path):
    cloud, _, _ = part
    source = tmp_path / "part.npy"
    np.save(source, cloud.points)

    def mslnet(*args):
        return subprocess.run(
            [sys.executable, "-m", "mslcore.cli", *map(str, args)],
            capture_output=True,
            text=True,
            timeout=300,
        )

    run = mslnet("detect", source, "-o", tmp_path / "part.sharp.ply", "--curves", "json")
    assert run.returncode == 0, run.stderr
    data = json.loads((tmp_path / "part.sharp.curves.json").read_text())
    assert data["curves"] and "curves" in run.stderr
    run = mslnet("detect", source, "--out-dir", tmp_path / "D", "--curves", "dxf", "-q")
    assert run.returncode == 0, run.stderr
    assert len(ezdxf.readfile(tmp_path / "D" / "part.curves.dxf").modelspace().query("POLYLINE"))
    run = mslnet("detect", source, "-o", tmp_path / "x.ply", "--curves", "svg")
    assert run.returncode == 2


def test_eval_scores_curves_on_generated_sets(tmp_path):
    run = subprocess.run(
        [sys.executable, "-m", "mslcore.cli", "eval", "--quick", "--sets", "clean"]
        + ["--methods", "mslnet", "--curves", "--no-plots", "-q", "-o", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert run.returncode == 0, run.stderr
    tables = json.loads((tmp_path / "curves.json").read_text())["sets"]
    assert [t["set"] for t in tables] == ["clean"] and tables[0]["n_clouds"] == 2
    assert 0 <= tables[0]["row"]["completeness"] <= 1
    assert "| clean | 2 |" in (tmp_path / "results.md").read_text()


def test_the_support_floor_compares_float32_sharpness_as_float64_does():
    from mslcore.curves import _at_least

    values = np.random.default_rng(0).random(10_000).astype(np.float32)
    for floor in (0.2375, 1 / 3, float(np.float32(0.3)), 0.0, 1.0):
        at = np.float32(floor)
        values[:3] = [at, np.nextafter(at, np.float32(0)), np.nextafter(at, np.float32(1))]
        wide = values.astype(np.float64)
        assert np.array_equal(_at_least(values, floor), wide >= floor)
        assert np.array_equal(_at_least(wide, floor), wide >= floor)
