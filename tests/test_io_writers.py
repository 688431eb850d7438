"""Tests of mslcore.io's writers: the PLY, JSON, NPZ and LAS/LAZ outputs' contracts, atomic
replacement of old results, and round trips through a writer and a reader.

The fixtures are generated in code (``tests.io_files``); the readers are tested in ``test_io``.
"""

from __future__ import annotations

import json
from io import BytesIO

import laspy
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from plyfile import PlyData, PlyElement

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


@pytest.mark.parametrize("text", [False, True], ids=["binary", "ascii"])
def test_the_inputs_comments_and_obj_info_come_before_ours(tmp_path, text):
    """A PLY's header comments and obj_info (the scanner's name, a georeference offset) are
    repeated before mslnet's own comment, whose threshold is then the last the dashboard reads;
    an earlier run's mslnet comment, and notes past 16 KiB, are left out. They were all
    dropped."""
    points = box_points().astype(np.float32)
    vertex = np.empty(N, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    vertex["x"], vertex["y"], vertex["z"] = points.T
    kept = ["Created by ScanStation P50", "offset 500000 4000000 0", "filter threshold=0.05"]
    PlyData(
        [PlyElement.describe(vertex, "vertex")],
        text=text,
        comments=[*kept, "mslnet 0.0 old run threshold=0.9", "x" * (17 << 10)],
        obj_info=["num_scans 2"],
    ).write(str(tmp_path / "in.ply"))
    cloud = io.read_cloud(tmp_path / "in.ply")
    detection = make_detection(cloud.points)

    io.write_detection(tmp_path / "out.ply", cloud, detection, ascii=text)

    out = PlyData.read(str(tmp_path / "out.ply"))
    assert out.comments[:-1] == kept
    assert out.comments[-1].startswith("mslnet ") and "threshold=0.6" in out.comments[-1]
    assert out.obj_info == []  # after the 17 KiB comment: past the notes kept
    np.testing.assert_array_equal(out["vertex"]["x"], points[:, 0])
    np.testing.assert_array_equal(out["vertex"]["sharpness"], detection.sharpness)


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


def test_a_viewers_field_of_the_input_is_kept_unless_that_viewer_is_asked_for(tmp_path):
    """MeshLab saves its own per-vertex ``quality`` (a curvature, a distance) and CloudCompare its
    ``scalar_*`` fields: the output keeps them, and replaces one only with that viewer's copy of
    ``sharpness`` (both were dropped from every output before)."""
    points = box_points().astype(np.float32)
    quality = np.linspace(0.0, 5.0, N, dtype=np.float32)
    scalar = np.linspace(-1.0, 1.0, N, dtype=np.float32)
    fields = xyz_fields(points) | {"quality": quality, "scalar_sharpness": scalar}
    write_ply_file(tmp_path / "meshlab.ply", fields)
    cloud = io.read_cloud(tmp_path / "meshlab.ply")
    detection = make_detection(cloud.points)

    io.write_detection(tmp_path / "plain.ply", cloud, detection)
    io.write_detection(tmp_path / "meshlab_out.ply", cloud, detection, viewer="meshlab")

    plain = read_vertex(tmp_path / "plain.ply")
    np.testing.assert_array_equal(plain["quality"], quality)
    np.testing.assert_array_equal(plain["scalar_sharpness"], scalar)
    shown = read_vertex(tmp_path / "meshlab_out.ply")
    assert shown.dtype.names.count("quality") == 1 and shown.dtype.names[-1] == "quality"
    np.testing.assert_array_equal(shown["quality"], detection.sharpness)
    np.testing.assert_array_equal(shown["scalar_sharpness"], scalar)


def test_a_las_dimension_named_with_blanks_is_one_word_in_the_ply(tmp_path):
    """LAS extra bytes may be named with blanks ("Pulse width"); the PLY of such a scan wrote
    ``property float Pulse width``, a header no PLY reader parses. Each becomes one word, and
    one whose word is taken gets a suffix."""
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales, header.offsets = [0.001] * 3, [5.0e5, 4.0e6, 0.0]
    header.add_extra_dims(
        [
            laspy.ExtraBytesParams(name="Pulse width", type=np.float32),
            laspy.ExtraBytesParams(name="Pulse_width", type=np.uint16),
            laspy.ExtraBytesParams(name=" outlier", type=np.uint8),
        ]
    )
    las = laspy.LasData(header, laspy.ScaleAwarePointRecord.zeros(N, header=header))
    las.x, las.y, las.z = geo_points().T
    las["Pulse width"] = np.linspace(1.0, 4.0, N)
    las["Pulse_width"] = np.arange(N)
    las[" outlier"] = np.arange(N) % 2
    las.write(str(tmp_path / "in.las"))
    cloud = io.read_cloud(tmp_path / "in.las")
    detection = make_detection(cloud.points)

    io.write_detection(tmp_path / "out.ply", cloud, detection)

    vertex = read_vertex(tmp_path / "out.ply")
    names = vertex.dtype.names
    assert {"Pulse_width", "Pulse_width_2", "outlier_2"} <= set(names)
    assert names[-3:] == ("sharp", "sharpness", "outlier")
    np.testing.assert_array_equal(vertex["Pulse_width"], las["Pulse width"])
    np.testing.assert_array_equal(vertex["Pulse_width_2"], las["Pulse_width"])
    np.testing.assert_array_equal(vertex["outlier_2"], las[" outlier"])
    np.testing.assert_array_equal(vertex["outlier"], detection.outlier_flags())


def test_a_las_extra_bytes_array_is_one_ply_property_per_element(tmp_path):
    """Extra bytes of 2 or 3 values a point (laspy's ``"3f8"``: an offset vector, a pair of
    counts) are kept in the PLY as ``<name>_0``, ``<name>_1``, ...; they were left out of it (the
    LAS output kept them)."""
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales, header.offsets = [0.001] * 3, [5.0e5, 4.0e6, 0.0]
    header.add_extra_dims(
        [
            laspy.ExtraBytesParams(name="shift", type="3f8"),
            laspy.ExtraBytesParams(name="counts", type="2u2"),
        ]
    )
    las = laspy.LasData(header, laspy.ScaleAwarePointRecord.zeros(N, header=header))
    las.x, las.y, las.z = geo_points().T
    las.shift = np.arange(3 * N, dtype=np.float64).reshape(N, 3) / 7
    las.counts = np.arange(2 * N).reshape(N, 2) % 1000
    las.write(str(tmp_path / "in.las"))
    cloud = io.read_cloud(tmp_path / "in.las")
    detection = make_detection(cloud.points)

    io.write_detection(tmp_path / "out.ply", cloud, detection)
    io.write_detection(tmp_path / "out.las", cloud, detection)

    vertex = read_vertex(tmp_path / "out.ply")
    for element in range(3):
        np.testing.assert_array_equal(vertex[f"shift_{element}"], las.shift[:, element])
    for element in range(2):
        np.testing.assert_array_equal(vertex[f"counts_{element}"], las.counts[:, element])
    assert vertex.dtype["counts_1"] == np.uint16
    np.testing.assert_array_equal(laspy.read(str(tmp_path / "out.las")).shift, las.shift)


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


@pytest.mark.parametrize("outliers", [False, True])
def test_json_is_written_chunk_by_chunk_as_json_dumps_writes_it(tmp_path, monkeypatch, outliers):
    import mslcore.io.writing as writing

    monkeypatch.setattr(writing, "_JSON_CHUNK", 7)  # 120 points: 18 chunks, the last short
    points = box_points()
    detection = make_detection(points)
    if outliers:
        detection.outliers = np.random.default_rng(4).random(len(points)) < 0.1
    cloud = io.PointCloud(points, None, {}, "npy")
    for include_sharpness in (False, True):
        io.write_detection(
            tmp_path / "o.json", cloud, detection, include_sharpness=include_sharpness
        )
        summary = io.detection_summary(detection, include_sharpness=include_sharpness)
        expected = json.dumps(summary, allow_nan=False, separators=(",", ":"))
        assert (tmp_path / "o.json").read_text() == expected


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


def test_write_npz_in_blocks_holds_what_savez_would(tmp_path, monkeypatch):
    """Written a few rows at a time, every member is byte for byte the .npy np.savez writes."""
    import zipfile

    from mslcore.io import arrays

    monkeypatch.setattr(arrays, "_WRITE_ROWS", 1000)  # several blocks and a partial last one
    points = np.random.default_rng(5).normal(size=(4500, 3)).astype(np.float32)
    cloud = io.PointCloud(points, None, {}, "npy")
    detection = make_detection(points)
    detection.outliers = np.random.default_rng(6).random(len(points)) < 0.1
    io.write_detection(tmp_path / "o.npz", cloud, detection)
    expected = {
        "points": points.astype(np.float64),
        "normals": np.asarray(detection.normals, dtype=np.float32),
        "sharp": detection.labels.astype(np.uint8),
        "sharpness": np.asarray(detection.sharpness, dtype=np.float32),
        "outlier": detection.outliers.astype(np.uint8),
    }
    with zipfile.ZipFile(tmp_path / "o.npz") as archive:
        assert archive.namelist() == [f"{name}.npy" for name in expected]
        for name, values in expected.items():
            saved = BytesIO()
            np.save(saved, values)
            assert archive.read(f"{name}.npy") == saved.getvalue(), name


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


@pytest.mark.parametrize(
    "own",
    [
        laspy.ExtraBytesParams(name="sharpness", type=np.uint8),  # another tool's 0-255 score
        laspy.ExtraBytesParams(
            name="sharpness", type=np.int32, scales=np.array([0.01]), offsets=np.array([0.0])
        ),
        laspy.ExtraBytesParams(name="outlier", type=np.float64),
    ],
    ids=["uint8", "scaled", "outlier_float64"],
)
def test_an_input_dimension_of_our_name_but_another_type_is_replaced(tmp_path, own):
    """A LAS whose own extra bytes are called ``sharpness`` (or ``outlier``) in a type that does
    not hold ours gets ours in their place: every probability was cast into the uint8 one
    (all 0) or the scaled one (to 0.01)."""
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales, header.offsets = [0.001] * 3, [5.0e5, 4.0e6, 0.0]
    header.add_extra_dims([own, laspy.ExtraBytesParams(name="height", type=np.float64)])
    las = laspy.LasData(header, laspy.ScaleAwarePointRecord.zeros(N, header=header))
    las.x, las.y, las.z = geo_points().T
    las[own.name] = np.arange(N) % 2
    las.height = np.linspace(0.0, 9.0, N)
    las.write(str(tmp_path / "in.las"))
    cloud = io.read_cloud(tmp_path / "in.las")
    detection = make_detection(cloud.points)
    detection.outliers = np.isin(np.arange(N), [5, 17])

    io.write_detection(tmp_path / "out.las", cloud, detection)

    out = laspy.read(str(tmp_path / "out.las"))
    kinds = {d.name: d.dtype for d in out.point_format.extra_dimensions}
    assert kinds == {"height": np.float64, "sharpness": np.float32, "outlier": np.uint8}
    np.testing.assert_array_equal(out.sharpness, detection.sharpness)
    np.testing.assert_array_equal(np.flatnonzero(out.outlier), [5, 17])
    np.testing.assert_array_equal(out.height, las.height)
    np.testing.assert_array_equal(out.X, las.X)


@pytest.mark.parametrize(("given", "suffix"), [("las", "las"), ("laz", "laz"), ("laz", "las")])
def test_the_coordinate_system_goes_with_the_records_in_vlrs_and_evlrs(tmp_path, given, suffix):
    """A LAS 1.4 with its CRS as an EVLR (WKT) and a GeoTIFF-keys VLR keeps both in the labeled
    file: the EVLR was dropped (laspy's chunked writer writes none unless told), so GIS tools
    saw no coordinate system."""
    from laspy.vlrs.known import GeoKeyDirectoryVlr, GeoKeyEntryStruct, WktCoordinateSystemVlr
    from laspy.vlrs.vlrlist import VLRList

    wkt = 'PROJCS["WGS 84 / UTM zone 33N",GEOGCS["WGS 84"],UNIT["metre",1]]'
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales, header.offsets = [0.001] * 3, [5.0e5, 4.0e6, 0.0]
    header.global_encoding.wkt = True
    keys = GeoKeyDirectoryVlr()
    key = GeoKeyEntryStruct()
    key.id, key.tiff_tag_location, key.count, key.value_offset = 3072, 0, 1, 32633
    keys.geo_keys_header.number_of_keys, keys.geo_keys = 1, [key]
    header.vlrs.append(keys)
    header.evlrs = VLRList([WktCoordinateSystemVlr(wkt)])
    las = laspy.LasData(header, laspy.ScaleAwarePointRecord.zeros(N, header=header))
    las.x, las.y, las.z = geo_points().T
    las.write(str(tmp_path / f"in.{given}"), do_compress=given == "laz")
    cloud = io.read_cloud(tmp_path / f"in.{given}")
    detection = make_detection(cloud.points)

    io.write_detection(tmp_path / f"out.{suffix}", cloud, detection)

    out = laspy.read(str(tmp_path / f"out.{suffix}"))
    assert [type(vlr) for vlr in out.header.evlrs] == [WktCoordinateSystemVlr]
    assert out.header.evlrs[0].string == wkt
    geo = out.header.vlrs.get("GeoKeyDirectoryVlr")[0]
    assert [k.value_offset for k in geo.geo_keys] == [32633]
    assert out.header.global_encoding.wkt
    np.testing.assert_array_equal(out.X, las.X)
    np.testing.assert_array_equal(out.sharpness, detection.sharpness)
    assert io.read_cloud(tmp_path / f"out.{suffix}").n_points == N  # our reader takes it too


@pytest.mark.parametrize("suffix", ["las", "laz"])
@pytest.mark.parametrize("point_format", [1, 3, 6])
def test_a_las_1_4_of_formats_0_to_5_gives_its_legacy_point_counts(tmp_path, point_format, suffix):
    """LAS 1.4 R15 asks a file of point format 0-5 to give its point count and its counts by
    return in the 32-bit fields LAS 1.2 readers read too: they held 0 (laspy writes none), so
    those readers saw an empty file. Formats 6-10 keep 0 there, as the standard asks."""
    import struct

    write_las_file(tmp_path / "in.las", geo_points(), point_format=point_format, version="1.4")
    source = laspy.read(str(tmp_path / "in.las"))
    source.return_number = 1 + np.arange(N) % 3
    source.number_of_returns = np.full(N, 3)
    source.write(str(tmp_path / "in.las"))
    cloud = io.read_cloud(tmp_path / "in.las")

    io.write_detection(tmp_path / f"out.{suffix}", cloud, make_detection(cloud.points))

    head = (tmp_path / f"out.{suffix}").read_bytes()[:375]
    legacy = struct.unpack_from("<I5I", head, 107)
    wide = struct.unpack_from("<Q15Q", head, 247)
    by_return = [len(range(r, N, 3)) for r in range(3)]
    assert wide[:4] == (N, *by_return)
    assert legacy == ((N, *by_return, 0, 0) if point_format < 6 else (0,) * 6)
    out = laspy.read(str(tmp_path / f"out.{suffix}"))
    np.testing.assert_array_equal(out.X, source.X)
    assert io.read_cloud(tmp_path / f"out.{suffix}").n_points == N


@pytest.mark.parametrize("suffix", ["las", "laz"])
def test_a_copc_input_gives_a_plain_labeled_file(tmp_path, suffix):
    """A Cloud Optimized Point Cloud (a LAZ 1.4 with a "copc" info VLR and hierarchy EVLR, as
    copclib, PDAL and untwine write it) failed every LAS/LAZ output with laspy's
    NotImplementedError "Writing COPC is not supported" (exit 1; a job failed internal). The
    labeled file is a plain LAS/LAZ of the same points in the same order, its other records
    (the WKT) kept."""
    from laspy.vlrs.known import WktCoordinateSystemVlr
    from laspy.vlrs.vlrlist import VLRList

    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales, header.offsets = [0.001] * 3, [5.0e5, 4.0e6, 0.0]
    header.vlrs.append(laspy.VLR("copc", 1, "COPC info VLR", bytes(160)))
    header.evlrs = VLRList(
        [
            laspy.VLR("copc", 1000, "EPT hierarchy", bytes(32)),
            WktCoordinateSystemVlr('PROJCS["WGS 84 / UTM zone 33N"]'),
        ]
    )
    las = laspy.LasData(header, laspy.ScaleAwarePointRecord.zeros(N, header=header))
    las.x, las.y, las.z = geo_points().T
    las.write(str(tmp_path / "in.copc.laz"), do_compress=True)
    source = laspy.read(str(tmp_path / "in.copc.laz"))
    assert type(source.header.vlrs[0]).__name__ == "CopcInfoVlr"  # laspy reads it as COPC
    cloud = io.read_cloud(tmp_path / "in.copc.laz")
    detection = make_detection(cloud.points)

    io.write_detection(tmp_path / f"out.{suffix}", cloud, detection)

    out = laspy.read(str(tmp_path / f"out.{suffix}"))
    assert not [r for r in [*out.header.vlrs, *out.header.evlrs] if r.user_id == "copc"]
    assert [type(r) for r in out.header.evlrs] == [WktCoordinateSystemVlr]
    np.testing.assert_array_equal(out.X, source.X)
    np.testing.assert_array_equal(out.sharpness, detection.sharpness)


@pytest.mark.parametrize("suffix", ["las", "laz"])
def test_las_is_read_and_written_chunk_by_chunk_as_one_piece(tmp_path, monkeypatch, suffix):
    """Chunks of 64 records: 2,000 points read and written back in 32 pieces give the same
    coordinates, dimensions and labels as one piece would, and the cloud holds no records."""
    from mslcore.io import las as las_io

    monkeypatch.setattr(las_io, "CHUNK_POINTS", 64)
    points = geo_points(2_000)
    write_las_file(tmp_path / f"in.{suffix}", points, point_format=7, version="1.4")
    cloud = io.read_cloud(tmp_path / f"in.{suffix}")
    assert isinstance(cloud.las, las_io.LasSource)
    np.testing.assert_allclose(cloud.coordinates(), points, atol=1e-9)
    np.testing.assert_array_equal(cloud.properties["intensity"], np.arange(2_000) % 1000)
    detection = make_detection(cloud.points)
    detection.outliers = np.isin(np.arange(2_000), [3, 700, 1999])

    io.write_detection(tmp_path / "out.laz", cloud, detection)

    out = laspy.read(str(tmp_path / "out.laz"))
    source = laspy.read(str(tmp_path / f"in.{suffix}"))
    assert out.header.point_count == 2_000
    for name in ("X", "Y", "Z", "intensity", "gps_time", "return_number"):
        np.testing.assert_array_equal(out[name], source[name])
    np.testing.assert_array_equal(out.sharpness, detection.sharpness)
    classes = np.where(detection.labels, 64, 2)
    classes[detection.outliers] = 7
    np.testing.assert_array_equal(out.classification, classes)
    np.testing.assert_array_equal(np.flatnonzero(out.outlier), [3, 700, 1999])


def test_a_las_file_changed_after_reading_is_not_written_from(tmp_path):
    write_las_file(tmp_path / "in.las", geo_points(), point_format=6, version="1.4")
    cloud = io.read_cloud(tmp_path / "in.las")
    with open(tmp_path / "in.las", "ab") as stream:
        stream.write(b"\0" * 30)
    error = code_of(
        lambda: io.write_detection(tmp_path / "o.las", cloud, make_detection(cloud.points))
    )
    assert error == "unreadable"
    assert not (tmp_path / "o.las").exists()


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


@settings(max_examples=60, deadline=None)
@given(
    n=st.integers(1, 5000),
    max_points=st.integers(1, 3000),
    sharp_share=st.sampled_from([0.0, 0.01, 0.3, 0.7, 1.0]),
    seed=st.integers(0, 2**16),
)
def test_a_view_holds_every_sharp_point_it_can_and_exactly_its_size(
    n, max_points, sharp_share, seed
):
    detection = make_detection(box_points(n, seed), seed, threshold=1 - sharp_share)
    rows = detection.view_rows(max_points)
    sharp = np.flatnonzero(detection.labels)
    assert len(rows) == min(n, max_points) and np.all(np.diff(rows) > 0)
    assert 0 <= rows.min() and rows.max() < n
    drawn = np.count_nonzero(detection.labels[rows])
    # every sharp point while they fit in half the view, else at least half the view
    assert drawn == len(sharp) or drawn >= max_points // 2
    assert np.array_equal(rows, detection.view_rows(max_points))  # the same view every time
    view = detection.take(rows)
    assert view.n_points == len(rows) and np.array_equal(view.labels, detection.labels[rows])
