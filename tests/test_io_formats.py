"""Tests of mslcore.io over one valid file of every input format (the ``samples`` fixture):
each reads, meshes keep their vertex order or are sampled with a seed, LAS and LAZ convert into
each other keeping the record, and truncated, corrupted or random bytes raise only InputError.
"""

from __future__ import annotations

import os
import time

import laspy
import numpy as np
import pytest
import trimesh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mslcore import io
from mslcore.errors import InputError
from tests.io_files import (
    code_of,
    cube_points,
    las_file,
    make_detection,
    write_ply_file,
)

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
    assert cloud.points.dtype in (np.float32, np.float64) and cloud.points.shape[1] == 3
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


@pytest.mark.parametrize("binary", [True, False])
@pytest.mark.parametrize("value", [np.nan, np.inf])
def test_an_stl_vertex_that_is_not_a_number_is_refused_not_dropped(tmp_path, binary, value):
    """trimesh's processing of an STL drops every triangle with a NaN or infinite vertex, so
    such a file read as the rest of its points (a 20-triangle sphere lost one without a word):
    refused as ``non_finite``, as every other format is, for its vertices and its surface."""
    sphere = trimesh.creation.icosphere(subdivisions=1)
    triangles = sphere.vertices[sphere.faces]
    triangles[3, 1, 0] = value
    path = tmp_path / "hole.stl"
    if binary:
        records = np.zeros(
            len(triangles), dtype=[("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")]
        )
        records["v"] = triangles
        path.write_bytes(bytes(80) + np.uint32(len(triangles)).tobytes() + records.tobytes())
    else:
        facets = "".join(
            "facet normal 0 0 1\nouter loop\n"
            + "".join(f"vertex {x} {y} {z}\n" for x, y, z in triangle)
            + "endloop\nendfacet\n"
            for triangle in triangles
        )
        path.write_text(f"solid s\n{facets}endsolid s\n")
    for sampling in io.MESH_SAMPLINGS:
        with pytest.raises(InputError) as error:
            io.read_cloud(path, mesh_sampling=sampling)
        assert error.value.code == "non_finite", (sampling, str(error.value))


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


@pytest.mark.parametrize(("version", "point_format"), [((1, 0), 0), ((1, 0), 1), ((1, 1), 3)])
@pytest.mark.parametrize("target", ["las", "laz"])
def test_a_las_of_a_version_laspy_does_not_write_is_labeled_in_one_it_does(
    tmp_path, version, point_format, target
):
    """A LAS 1.0 file (or a point format its version does not define: format 3 in a 1.1
    header) was read, then its LAS/LAZ output failed with laspy's FileVersionNotSupported
    (``mslnet detect`` exit 1, a job ``internal``): it is written in the first version that
    holds its point format, the records unchanged (1.0 and 1.1 headers are laid out as 1.2's)."""
    points = np.round(cube_points()[0], 3)
    path = las_file(tmp_path / "old.las", points, point_format)
    data = bytearray(path.read_bytes())
    data[24:26] = bytes(version)
    path.write_bytes(bytes(data))
    cloud = io.read_cloud(path)
    detection = make_detection(cloud.points)
    io.write_detection(tmp_path / f"out.{target}", cloud, detection)
    written = laspy.read(str(tmp_path / f"out.{target}"))
    assert written.header.point_format.id == point_format
    assert (written.header.version.major, written.header.version.minor) == {
        0: (1, 1),
        1: (1, 1),
        3: (1, 2),
    }[point_format]
    np.testing.assert_array_equal(written.X, np.asarray(laspy.read(str(path)).X))
    np.testing.assert_array_equal(written["sharpness"], detection.sharpness)


@pytest.mark.parametrize("minor", [0, 2, 3])
def test_a_las_1_4_whose_version_bytes_say_older_is_unreadable_naming_its_count(tmp_path, minor):
    """A LAS 1.4 file whose version bytes say 1.0 (1.2, 1.3) keeps its point count where those
    versions have none, so its header read 0 points and it was refused too_few_points, as if
    empty; it is unreadable, its count set against the records its bytes hold."""
    path = las_file(tmp_path / "new.las", cube_points(500)[0], 6)
    data = bytearray(path.read_bytes())
    data[24:26] = bytes((1, minor))
    path.write_bytes(bytes(data))
    for call in (io.read_cloud, io.inspect_cloud):
        with pytest.raises(InputError) as caught:
            call(path)
        assert caught.value.code == "unreadable", caught.value
        message = str(caught.value)
        assert f"LAS 1.{minor} header declares 0 points" in message and "500 records" in message
        assert "a LAS 1.4 header's" in message and "\n" not in message


@pytest.mark.parametrize("extra", [3, 14])
@pytest.mark.parametrize("target", ["las", "laz"])
def test_a_las_with_bytes_no_vlr_describes_is_labeled_readably(tmp_path, extra, target):
    """Records longer than their point format with no Extra Bytes VLR to describe the rest
    (legal LAS; laspy reads them as one "ExtraBytes" array): the labeled file described them
    as an undocumented array whose byte count laspy reads back as option bits, so a file of
    14 such bytes came out unreadable, laspy and mslnet alike ("len(scales) (3) is not the
    same as the number of elements (14)"), after exit 0. Each byte is now its own uint8
    dimension, ``ExtraBytes_<i>``, its values kept."""
    points = np.round(cube_points()[0], 3)
    path = las_file(tmp_path / "plain.las", points, 1)
    data = path.read_bytes()
    length, start = int.from_bytes(data[105:107], "little"), int.from_bytes(data[96:100], "little")
    records = np.frombuffer(data[start : start + len(points) * length], np.uint8)
    padding = np.arange(len(points) * extra, dtype=np.uint8).reshape(len(points), extra)
    head = bytearray(data[:start])
    head[105:107] = (length + extra).to_bytes(2, "little")
    padded = np.hstack([records.reshape(len(points), length), padding])
    (tmp_path / "in.las").write_bytes(bytes(head) + padded.tobytes())
    cloud = io.read_cloud(tmp_path / "in.las")
    detection = make_detection(cloud.points)
    io.write_detection(tmp_path / f"out.{target}", cloud, detection)
    written = laspy.read(str(tmp_path / f"out.{target}"))
    for i in range(extra):
        np.testing.assert_array_equal(written[f"ExtraBytes_{i}"], padding[:, i])
    np.testing.assert_array_equal(written["sharpness"], detection.sharpness)
    assert io.read_cloud(tmp_path / f"out.{target}").n_points == len(points)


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


@pytest.mark.parametrize(
    ("point_format", "version"), [(4, "1.3"), (5, "1.4"), (9, "1.4"), (10, "1.4")]
)
def test_laz_with_waveform_packets_reads_and_writes_back(tmp_path, point_format, version):
    """Point formats 4, 5, 9 and 10 (wave packets: lazrs' Wavepacket13/14 items) were said to
    fail inside lazrs: laspy 2.7 with lazrs 0.8 reads and writes them, and the labeled LAZ and
    LAS keep every wave-packet field and the waveform EVLR of a LAS 1.4 file."""
    from laspy.vlrs.vlrlist import VLRList

    points = np.round(cube_points()[0], 3)
    n = len(points)
    header = laspy.LasHeader(point_format=point_format, version=version)
    header.scales, header.offsets = np.full(3, 0.001), np.zeros(3)
    if version == "1.4":
        header.evlrs = VLRList([laspy.VLR("LASF_Spec", 65535, "waveforms", bytes(8 * n))])
    las = laspy.LasData(header)
    las.x, las.y, las.z = points.T
    las.wavepacket_index = np.ones(n, np.uint8)
    las.wavepacket_offset = np.arange(n, dtype=np.uint64) * 8
    las.wavepacket_size = np.full(n, 8, np.uint32)
    las.return_point_wave_location = np.linspace(0, 1, n, dtype=np.float32)
    las.write(str(tmp_path / "in.laz"), do_compress=True, laz_backend=laspy.LazBackend.Lazrs)
    cloud = io.read_cloud(tmp_path / "in.laz")
    assert cloud.n_points == n
    detection = make_detection(cloud.points)
    for target in ("laz", "las"):
        io.write_detection(tmp_path / f"out.{target}", cloud, detection)
        written = laspy.read(str(tmp_path / f"out.{target}"))
        assert written.header.point_format.id == point_format
        for name in ("wavepacket_offset", "wavepacket_size", "return_point_wave_location"):
            np.testing.assert_array_equal(written[name], las[name])
        np.testing.assert_array_equal(written["sharpness"], detection.sharpness)
        assert len(written.header.evlrs or []) == (version == "1.4")
