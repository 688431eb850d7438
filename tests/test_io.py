"""Tests of mslcore.io: every reader, the validation at the door, and the writers.

All fixtures are generated in code: points on the surface of a box, written with plyfile, laspy
or numpy, then read back through ``read_cloud``.
"""

from __future__ import annotations

import json
import os
import time

import laspy
import numpy as np
import pytest
import trimesh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from plyfile import PlyData, PlyElement

from mslcore import io
from mslcore.errors import InputError
from mslcore.result import Detection
from worker.warmup import warm_up_cloud

N = 200


def box_points(n: int = N, seed: int = 0) -> np.ndarray:
    """(n, 3) float64 points on the surface of a 2 x 1 x 0.5 box, in random order."""
    return warm_up_cloud(n, seed)


def unit_normals(n: int = N, seed: int = 1) -> np.ndarray:
    normals = np.random.default_rng(seed).normal(size=(n, 3))
    return (normals / np.linalg.norm(normals, axis=1, keepdims=True)).astype(np.float32)


def geo_points(n: int = N) -> np.ndarray:
    """Box points at georeferenced coordinates, on a 1 mm grid (exact in a 0.001-scale LAS)."""
    return np.round(box_points(n) * [40.0, 30.0, 10.0] + [5.0e5 + 50, 4.0e6 + 50, 120.0], 3)


def make_detection(points: np.ndarray, seed: int = 2, threshold: float = 0.6) -> Detection:
    n = len(points)
    sharpness = np.random.default_rng(seed).random(n).astype(np.float32)
    return Detection(
        points=np.asarray(points, dtype=np.float64),
        normals=unit_normals(n, seed + 1),
        sharpness=sharpness,
        labels=sharpness >= threshold,
        threshold=threshold,
        timings={"read": 0.5, "graph": 1.25},
        model={"name": "mslnet-test", "version": "0"},
    )


def rows_text(table: np.ndarray, separator: str = " ") -> str:
    return "\n".join(separator.join(f"{v:.17g}" for v in row) for row in table)


def write_ply_file(path, fields: dict[str, np.ndarray], *, text=False, faces=None, order="<"):
    n = len(next(iter(fields.values())))
    vertex = np.empty(n, dtype=[(name, values.dtype) for name, values in fields.items()])
    for name, values in fields.items():
        vertex[name] = values
    elements = [PlyElement.describe(vertex, "vertex")]
    if faces is not None:
        face = np.empty(len(faces), dtype=[("vertex_indices", "i4", (3,))])
        face["vertex_indices"] = faces
        elements.append(PlyElement.describe(face, "face"))
    PlyData(elements, text=text, byte_order=order).write(str(path))


def xyz_fields(points: np.ndarray) -> dict[str, np.ndarray]:
    return {axis: points[:, j] for j, axis in enumerate("xyz")}


def write_las_file(path, points: np.ndarray, *, point_format: int = 6, version: str = "1.4"):
    header = laspy.LasHeader(point_format=point_format, version=version)
    header.scales = [0.001, 0.001, 0.001]
    header.offsets = [5.0e5, 4.0e6, 0.0]
    las = laspy.LasData(header)
    las.x, las.y, las.z = points.T
    las.intensity = np.arange(len(points)) % 1000
    las.classification = np.full(len(points), 2)
    las.write(str(path))


def code_of(call) -> str:
    with pytest.raises(InputError) as caught:
        call()
    return caught.value.code


# ------------------------------------------------------------------------------------ formats


@pytest.mark.parametrize(
    ("name", "expected"),
    [("a.PLY", "ply"), ("a.las", "las"), ("a.laz", "laz"), ("a.csv", "xyz"), ("a.pts", "xyz")]
    + [("a.txt", "xyz"), ("a.npy", "npy"), ("a.npz", "npz"), ("a.off", "mesh")]
    + [("a.obj", "mesh"), ("a.stl", "mesh")],
)
def test_detect_format_from_the_extension(name, expected):
    assert io.detect_format(name) == expected


def test_detect_format_sniffs_files_without_extension(tmp_path):
    points = box_points()
    np.save(tmp_path / "c.npy", points)
    write_ply_file(tmp_path / "c.ply", xyz_fields(points))
    write_las_file(tmp_path / "c.las", geo_points())
    write_las_file(tmp_path / "c.laz", geo_points())
    (tmp_path / "c.xyz").write_text(rows_text(points))
    (tmp_path / "c.off").write_text(f"OFF\n{N} 0 0\n{rows_text(points)}\n")
    expected = {"npy": "npy", "ply": "ply", "las": "las", "laz": "laz", "xyz": "xyz", "off": "mesh"}
    for suffix, fmt in expected.items():
        upload = tmp_path / f"upload_{suffix}"
        upload.write_bytes((tmp_path / f"c.{suffix}").read_bytes())
        assert io.detect_format(upload) == fmt, suffix
        assert io.read_cloud(upload).n_points == N


def test_unknown_empty_and_missing_files(tmp_path):
    (tmp_path / "c.bin").write_bytes(b"\x00\x01\x02 not a cloud")
    (tmp_path / "e.ply").write_bytes(b"")
    assert code_of(lambda: io.read_cloud(tmp_path / "c.bin")) == "unknown_format"
    assert code_of(lambda: io.read_cloud(tmp_path / "e.ply")) == "empty"
    assert code_of(lambda: io.read_cloud(tmp_path / "absent.ply")) == "not_found"
    np.save(tmp_path / "c.npy", box_points())
    assert code_of(lambda: io.read_cloud(tmp_path / "c.npy", format="dwg")) == "unknown_format"
    assert code_of(lambda: io.read_cloud(tmp_path / "c.npy", mesh_sampling="faces")) == "bad_option"


@pytest.mark.parametrize(
    ("name", "expected"),
    [("o.ply", "ply"), ("o.JSON", "json"), ("o.npz", "npz"), ("o.las", "las"), ("o.laz", "laz")],
)
def test_output_format_for(name, expected):
    assert io.output_format_for(name) == expected


def test_output_format_for_refuses_other_extensions():
    assert io.output_format_for("result") == "ply"
    assert code_of(lambda: io.output_format_for("o.xyz")) == "unsupported_output"


# ------------------------------------------------------------------------------------ PLY input


@pytest.mark.parametrize(("text", "order"), [(False, "<"), (True, "<"), (False, ">")])
def test_read_ply_keeps_normals_properties_and_order(tmp_path, text, order):
    points = box_points().astype(np.float32)
    normals = unit_normals()
    red = (np.arange(N) % 256).astype(np.uint8)
    label = np.arange(N, dtype=np.int32) - 7
    fields = xyz_fields(points) | {"nx": normals[:, 0], "ny": normals[:, 1], "nz": normals[:, 2]}
    write_ply_file(
        tmp_path / "c.ply", fields | {"red": red, "label": label}, text=text, order=order
    )

    cloud = io.read_cloud(tmp_path / "c.ply")

    assert cloud.format == "ply"
    assert cloud.points.dtype == np.float64 and cloud.points.flags.c_contiguous
    np.testing.assert_array_equal(cloud.points, points)
    assert cloud.normals.dtype == np.float32
    np.testing.assert_array_equal(cloud.normals, normals)
    assert list(cloud.properties) == ["red", "label"]
    np.testing.assert_array_equal(cloud.properties["red"], red)
    np.testing.assert_array_equal(cloud.properties["label"], label)


def test_read_ply_mesh_as_vertices_or_surface_samples(tmp_path):
    points = box_points()
    faces = np.array([[0, 1, 2], [2, 3, 4], [5, 6, 7]])
    write_ply_file(tmp_path / "m.ply", xyz_fields(points), faces=faces)
    vertices = io.read_cloud(tmp_path / "m.ply")
    np.testing.assert_array_equal(vertices.points, points)
    assert vertices.normals is None
    sampled = io.read_cloud(tmp_path / "m.ply", mesh_sampling="surface", mesh_points=64, seed=3)
    assert sampled.points.shape == (64, 3) and sampled.normals.shape == (64, 3)
    again = io.read_cloud(tmp_path / "m.ply", mesh_sampling="surface", mesh_points=64, seed=3)
    np.testing.assert_array_equal(sampled.points, again.points)


def test_read_ply_without_coordinates_is_refused(tmp_path):
    write_ply_file(tmp_path / "c.ply", {"x": np.zeros(N), "y": np.zeros(N)})
    with pytest.raises(InputError, match="x, y, z"):
        io.read_cloud(tmp_path / "c.ply")


def test_truncated_binary_ply(tmp_path):
    write_ply_file(tmp_path / "c.ply", xyz_fields(box_points()))
    data = (tmp_path / "c.ply").read_bytes()
    (tmp_path / "cut.ply").write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="cut.ply") as caught:
        io.read_cloud(tmp_path / "cut.ply")
    assert caught.value.code == "truncated"


def test_too_large_is_refused_from_the_header(tmp_path, monkeypatch):
    write_ply_file(tmp_path / "c.ply", xyz_fields(box_points()))
    write_las_file(tmp_path / "c.las", geo_points())
    np.save(tmp_path / "c.npy", box_points())
    monkeypatch.setattr(io.cloud, "MAX_POINTS", N - 1)
    for name in ("c.ply", "c.las", "c.npy"):
        with pytest.raises(InputError, match=f"{N}") as caught:
            io.read_cloud(tmp_path / name, mesh_points=io.MIN_POINTS)
        assert caught.value.code == "too_large", name


# ------------------------------------------------------------------------------------ text input


def test_read_whitespace_table_with_header_comment(tmp_path):
    points = box_points()
    (tmp_path / "c.xyz").write_text("# made by a scanner\n" + rows_text(points) + "\n")
    cloud = io.read_cloud(tmp_path / "c.xyz")
    np.testing.assert_array_equal(cloud.points, points)
    assert cloud.normals is None and cloud.properties == {}


@pytest.mark.parametrize("separator", [",", ";", "\t"])
def test_read_separated_values_with_crlf(tmp_path, separator):
    points = box_points()
    text = rows_text(points, separator).replace("\n", "\r\n")
    (tmp_path / "c.csv").write_text("x,y,z\r\n" + text + "\r\n", newline="")
    np.testing.assert_array_equal(io.read_cloud(tmp_path / "c.csv").points, points)


def test_six_columns_are_normals_only_when_unit_length(tmp_path):
    points = box_points()
    normals = unit_normals().astype(np.float64)
    colours = np.random.default_rng(5).integers(0, 256, (N, 3)).astype(np.float64)
    (tmp_path / "n.txt").write_text(rows_text(np.column_stack([points, normals])))
    (tmp_path / "c.txt").write_text(rows_text(np.column_stack([points, colours])))

    with_normals = io.read_cloud(tmp_path / "n.txt")
    with_colours = io.read_cloud(tmp_path / "c.txt")

    np.testing.assert_allclose(with_normals.normals, normals, rtol=1e-6)
    assert with_normals.properties == {}
    assert with_colours.normals is None
    assert len(with_colours.properties) == 3
    np.testing.assert_array_equal(list(with_colours.properties.values())[1], colours[:, 1])


def test_named_extra_columns_become_properties(tmp_path):
    points = box_points()
    table = np.column_stack([points, np.arange(N), np.full(N, 0.5)])
    (tmp_path / "c.csv").write_text("x,y,z,intensity,weight\n" + rows_text(table, ",") + "\n")
    cloud = io.read_cloud(tmp_path / "c.csv")
    np.testing.assert_array_equal(cloud.points, points)
    assert list(cloud.properties) == ["intensity", "weight"]
    np.testing.assert_array_equal(cloud.properties["intensity"], np.arange(N))


def test_read_pts_skips_the_point_count_line(tmp_path):
    points = box_points()
    table = np.column_stack([points, np.full(N, 17.0)])
    (tmp_path / "c.pts").write_text(f"{N}\n{rows_text(table)}\n")
    cloud = io.read_cloud(tmp_path / "c.pts")
    np.testing.assert_array_equal(cloud.points, points)
    np.testing.assert_array_equal(list(cloud.properties.values())[0], np.full(N, 17.0))


def test_ragged_and_non_numeric_tables(tmp_path):
    points = box_points()
    (tmp_path / "r.xyz").write_text(rows_text(points) + "\n0 1\n")
    (tmp_path / "w.xyz").write_text(rows_text(points) + "\n0 one 2\n")
    (tmp_path / "h.xyz").write_text("just some words\nand more\n")
    assert code_of(lambda: io.read_cloud(tmp_path / "r.xyz")) == "bad_shape"
    assert code_of(lambda: io.read_cloud(tmp_path / "w.xyz")) == "unreadable"
    assert code_of(lambda: io.read_cloud(tmp_path / "h.xyz")) in ("unreadable", "unknown_format")


def test_header_names_decide_the_coordinate_columns(tmp_path):
    points = box_points()
    table = np.column_stack([np.arange(N), points])
    (tmp_path / "c.csv").write_text("index,x,y,z\n" + rows_text(table, ",") + "\n")
    np.testing.assert_array_equal(io.read_cloud(tmp_path / "c.csv").points, points)


def test_named_normals_among_more_columns(tmp_path):
    points, normals = box_points(), unit_normals().astype(np.float64)
    table = np.column_stack([points, normals, np.ones(N)])
    (tmp_path / "c.txt").write_text("x y z nx ny nz label\n" + rows_text(table) + "\n")
    cloud = io.read_cloud(tmp_path / "c.txt")
    assert cloud.normals is not None
    assert list(cloud.properties) == ["label"]


def test_trailing_comment_lines_are_skipped(tmp_path):
    points = box_points()
    (tmp_path / "c.xyz").write_text(rows_text(points) + "\n# end of scan\n")
    np.testing.assert_array_equal(io.read_cloud(tmp_path / "c.xyz").points, points)


# ------------------------------------------------------------------------------------ other input


def test_read_npy_and_npz(tmp_path):
    points, normals = box_points(), unit_normals()
    np.save(tmp_path / "p.npy", points.astype(np.float32))
    np.save(tmp_path / "pn.npy", np.column_stack([points, normals]))
    np.savez(tmp_path / "p.npz", points=points, normals=normals)
    np.save(tmp_path / "bad.npy", np.zeros((N, 4)))
    np.savez(tmp_path / "bad.npz", data=points)

    np.testing.assert_array_equal(
        io.read_cloud(tmp_path / "p.npy").points, points.astype(np.float32)
    )
    both = io.read_cloud(tmp_path / "pn.npy")
    np.testing.assert_array_equal(both.points, points)
    np.testing.assert_allclose(both.normals, normals, rtol=1e-6)
    archive = io.read_cloud(tmp_path / "p.npz")
    np.testing.assert_array_equal(archive.points, points)
    np.testing.assert_array_equal(archive.normals, normals)
    assert code_of(lambda: io.read_cloud(tmp_path / "bad.npy")) == "bad_shape"
    with pytest.raises(InputError, match="'points'"):
        io.read_cloud(tmp_path / "bad.npz")


def test_pickled_npy_is_refused(tmp_path):
    np.save(tmp_path / "o.npy", np.array([{"a": 1}] * 3, dtype=object), allow_pickle=True)
    assert code_of(lambda: io.read_cloud(tmp_path / "o.npy")) == "bad_shape"


def test_read_off_and_obj_vertices_in_file_order(tmp_path):
    points = box_points()
    rows = rows_text(points)
    (tmp_path / "m.off").write_text(f"OFF\n{N} 1 0\n{rows}\n3 0 1 2\n")
    vertex_lines = "\n".join(f"v {row}" for row in rows.split("\n"))
    (tmp_path / "m.obj").write_text(f"# obj\n{vertex_lines}\nvn 0 0 1\nf 1 2 3\n")
    for name in ("m.off", "m.obj"):
        cloud = io.read_cloud(tmp_path / name)
        assert cloud.format == "mesh"
        np.testing.assert_array_equal(cloud.points, points)


def test_read_las_keeps_record_and_properties(tmp_path):
    points = geo_points()
    write_las_file(tmp_path / "c.las", points, point_format=3, version="1.2")
    cloud = io.read_cloud(tmp_path / "c.las")
    assert cloud.format == "las" and cloud.las.header.point_format.id == 3
    np.testing.assert_allclose(cloud.points, points, atol=1e-9)
    np.testing.assert_array_equal(cloud.properties["intensity"], np.arange(N) % 1000)
    np.testing.assert_array_equal(cloud.properties["classification"], np.full(N, 2))
    assert {"red", "green", "blue", "gps_time"} <= set(cloud.properties)


def test_garbage_las_is_unreadable(tmp_path):
    (tmp_path / "c.las").write_bytes(b"LASF" + b"\x00" * 300)
    assert code_of(lambda: io.read_cloud(tmp_path / "c.las")) in ("unreadable", "truncated")


# ------------------------------------------------------------------------------------ validation


def test_validate_points_returns_contiguous_float64():
    points = np.asfortranarray(box_points().astype(np.float32))
    checked = io.validate_points(points)
    assert checked.dtype == np.float64 and checked.flags.c_contiguous
    np.testing.assert_array_equal(checked, points)


def test_a_plane_is_a_valid_cloud():
    points = box_points()
    points[:, 2] = 0.0
    assert len(io.validate_points(points)) == N


@pytest.mark.parametrize(
    ("points", "code"),
    [
        (np.zeros((N, 2)), "bad_shape"),
        (np.zeros((N, 3), dtype=complex), "bad_shape"),
        (np.full((N, 3), "a"), "bad_shape"),
        ([[0.0, 1.0, 2.0], [1.0, 2.0]], "bad_shape"),
        (box_points(io.MIN_POINTS - 1), "too_few_points"),
        (np.ones((N, 3)), "degenerate"),
        (np.outer(np.linspace(0, 1, N), [1.0, 2.0, 3.0]), "degenerate"),
    ],
)
def test_validate_points_rejects(points, code):
    assert code_of(lambda: io.validate_points(points)) == code


def test_collinear_points_away_from_the_origin_are_degenerate():
    points = np.outer(np.linspace(0, 1, N), [1.0, 2.0, 3.0]) + 1e3
    assert code_of(lambda: io.validate_points(points)) == "degenerate"


def test_non_finite_points_and_normals(tmp_path):
    points = box_points()
    points[[37, 90], 1] = [np.nan, np.inf]
    with pytest.raises(InputError, match="2 points") as caught:
        io.validate_points(points)
    assert caught.value.code == "non_finite"
    np.save(tmp_path / "p.npy", points)
    assert code_of(lambda: io.read_cloud(tmp_path / "p.npy")) == "non_finite"
    normals = unit_normals()
    normals[3] = np.nan
    np.savez(tmp_path / "n.npz", points=box_points(), normals=normals)
    assert code_of(lambda: io.read_cloud(tmp_path / "n.npz")) == "non_finite"


# ------------------------------------------------------------------------------------ PLY output


def read_vertex(path) -> np.ndarray:
    return PlyData.read(str(path))["vertex"].data


def test_write_ply_binary_contract(tmp_path):
    points = box_points()
    np.save(tmp_path / "c.npy", points)
    cloud = io.read_cloud(tmp_path / "c.npy")
    detection = make_detection(cloud.points)

    io.write_detection(tmp_path / "o.ply", cloud, detection)

    assert b"format binary_little_endian 1.0" in (tmp_path / "o.ply").read_bytes()[:200]
    vertex = read_vertex(tmp_path / "o.ply")
    assert vertex.dtype.names == (
        "x",
        "y",
        "z",
        "nx",
        "ny",
        "nz",
        "sharp",
        "sharpness",
        "outlier",
    )
    assert [vertex.dtype[name].str for name in ("x", "nx", "sharp", "sharpness", "outlier")] == [
        "<f8",  # float64 coordinates are not float32-exact: kept as double
        "<f4",
        "|u1",
        "<f4",
        "|u1",
    ]
    np.testing.assert_array_equal(np.column_stack([vertex[a] for a in "xyz"]), points)
    np.testing.assert_array_equal(vertex["sharp"], detection.labels.astype(np.uint8))
    np.testing.assert_array_equal(vertex["sharpness"], detection.sharpness)
    np.testing.assert_array_equal(vertex["ny"], detection.normals[:, 1])
    assert "0.6" in " ".join(PlyData.read(str(tmp_path / "o.ply")).comments)


def test_write_ply_keeps_input_properties_and_replaces_outputs(tmp_path):
    points = box_points().astype(np.float32)
    old = unit_normals(seed=9)
    red = (np.arange(N) % 256).astype(np.uint8)
    fields = xyz_fields(points) | {"nx": old[:, 0], "ny": old[:, 1], "nz": old[:, 2], "red": red}
    write_ply_file(tmp_path / "in.ply", fields | {"sharpness": np.zeros(N, np.float32)})
    cloud = io.read_cloud(tmp_path / "in.ply")
    detection = make_detection(cloud.points)

    io.write_detection(tmp_path / "out.ply", cloud, detection)

    vertex = read_vertex(tmp_path / "out.ply")
    assert vertex.dtype.names[-4:] == ("nz", "sharp", "sharpness", "outlier")
    assert vertex.dtype.names[:4] == ("x", "y", "z", "red")
    assert vertex.dtype["x"] == np.float32  # float32 input stays float32 (lossless)
    np.testing.assert_array_equal(vertex["red"], red)
    np.testing.assert_array_equal(vertex["nx"], detection.normals[:, 0])
    np.testing.assert_array_equal(vertex["sharpness"], detection.sharpness)


def test_write_ply_ascii_reads_back_the_same(tmp_path):
    np.save(tmp_path / "c.npy", box_points())
    cloud = io.read_cloud(tmp_path / "c.npy")
    detection = make_detection(cloud.points)
    io.write_detection(tmp_path / "o.ply", cloud, detection, ascii=True)
    assert (tmp_path / "o.ply").read_bytes().startswith(b"ply\nformat ascii 1.0")
    back = io.read_cloud(tmp_path / "o.ply")
    np.testing.assert_array_equal(back.points, cloud.points)
    np.testing.assert_array_equal(back.normals, detection.normals)
    np.testing.assert_array_equal(back.properties["sharp"], detection.labels)
    np.testing.assert_array_equal(back.properties["sharpness"], detection.sharpness)


@pytest.mark.parametrize(
    ("viewer", "extra"), [("cloudcompare", "scalar_sharpness"), ("meshlab", "quality")]
)
def test_viewer_fields(tmp_path, viewer, extra):
    np.save(tmp_path / "c.npy", box_points())
    cloud = io.read_cloud(tmp_path / "c.npy")
    detection = make_detection(cloud.points)
    io.write_detection(tmp_path / "o.ply", cloud, detection, viewer=viewer)
    vertex = read_vertex(tmp_path / "o.ply")
    assert vertex.dtype.names[-1] == extra
    assert {"sharp", "sharpness"} <= set(vertex.dtype.names)
    np.testing.assert_array_equal(vertex[extra], detection.sharpness)
    with pytest.raises(InputError):
        io.write_detection(tmp_path / "p.ply", cloud, detection, viewer="blender")


def test_ply_vertex_array_maps_dtypes_ply_cannot_hold():
    points = box_points()
    cloud = io.PointCloud(
        points,
        None,
        {
            "small": np.arange(N, dtype=np.int64),
            "big": np.arange(N, dtype=np.int64) * 2**40,
            "flag": np.arange(N) % 2 == 0,
            "half": np.ones(N, np.float16),
            "swapped": np.arange(N, dtype=">i4"),
        },
        "npy",
    )
    vertex = io.ply_vertex_array(cloud, make_detection(points))
    names = ("small", "big", "flag", "half", "swapped")
    assert [vertex.dtype[name].str for name in names] == ["<i4", "<f8", "|u1", "<f4", "<i4"]
    np.testing.assert_array_equal(vertex["big"], np.arange(N) * 2.0**40)
    np.testing.assert_array_equal(vertex["swapped"], np.arange(N))
    PlyElement.describe(vertex, "vertex")  # plyfile accepts every field


def test_misaligned_detection_is_refused_and_nothing_written(tmp_path):
    np.save(tmp_path / "c.npy", box_points(N + 1))
    cloud = io.read_cloud(tmp_path / "c.npy")
    with pytest.raises(ValueError, match="points"):
        io.write_detection(tmp_path / "o.ply", cloud, make_detection(box_points()))
    assert [p.name for p in tmp_path.iterdir()] == ["c.npy"]


# ------------------------------------------------------------------------------------ JSON, NPZ


@pytest.mark.parametrize("include_sharpness", [False, True])
def test_write_json_contract(tmp_path, include_sharpness):
    np.save(tmp_path / "c.npy", box_points())
    cloud = io.read_cloud(tmp_path / "c.npy")
    detection = make_detection(cloud.points)
    io.write_detection(tmp_path / "o.json", cloud, detection, include_sharpness=include_sharpness)
    document = json.loads((tmp_path / "o.json").read_text())
    keys = {
        "n_points",
        "n_sharp",
        "threshold",
        "band",
        "sharp_indices",
        "timings",
        "model",
        "mslnet_version",
    }
    assert keys <= set(document)
    assert ("sharpness" in document) == include_sharpness
    assert document["n_points"] == N
    assert document["n_sharp"] == int(detection.labels.sum()) == len(document["sharp_indices"])
    assert document["sharp_indices"] == np.flatnonzero(detection.labels).tolist()
    assert document["threshold"] == 0.6 and document["band"] == "standard"
    assert document["timings"] == {"read": 0.5, "graph": 1.25}
    assert document["model"] == {"name": "mslnet-test", "version": "0"}
    if include_sharpness:
        np.testing.assert_allclose(document["sharpness"], detection.sharpness, atol=5e-5)
    assert io.detection_summary(detection, include_sharpness=include_sharpness) == document


def test_write_npz_contract(tmp_path):
    np.save(tmp_path / "c.npy", box_points())
    cloud = io.read_cloud(tmp_path / "c.npy")
    detection = make_detection(cloud.points)
    io.write_detection(tmp_path / "o.npz", cloud, detection)
    with np.load(tmp_path / "o.npz") as archive:
        assert sorted(archive.files) == ["normals", "outlier", "points", "sharp", "sharpness"]
        np.testing.assert_array_equal(archive["points"], detection.points)
        assert archive["normals"].dtype == np.float32
        np.testing.assert_array_equal(archive["sharp"].astype(bool), detection.labels)
        np.testing.assert_array_equal(archive["sharpness"], detection.sharpness)


# ------------------------------------------------------------------------------------ LAS output


@pytest.mark.parametrize(
    ("point_format", "version", "sharp_class"), [(1, "1.2", 31), (3, "1.2", 31), (7, "1.4", 64)]
)
@pytest.mark.parametrize("suffix", ["las", "laz"])
def test_write_las_keeps_the_input_record(tmp_path, point_format, version, sharp_class, suffix):
    points = geo_points()
    write_las_file(tmp_path / "in.las", points, point_format=point_format, version=version)
    cloud = io.read_cloud(tmp_path / "in.las")
    detection = make_detection(cloud.points)

    io.write_detection(tmp_path / f"out.{suffix}", cloud, detection)

    out = laspy.read(str(tmp_path / f"out.{suffix}"))
    assert out.header.point_format.id == point_format
    assert str(out.header.version) == version
    np.testing.assert_array_equal(out.header.scales, [0.001] * 3)
    np.testing.assert_array_equal(out.header.offsets, [5.0e5, 4.0e6, 0.0])
    assert out.header.are_points_compressed == (suffix == "laz")
    np.testing.assert_allclose(out.xyz, points, atol=1e-9)
    np.testing.assert_array_equal(out.intensity, np.arange(N) % 1000)
    np.testing.assert_array_equal(out.sharpness, detection.sharpness)
    np.testing.assert_array_equal(out.classification, np.where(detection.labels, sharp_class, 2))
    # the cloud read is untouched, and a labeled file can be labeled again
    assert list(cloud.las.point_format.extra_dimension_names) == []
    again = io.read_cloud(tmp_path / f"out.{suffix}")
    io.write_detection(tmp_path / "again.las", again, detection)
    extra = laspy.read(str(tmp_path / "again.las")).point_format.extra_dimension_names
    assert list(extra) == ["sharpness", "outlier"]


def test_las_output_needs_las_input_and_a_class_it_can_hold(tmp_path):
    np.save(tmp_path / "c.npy", box_points())
    cloud = io.read_cloud(tmp_path / "c.npy")
    detection = make_detection(cloud.points)
    assert code_of(lambda: io.write_detection(tmp_path / "o.las", cloud, detection)) == (
        "unsupported_output"
    )
    write_las_file(tmp_path / "in.las", geo_points(), point_format=1, version="1.2")
    legacy = io.read_cloud(tmp_path / "in.las")
    with pytest.raises(InputError, match=r"\[0, 31\]"):
        io.write_detection(tmp_path / "o.las", legacy, detection, sharp_class=64)
    io.write_detection(tmp_path / "o.las", legacy, detection, sharp_class=19)
    out = laspy.read(str(tmp_path / "o.las"))
    np.testing.assert_array_equal(out.classification, np.where(detection.labels, 19, 2))


def test_write_leaves_no_temporary_files_and_replaces_old_results(tmp_path):
    write_las_file(tmp_path / "in.las", geo_points())
    cloud = io.read_cloud(tmp_path / "in.las")
    detection = make_detection(cloud.points)
    for suffix in io.OUTPUT_FORMATS:
        (tmp_path / f"o.{suffix}").write_bytes(b"an older result")
        io.write_detection(tmp_path / f"o.{suffix}", cloud, detection)
        assert (tmp_path / f"o.{suffix}").read_bytes() != b"an older result"
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == sorted(["in.las", *(f"o.{suffix}" for suffix in io.OUTPUT_FORMATS)])


# ------------------------------------------------------------------------------------ round trips


@settings(max_examples=20, deadline=None)
@given(
    n=st.integers(min_value=io.MIN_POINTS, max_value=300),
    seed=st.integers(min_value=0, max_value=2**32 - 1),
    scale=st.sampled_from([1e-3, 1.0, 1e4]),
    suffix=st.sampled_from(["ply", "npz", "xyz"]),
)
def test_round_trip_keeps_points_in_order(tmp_path_factory, n, seed, scale, suffix):
    directory = tmp_path_factory.mktemp("round")
    points = box_points(n, seed) * scale
    np.save(directory / "in.npy", points)
    cloud = io.read_cloud(directory / "in.npy")
    detection = make_detection(cloud.points, seed=seed % 1000)
    if suffix == "xyz":
        (directory / "o.xyz").write_text(rows_text(points))
    else:
        io.write_detection(directory / f"o.{suffix}", cloud, detection)
    back = io.read_cloud(directory / f"o.{suffix}")
    np.testing.assert_array_equal(back.points, points)
    if suffix == "ply":
        np.testing.assert_array_equal(back.properties["sharp"], detection.labels)
        np.testing.assert_array_equal(back.properties["sharpness"], detection.sharpness)
    if suffix == "npz":
        np.testing.assert_array_equal(back.normals, detection.normals)


# ------------------------------------------------- every format, meshes, corruption and fuzzing


def cube_points(n: int = 120, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) points on the surface of the cube [-1, 1]^3 and their (n, 3) face normals."""
    rng = np.random.default_rng(seed)
    points = rng.uniform(-1.0, 1.0, size=(n, 3))
    axis = rng.integers(0, 3, size=n)
    side = rng.choice([-1.0, 1.0], size=n)
    points[np.arange(n), axis] = side
    normals = np.zeros((n, 3))
    normals[np.arange(n), axis] = side
    return points, normals


def las_file(path, points, point_format=6, compress=False):
    header = laspy.LasHeader(
        point_format=point_format, version="1.4" if point_format >= 6 else "1.2"
    )
    header.scales = np.array([0.001, 0.001, 0.001])
    header.offsets = np.array([1000.0, 2000.0, 0.0])
    las = laspy.LasData(header)
    las.x, las.y, las.z = points[:, 0] + 1000.0, points[:, 1] + 2000.0, points[:, 2]
    las.intensity = np.arange(len(points), dtype=np.uint16)
    las.classification = np.full(len(points), 2, dtype=np.uint8)
    las.write(str(path), do_compress=compress)
    return path


SAMPLE_KINDS = ["ply", "ply_ascii", "xyz", "csv", "npy", "npz", "obj", "off", "stl", "las", "laz"]


@pytest.fixture(scope="module")
def samples(tmp_path_factory):
    """One valid file of every input format."""
    folder = tmp_path_factory.mktemp("samples")
    points, normals = cube_points()
    sphere = trimesh.creation.icosphere(subdivisions=2)
    fields = {"x": points[:, 0], "y": points[:, 1], "z": points[:, 2]}
    fields |= {"nx": normals[:, 0], "ny": normals[:, 1], "nz": normals[:, 2]}
    write_ply_file(folder / "cloud.ply", fields)
    write_ply_file(folder / "ascii.ply", fields, text=True)
    files = {
        "ply": folder / "cloud.ply",
        "ply_ascii": folder / "ascii.ply",
        "las": las_file(folder / "cloud.las", np.round(points, 3)),
        "laz": las_file(folder / "cloud.laz", np.round(points, 3), compress=True),
    }
    files |= {kind: folder / f"cloud.{kind}" for kind in ("xyz", "csv", "npy", "npz")}
    files |= {kind: folder / f"sphere.{kind}" for kind in ("obj", "off", "stl")}
    np.savetxt(files["xyz"], np.hstack([points, normals]), fmt="%.6f")
    np.savetxt(files["csv"], points, fmt="%.6f", delimiter=",", header="x,y,z", comments="")
    np.save(files["npy"], points)
    np.savez(files["npz"], points=points, normals=normals)
    for kind in ("obj", "off", "stl"):
        sphere.export(files[kind])
    return {"files": files, "sphere": sphere}


@pytest.mark.parametrize("kind", SAMPLE_KINDS)
def test_every_format_reads(samples, kind):
    cloud = io.read_cloud(samples["files"][kind])
    assert cloud.points.dtype == np.float64 and cloud.points.shape[1] == 3
    assert cloud.n_points >= io.MIN_POINTS and cloud.format == io.detect_format(
        samples["files"][kind]
    )


@pytest.mark.parametrize("kind", ["obj", "off"])
def test_mesh_vertices_keep_file_order(samples, kind):
    cloud = io.read_cloud(samples["files"][kind])
    assert cloud.format == "mesh" and cloud.normals is None
    np.testing.assert_allclose(cloud.points, samples["sphere"].vertices, atol=1e-6)


def test_stl_vertices_are_merged(samples):
    assert io.read_cloud(samples["files"]["stl"]).n_points == len(samples["sphere"].vertices)


@pytest.mark.parametrize("kind", ["obj", "off", "stl"])
def test_mesh_surface_sampling_is_seeded(samples, kind):
    path = samples["files"][kind]
    first = io.read_cloud(path, mesh_sampling="surface", mesh_points=300, seed=5)
    again = io.read_cloud(path, mesh_sampling="surface", mesh_points=300, seed=5)
    other = io.read_cloud(path, mesh_sampling="surface", mesh_points=300, seed=6)
    assert first.points.shape == (300, 3)
    np.testing.assert_array_equal(first.points, again.points)
    assert not np.array_equal(first.points, other.points)
    np.testing.assert_allclose(np.linalg.norm(first.normals, axis=1), 1.0, atol=1e-5)
    assert (np.sum(first.normals * first.points, axis=1) > 0.9).all()  # outward on a sphere


def test_mesh_without_faces_cannot_be_sampled(tmp_path):
    points, _ = cube_points()
    path = tmp_path / "points.obj"
    path.write_text("".join(f"v {x} {y} {z}\n" for x, y, z in points))
    np.testing.assert_allclose(io.read_cloud(path).points, points)
    assert code_of(lambda: io.read_cloud(path, mesh_sampling="surface")) == "no_faces"


def test_xyz_reads_a_million_points_quickly(tmp_path):
    rng = np.random.default_rng(0)
    block = b"".join(b"%.4f %.4f %.4f\n" % tuple(row) for row in rng.uniform(size=(1000, 3)))
    (tmp_path / "big.xyz").write_bytes(block * 1000)
    start = time.perf_counter()
    assert io.read_cloud(tmp_path / "big.xyz").n_points == 1_000_000
    assert time.perf_counter() - start < 10.0


@pytest.mark.parametrize("point_format", [3, 6])
@pytest.mark.parametrize(("source", "target"), [("las", "laz"), ("laz", "las")])
def test_las_laz_conversions_keep_the_record(tmp_path, point_format, source, target):
    points = np.round(cube_points()[0], 3)
    path = las_file(tmp_path / f"in.{source}", points, point_format, compress=source == "laz")
    cloud = io.read_cloud(path)
    detection = make_detection(cloud.points)
    io.write_detection(tmp_path / f"out.{target}", cloud, detection)
    written, original = laspy.read(str(tmp_path / f"out.{target}")), laspy.read(str(path))
    assert written.header.point_format.id == point_format
    np.testing.assert_array_equal(written.header.scales, original.header.scales)
    np.testing.assert_array_equal(written.header.offsets, original.header.offsets)
    np.testing.assert_array_equal(written.X, original.X)
    np.testing.assert_array_equal(written["sharpness"], detection.sharpness)
    sharp = io.LAS_SHARP_CLASS if point_format >= 6 else io.LAS_SHARP_CLASS_LEGACY
    classification = np.asarray(written.classification)
    np.testing.assert_array_equal(classification[detection.labels], sharp)
    np.testing.assert_array_equal(classification[~detection.labels], 2)
    assert "sharpness" not in cloud.las.point_format.dimension_names  # the input is left alone


def test_las_rerun_overwrites_its_sharpness(tmp_path):
    cloud = io.read_cloud(las_file(tmp_path / "in.las", np.round(cube_points()[0], 3)))
    io.write_detection(tmp_path / "once.las", cloud, make_detection(cloud.points))
    again = io.read_cloud(tmp_path / "once.las")
    detection = make_detection(again.points, seed=9)
    io.write_detection(tmp_path / "twice.las", again, detection)
    written = laspy.read(str(tmp_path / "twice.las"))
    assert list(written.point_format.extra_dimension_names) == ["sharpness", "outlier"]
    np.testing.assert_array_equal(written["sharpness"], detection.sharpness)


def test_corrupt_laz_chunk_table_is_refused_not_a_crash(samples, tmp_path):
    data = bytearray(samples["files"]["laz"].read_bytes())
    header = laspy.read(str(samples["files"]["laz"])).header
    table = int.from_bytes(
        data[header.offset_to_point_data : header.offset_to_point_data + 8], "little"
    )
    data[table + 4 : table + 8] = (4_000_000_000).to_bytes(4, "little")  # lazrs would abort on this
    (tmp_path / "bad.laz").write_bytes(bytes(data))
    assert code_of(lambda: io.read_cloud(tmp_path / "bad.laz")) == "unreadable"


def test_failed_write_keeps_the_old_file(tmp_path):
    points, _ = cube_points()
    cloud = io.PointCloud(points, None, {}, "xyz")
    out = tmp_path / "out.ply"
    io.write_detection(out, cloud, make_detection(points))
    before = out.read_bytes()
    broken = make_detection(points)
    broken.normals = np.zeros((len(points), 2), dtype=np.float32)  # fails half-way through
    with pytest.raises(IndexError):
        io.write_detection(out, cloud, broken)
    assert out.read_bytes() == before
    assert [path.name for path in tmp_path.iterdir()] == ["out.ply"]
    assert os.stat(out).st_mode & 0o777 == 0o644


def test_absurd_npy_header_is_refused(tmp_path):
    header = "{'descr': '<f8', 'fortran_order': False, 'shape': (10000000000000, 3), }".ljust(117)
    header += "\n"
    (tmp_path / "huge.npy").write_bytes(
        b"\x93NUMPY\x01\x00" + len(header).to_bytes(2, "little") + header.encode()
    )
    assert code_of(lambda: io.read_cloud(tmp_path / "huge.npy")) == "too_large"


def read_or_input_error(path) -> None:
    try:
        cloud = io.read_cloud(path)
    except InputError as error:
        assert error.code and str(error) and "\n" not in str(error)
        return
    assert isinstance(cloud, io.PointCloud) and np.isfinite(cloud.points).all()


SUFFIXES = [".ply", ".xyz", ".csv", ".npy", ".npz", ".obj", ".off", ".stl", ".las", ".laz", ".bin"]


@settings(
    max_examples=50, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(data=st.binary(max_size=600), suffix=st.sampled_from(SUFFIXES))
def test_fuzz_random_bytes_raise_only_input_error(tmp_path, data, suffix):
    path = tmp_path / f"random{suffix}"
    path.write_bytes(data)
    read_or_input_error(path)


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(kind=st.sampled_from(SAMPLE_KINDS), cut=st.floats(0.0, 1.0), flip=st.integers(0, 2**16))
def test_fuzz_truncated_and_corrupted_files_raise_only_input_error(
    samples, tmp_path, kind, cut, flip
):
    source = samples["files"][kind]
    whole = source.read_bytes()
    data = bytearray(whole[: int(len(whole) * cut)])
    if data and flip % 2:
        data[flip % len(data)] ^= 0xFF
    path = tmp_path / f"cut{source.suffix}"
    path.write_bytes(bytes(data))
    read_or_input_error(path)
