"""Tests of mslcore.io's readers: format detection, every input format's details (PLY, text
tables, NPY/NPZ, meshes, LAS), and the validation at the door.

The writers are tested in ``test_io_writers``, one file of every format, meshes, corruption and
fuzzing in ``test_io_formats``. All fixtures are generated in code (``tests.io_files``): points on
the surface of a box, written with plyfile, laspy or numpy, then read back through ``read_cloud``.
"""

from __future__ import annotations

import numpy as np
import pytest

from mslcore import io
from mslcore.errors import InputError
from tests.io_files import (
    N,
    box_points,
    code_of,
    geo_points,
    make_detection,
    rows_text,
    unit_normals,
    write_las_file,
    write_ply_file,
    xyz_fields,
)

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
    assert cloud.points.dtype == np.float32 and cloud.points.flags.c_contiguous  # as stored
    np.testing.assert_array_equal(cloud.points, points)
    assert cloud.normals.dtype == np.float32
    np.testing.assert_array_equal(cloud.normals, normals)
    assert list(cloud.properties) == ["red", "label"]
    np.testing.assert_array_equal(cloud.properties["red"], red)
    np.testing.assert_array_equal(cloud.properties["label"], label)


@pytest.mark.parametrize("text", [False, True], ids=["binary", "ascii"])
def test_a_ply_with_a_utf8_comment_is_read(tmp_path, text):
    """MeshLab writes a texture's file name into a comment as it is, UTF-8 included: plyfile
    decodes headers as ASCII, and such a file was refused "unreadable" by the worker after the
    API's inspection had taken it. Its points are read; the comment keeps its ASCII."""
    from plyfile import PlyData, PlyElement

    points = box_points().astype(np.float32)
    vertex = np.empty(N, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("red", "u1")])
    vertex["x"], vertex["y"], vertex["z"] = points.T
    vertex["red"] = np.arange(N) % 256
    PlyData(
        [PlyElement.describe(vertex, "vertex")], text=text, comments=["TextureFile XXXX.jpg"]
    ).write(str(tmp_path / "plain.ply"))
    data = (tmp_path / "plain.ply").read_bytes().replace(b"XXXX", "Фото".encode(), 1)
    (tmp_path / "mesh.ply").write_bytes(data)

    assert io.inspect_cloud(tmp_path / "mesh.ply").n_points == N
    cloud = io.read_cloud(tmp_path / "mesh.ply")
    np.testing.assert_array_equal(cloud.points, points)
    np.testing.assert_array_equal(cloud.properties["red"], vertex["red"])
    assert cloud.notes == ("comment TextureFile ????????.jpg",)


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


def test_a_negative_face_index_is_refused_not_sampled(tmp_path):
    # -1 wrapped round to the last vertex: points sampled on a triangle the file never drew
    write_ply_file(tmp_path / "m.ply", xyz_fields(box_points()), faces=np.array([[-1, 0, 1]]))
    with pytest.raises(InputError, match="vertex -1") as caught:
        io.read_cloud(tmp_path / "m.ply", mesh_sampling="surface", mesh_points=64)
    assert caught.value.code == "unreadable"
    assert io.read_cloud(tmp_path / "m.ply").n_points == N  # its vertices are a cloud still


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


def test_a_scan_above_the_default_limit_is_read_once_the_limit_is_raised(tmp_path, monkeypatch):
    # a 150M-point PLY header over a sparse file of the size it promises (no disk used)
    n = 150_000_000
    path = tmp_path / "big.ply"
    header = f"ply\nformat binary_little_endian 1.0\nelement vertex {n}\n"
    header += "property float x\nproperty float y\nproperty float z\nend_header\n"
    with open(path, "wb") as stream:
        stream.write(header.encode())
        stream.truncate(len(header) + 12 * n)
    with pytest.raises(InputError, match="--max-points") as caught:
        io.inspect_cloud(path)
    assert caught.value.code == "too_large" and f"declares {n} points" in str(caught.value)
    monkeypatch.setattr(io.cloud, "MAX_POINTS", io.MAX_POINTS)  # restored after the test
    io.set_max_points(2 * n)
    assert io.inspect_cloud(path).n_points == n
    with pytest.raises(ValueError, match=">= 16"):
        io.set_max_points(3)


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


@pytest.mark.parametrize("header", ["", "x,y,z\r\n"], ids=["rows", "header"])
def test_a_utf8_byte_order_mark_is_not_a_header_row(tmp_path, header):
    # a spreadsheet's CSV export: the mark before the first row made it a header, one point lost
    points = box_points()
    text = header + rows_text(points, ",").replace("\n", "\r\n")
    (tmp_path / "c.csv").write_bytes(b"\xef\xbb\xbf" + text.encode())
    np.testing.assert_array_equal(io.read_cloud(tmp_path / "c.csv").points, points)
    (tmp_path / "c").write_bytes((tmp_path / "c.csv").read_bytes())
    assert io.detect_format(tmp_path / "c") == "xyz"


@pytest.mark.parametrize("encoding", ["utf-16-le", "utf-16-be", "mac"])
def test_utf16_and_classic_mac_text_clouds_are_read(tmp_path, encoding):
    # Windows "Unicode" exports (UTF-16 with its byte-order mark) and CR-only line ends
    points = box_points()
    text = "x y z\n" + rows_text(points, " ")
    if encoding == "mac":
        raw = text.replace("\n", "\r").encode()
    else:
        raw = ("\ufeff" + text).encode(encoding)
    (tmp_path / "c.txt").write_bytes(raw)
    np.testing.assert_array_equal(io.read_cloud(tmp_path / "c.txt").points, points)
    (tmp_path / "c").write_bytes(raw)
    assert io.detect_format(tmp_path / "c") == "xyz"


def test_one_endless_line_of_numbers_is_refused_from_its_first_row(tmp_path):
    """A file of one line of numbers was parsed whole before its rows were found unequal:
    1.6 GB of memory and 10 s to refuse a 200 MB line (8 bytes a byte: a 1 GB line, 8 GB)."""
    import tracemalloc

    path = tmp_path / "line.xyz"
    path.write_bytes(b"1.5 " * 5_000_000)  # 20 MB
    tracemalloc.start()
    try:
        with pytest.raises(InputError) as info:
            io.read_cloud(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 2.5 * path.stat().st_size, peak
    assert info.value.code == "bad_shape" and "first row holds" in str(info.value)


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


@pytest.mark.parametrize("delimiter", [",", "\t"])
def test_header_names_with_blanks_between_separators_are_kept(tmp_path, delimiter):
    """CloudCompare's ASCII export names its columns ``//X,Y,Z,R,G,B,C2C absolute distances``:
    the names were split at the blanks, no longer matched the columns, and every property came
    out as field_3, field_4, ...; the labeled PLY holds them under their names, one word each."""
    from plyfile import PlyData

    points = box_points()
    rgb = np.arange(3 * N).reshape(N, 3) % 256
    distances = np.linspace(0.0, 0.25, N)
    table = np.column_stack([points, rgb, distances])
    names = delimiter.join(["X", "Y", "Z", "R", "G", "B", "C2C absolute distances"])
    np.savetxt(
        tmp_path / "c.txt",
        table,
        fmt="%.17g",
        delimiter=delimiter,
        header="//" + names,
        comments="",
    )
    cloud = io.read_cloud(tmp_path / "c.txt")
    assert list(cloud.properties) == ["R", "G", "B", "C2C absolute distances"]
    np.testing.assert_array_equal(cloud.points, points)
    np.testing.assert_array_equal(cloud.properties["C2C absolute distances"], distances)

    io.write_detection(tmp_path / "o.ply", cloud, make_detection(cloud.points))

    vertex = PlyData.read(str(tmp_path / "o.ply"))["vertex"].data
    np.testing.assert_array_equal(vertex["C2C_absolute_distances"], distances)
    np.testing.assert_array_equal(vertex["G"], rgb[:, 1])


@pytest.mark.parametrize("sample_bytes", [1 << 20, 28_000], ids=["whole", "cut_sample"])
def test_a_pts_file_of_several_scans_is_read_whole(tmp_path, monkeypatch, sample_bytes):
    """Leica Cyclone writes a PTS of several scans as blocks, each after a line with its point
    count: a count between the rows was "1 rows do not hold 7 numbers like the first", and the
    upload was refused. Its points are read in file order; inspection (on a sample that may end
    inside a block) counts them."""
    from mslcore.io import inspect as inspect_module

    monkeypatch.setattr(inspect_module, "INSPECT_SAMPLE_BYTES", sample_bytes)
    points = box_points(500) * 10
    rng = np.random.default_rng(0)
    table = np.column_stack(
        [points, rng.integers(-2048, 2048, 500), rng.integers(0, 256, (500, 3))]
    )
    with open(tmp_path / "scans.pts", "wb") as stream:
        for block in (table[:300], table[300:]):
            header = str(len(block))
            np.savetxt(stream, block, fmt="%.6f", header=header, comments="")
    cloud = io.read_cloud(tmp_path / "scans.pts")
    np.testing.assert_allclose(cloud.points, points, atol=5e-7)
    np.testing.assert_array_equal(cloud.properties["field_3"], table[:, 3])
    assert io.inspect_cloud(tmp_path / "scans.pts").n_points >= 500
    (tmp_path / "bad.pts").write_text("3\n0 0 0\n1 0 0\n0 1 0\n5\n1 1 1\n")
    assert code_of(lambda: io.read_cloud(tmp_path / "bad.pts")) == "bad_shape"  # 5 counts 1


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


@pytest.mark.parametrize("scale", [1.0, 255.0])
def test_an_objs_vertex_colours_are_kept_to_the_ply_output(tmp_path, scale):
    """``v x y z r g b`` (MeshLab's 0-1 floats, or 0-255 as other tools write) lost its
    colours: an OBJ's only properties are its colours, and none reached the output, where a
    PLY's or an E57's red green blue are kept. Now uint8 red green blue, in vertex order."""
    from plyfile import PlyData

    points = box_points()
    rgb = np.random.default_rng(5).integers(0, 256, size=(N, 3))
    colours = rgb / 255 if scale == 1.0 else rgb
    lines = [
        f"v {row} " + " ".join(f"{c:.6g}" for c in colour)
        for row, colour in zip(rows_text(points).split("\n"), colours)
    ]
    (tmp_path / "c.obj").write_text("# coloured\n" + "\n".join(lines) + "\nf 1 2 3\n")
    cloud = io.read_cloud(tmp_path / "c.obj")
    for i, name in enumerate(("red", "green", "blue")):
        assert cloud.properties[name].dtype == np.uint8
        np.testing.assert_array_equal(cloud.properties[name], rgb[:, i])
    io.write_detection(tmp_path / "out.ply", cloud, make_detection(cloud.points))
    vertex = PlyData.read(tmp_path / "out.ply")["vertex"]
    np.testing.assert_array_equal(vertex["red"], rgb[:, 0])
    assert vertex.data.dtype["blue"] == np.uint8
    # a line without colours: none kept (not half a cloud's); nor for sampled points
    (tmp_path / "part.obj").write_text("\n".join(lines[:-1] + [f"v {rows_text(points[-1:])}"]))
    assert dict(io.read_cloud(tmp_path / "part.obj").properties) == {}
    sampled = io.read_cloud(tmp_path / "c.obj", mesh_sampling="surface", mesh_points=100)
    assert dict(sampled.properties) == {}


def test_read_las_keeps_record_and_properties(tmp_path):
    points = geo_points()
    write_las_file(tmp_path / "c.las", points, point_format=3, version="1.2")
    cloud = io.read_cloud(tmp_path / "c.las")
    assert cloud.format == "las" and cloud.las.header.point_format.id == 3
    np.testing.assert_allclose(cloud.coordinates(), points, atol=1e-9)
    np.testing.assert_array_equal(cloud.properties["intensity"], np.arange(N) % 1000)
    np.testing.assert_array_equal(cloud.properties["classification"], np.full(N, 2))
    assert {"red", "green", "blue", "gps_time"} <= set(cloud.properties)


def test_garbage_las_is_unreadable(tmp_path):
    (tmp_path / "c.las").write_bytes(b"LASF" + b"\x00" * 300)
    assert code_of(lambda: io.read_cloud(tmp_path / "c.las")) in ("unreadable", "truncated")


# ------------------------------------------------------------------------------------ validation


@pytest.mark.parametrize(
    ("given", "kept"),
    [(np.float32, np.float32), (np.float64, np.float64), (np.float16, np.float64)],
)
def test_validate_points_returns_contiguous_float32_or_float64(given, kept):
    points = np.asfortranarray(box_points().astype(given))
    checked = io.validate_points(points)
    assert checked.dtype == kept and checked.flags.c_contiguous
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


def test_copies_of_a_part_far_apart_are_refused_as_parts_not_as_a_line(tmp_path):
    """Two copies of a part 1e7 apart spread under 1e-6 of their extent across the line
    between them, so they were refused "all points lie on one line": true of neither copy.
    The refusal stands (their detail is lost in that extent), saying what it is."""
    points = box_points()
    far = np.vstack([points, points + [1e7, 0.0, 0.0]])
    write_ply_file(tmp_path / "far.ply", xyz_fields(far))
    with pytest.raises(InputError) as caught:
        io.read_cloud(tmp_path / "far.ply")
    assert caught.value.code == "degenerate"
    assert str(caught.value).startswith("the cloud is parts 1e+07 apart"), caught.value
    line = np.outer(np.linspace(0, 1, N), [1.0, 2.0, 3.0]) + 5.0
    with pytest.raises(InputError, match="^all points lie on one line"):
        io.validate_points(line)


def test_collinear_points_away_from_the_origin_are_degenerate():
    points = np.outer(np.linspace(0, 1, N), [1.0, 2.0, 3.0]) + 1e3
    assert code_of(lambda: io.validate_points(points)) == "degenerate"


@pytest.mark.parametrize(
    ("scale", "code", "words"),
    [(1e300, "non_finite", "beyond"), (1e-12, "degenerate", "spans only")],
    ids=["1e300", "1e-12"],
)
def test_absurd_scales_are_refused_not_answered_wrong(tmp_path, scale, code, words):
    # a 1e300 cloud came back with NaN probabilities, a 1e-12 one with wrong ones
    np.save(tmp_path / "p.npy", box_points() * scale)
    with pytest.raises(InputError, match=words) as caught:
        io.read_cloud(tmp_path / "p.npy")
    assert caught.value.code == code


def test_coordinates_near_the_float_limit_are_one_error_not_a_linalg_crash():
    points = box_points()
    points[:2, 0] = [1e308, -1e308]  # the extent overflows to inf
    assert code_of(lambda: io.validate_points(points)) == "non_finite"
    assert code_of(lambda: io.validate_points(box_points() * 1e308)) == "non_finite"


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


@pytest.mark.parametrize(
    ("separator", "header"), [(";", "X;Y;Z;Intensity\n"), (";", ""), ("\t", ""), (" ", "")]
)
def test_a_table_written_with_decimal_commas_is_read_as_its_numbers(tmp_path, separator, header):
    """A European locale's export writes ``-0,8287;0,5000;0,1506``: the commas were read as
    separators, every number split in two (x -0, y 8287, z 0, three more columns), and the
    wrong cloud was labeled with exit 0. A row whose fields (split at semicolons, tabs or
    blanks) are numbers with at most one comma each, some with one, is read with decimal
    commas; the API's inspection counts it alike."""
    points = np.round(box_points(), 4)
    intensity = np.arange(N) % 7
    rows = "".join(
        separator.join([*(f"{value:.4f}".replace(".", ",") for value in row), str(level)]) + "\n"
        for row, level in zip(points, intensity)
    )
    (tmp_path / "eu.csv").write_text(header + rows)
    cloud = io.read_cloud(tmp_path / "eu.csv")
    np.testing.assert_array_equal(cloud.points, points)
    name = "Intensity" if header else "field_3"
    np.testing.assert_array_equal(cloud.properties[name], intensity)
    assert io.inspect_cloud(tmp_path / "eu.csv").n_points == N
    # a comma-separated table is still one: 1,2,3 and "1.5, 2.5, 3.5" are three numbers
    (tmp_path / "plain.csv").write_text("".join(f"{x},{y},{z}\n" for x, y, z in points))
    (tmp_path / "spaced.csv").write_text("".join(f"{x}, {y}, {z}\n" for x, y, z in points))
    for plain in ("plain.csv", "spaced.csv"):
        np.testing.assert_array_equal(io.read_cloud(tmp_path / plain).points, points)


@pytest.mark.parametrize(
    ("separator", "decimal"), [(",", "."), (";", "."), (";", ","), (",", ","), ("\t", ".")]
)
def test_a_table_of_quoted_fields_is_read_as_its_numbers(tmp_path, separator, decimal):
    """A spreadsheet's export quotes every field (``"1.5","2.5","3.5"``; a decimal comma
    inside quotes, where no separator can stand): it was refused unreadable, "no row of at
    least 3 numbers". A stray quote is refused, never read as other numbers."""
    points = np.round(box_points(), 4)
    intensity = np.arange(N) % 7
    header = separator.join(f'"{name}"' for name in ("X", "Y", "Z", "Intensity")) + "\n"
    rows = "".join(
        separator.join(
            f'"{field}"' for field in [*(f"{v:.4f}".replace(".", decimal) for v in row), level]
        )
        + "\n"
        for row, level in zip(points, intensity)
    )
    path = tmp_path / "quoted.csv"
    path.write_text(header + rows)
    cloud = io.read_cloud(path)
    np.testing.assert_array_equal(cloud.points, points)
    np.testing.assert_array_equal(cloud.properties["Intensity"], intensity)
    assert io.inspect_cloud(path).n_points == N
    if separator == "," and decimal == ".":
        path.write_text(header + rows.replace('"', "", 1))  # a quote missing: the parity flips
        assert code_of(lambda: io.read_cloud(path)) in {"unreadable", "bad_shape"}


def test_blank_and_comment_lines_before_the_rows_do_not_count_as_header_lines(tmp_path):
    """A text cloud may follow at most a few header lines; blank lines and ``#`` or ``//``
    comments counted among them, so a scanner's export opening with a block of 20 comment
    lines (or 10 blank ones) was refused, "no row of at least 3 numbers in its first lines".
    Only other lines count now; a file of words alone is still refused."""
    points = np.round(box_points(), 4)
    rows = "".join(f"{x} {y} {z}\n" for x, y, z in points)
    opening = {
        "comments.xyz": "".join(f"# scanner note {i}: 1 2 3 4\n" for i in range(20)),
        "blank.xyz": "\n" * 10,
        "both.xyz": "// exported\n\n" * 12 + "x y z\n",
    }
    for name, text in opening.items():
        (tmp_path / name).write_text(text + rows)
        np.testing.assert_array_equal(io.read_cloud(tmp_path / name).points, points)
        assert io.inspect_cloud(tmp_path / name).n_points == N
    (tmp_path / "words.xyz").write_text("".join(f"word {i}\n" for i in range(10)) + rows)
    assert code_of(lambda: io.read_cloud(tmp_path / "words.xyz")) == "unreadable"
