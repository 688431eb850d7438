"""Tests of E57 input (mslcore.io.e57 through mslcore.io): posed scans merged, properties kept,
hostile and empty files refused with one line.

Every file is written with pye57 (``E57.write_scan_raw``), or, for what that cannot write
(spherical coordinates, 16-bit colours, normals, empty scans, images), with its libE57 bindings:
the writers are in ``tests.e57_files``.
"""

from __future__ import annotations

import os
import re
import shutil
import time

import numpy as np
import pye57
import pytest
from plyfile import PlyData

from mslcore import io
from mslcore.errors import InputError
from mslcore.io import e57
from mslcore.result import Detection
from tests.e57_files import (
    N0,
    N1,
    POSES,
    expected_cloud,
    hostile_copies,
    posed,
    rewrite_xml,
    scan_data,
    write_empty_scan,
    write_images_only,
    write_spherical_scan,
)


@pytest.fixture()
def two_scans(tmp_path):
    """A two-scan file, different poses; the second scan flags some records invalid."""
    path = tmp_path / "site.e57"
    scans = [scan_data(N0, 0), scan_data(N1, 1, invalid=True)]
    with pye57.E57(str(path), mode="w") as image:
        for index, (data, (rotation, translation)) in enumerate(zip(scans, POSES)):
            image.write_scan_raw(
                data, name=f"station {index}", rotation=rotation, translation=translation
            )
    return path, scans


def test_two_posed_scans_are_merged_with_their_poses_and_properties(two_scans):
    path, scans = two_scans
    points, properties = expected_cloud(scans)
    assert len(points) < N0 + N1  # the invalid records are gone
    cloud = io.read_cloud(path)
    assert cloud.format == "e57" and cloud.normals is None and cloud.las is None
    assert cloud.points.dtype == np.float64 and cloud.points.shape == points.shape
    np.testing.assert_allclose(cloud.points, points, rtol=0, atol=1e-9)
    assert list(cloud.properties) == ["intensity", "red", "green", "blue", "scan"]
    for name, values in properties.items():
        assert cloud.properties[name].dtype == values.dtype, name
        np.testing.assert_array_equal(cloud.properties[name], values, err_msg=name)
    # the same, a few records at a time (memory: the merged cloud plus one chunk's buffers)
    chunked = e57.read_e57(path, io.MAX_POINTS, chunk=37)
    np.testing.assert_array_equal(chunked.points, cloud.points)
    for name, values in cloud.properties.items():
        np.testing.assert_array_equal(chunked.properties[name], values)


def test_pye57_reads_the_same_points(two_scans):
    """Our reader and pye57's own ``read_scan`` (pyquaternion poses) agree."""
    path, _ = two_scans
    with pye57.E57(str(path)) as image:
        theirs = [
            image.read_scan(i, intensity=True, colors=True, ignore_missing_fields=True)
            for i in range(2)
        ]
    points = np.concatenate(
        [np.column_stack([scan[f"cartesian{axis}"] for axis in "XYZ"]) for scan in theirs]
    )
    np.testing.assert_allclose(io.read_cloud(path).points, points, rtol=0, atol=1e-9)


def test_the_labeled_ply_keeps_intensity_colour_and_scan(two_scans, tmp_path):
    path, _ = two_scans
    cloud = io.read_cloud(path)
    n = cloud.n_points
    detection = Detection(
        points=cloud.points,
        normals=np.zeros((n, 3), np.float32),
        sharpness=np.zeros(n, np.float32),
        labels=np.zeros(n, bool),
        threshold=0.5,
    )
    out = tmp_path / "site.sharp.ply"
    io.write_detection(out, cloud, detection)
    vertex = PlyData.read(str(out))["vertex"]
    names = [p.name for p in vertex.properties]
    assert names[:8] == ["x", "y", "z", "intensity", "red", "green", "blue", "scan"]
    assert {"sharp", "sharpness", "nx"} <= set(names)
    for name, values in cloud.properties.items():
        assert vertex[name].dtype == values.dtype, name
        np.testing.assert_array_equal(vertex[name], values, err_msg=name)
    xyz = np.column_stack([vertex[axis] for axis in "xyz"])
    np.testing.assert_array_equal(xyz, cloud.points)  # float64 kept: the poses are not float32
    with pytest.raises(InputError) as info:  # LAS output stays LAS input's
        io.write_detection(tmp_path / "site.las", cloud, detection)
    assert info.value.code == "unsupported_output"


def test_inspect_counts_every_record_without_reading_points(two_scans):
    path, _ = two_scans
    assert io.inspect_cloud(path) == io.CloudInfo("e57", N0 + N1, False)
    # a corrupt point section: inspection reads the header and XML only, the read finds it
    data = bytearray(path.read_bytes())
    xml_offset = int.from_bytes(data[24:32], "little")
    assert xml_offset > 3000
    data[2000:2100] = bytes(100)
    path.write_bytes(bytes(data))
    assert io.inspect_cloud(path).n_points == N0 + N1
    with pytest.raises(InputError) as info:
        io.read_cloud(path)
    assert info.value.code == "unreadable" and "checksum" in str(info.value)


def test_detect_format_sniffs_the_signature(two_scans, tmp_path):
    path, _ = two_scans
    assert io.detect_format(path) == "e57"
    upload = tmp_path / "upload"  # no extension: the API's raw-body uploads
    shutil.copy(path, upload)
    assert io.detect_format(upload) == "e57"
    assert io.read_cloud(upload).n_points == io.read_cloud(path).n_points
    assert io.inspect_cloud(upload).format == "e57"
    assert io.detect_format(tmp_path / "SITE.E57") == "e57"  # by extension, any case
    assert "e57" in io.INPUT_FORMATS


def test_declared_counts_above_max_points_are_refused_before_reading(two_scans, monkeypatch):
    path, _ = two_scans
    data = bytearray(path.read_bytes())
    data[2000:2100] = bytes(100)  # a corrupt body is never reached
    path.write_bytes(bytes(data))
    monkeypatch.setattr(io.cloud, "MAX_POINTS", N0 + N1 - 1)
    for read in (lambda p: io.read_cloud(p, mesh_points=16), io.inspect_cloud):
        with pytest.raises(InputError) as info:
            read(path)
        assert info.value.code == "too_large"
        assert f"declares {N0 + N1} points" in str(info.value)


@pytest.mark.parametrize(
    ("writer", "detail"),
    [
        (write_images_only, "1 image only"),
        (lambda path: pye57.E57(str(path), mode="w").close(), "no scans"),
        (write_empty_scan, "1 empty scan"),
    ],
)
def test_a_file_without_3d_points_says_so(tmp_path, writer, detail):
    path = tmp_path / "photos.e57"
    writer(path)
    for read in (io.read_cloud, io.inspect_cloud):
        with pytest.raises(InputError) as info:
            read(path)
        assert info.value.code == "empty"
        assert str(info.value) == (
            f"'photos.e57' holds no 3-D points ({detail}); export the scans as points"
        )


def test_truncated_and_corrupt_files_are_one_line_errors(two_scans, tmp_path, capfd):
    path, _ = two_scans
    folder = tmp_path / "hostile"
    folder.mkdir()
    codes = {}
    for copy in hostile_copies(path, folder):
        for read in (io.read_cloud, io.inspect_cloud):
            if read is io.inspect_cloud and copy.name == "flipped.e57":
                continue  # the header and XML are intact: only the read finds it
            start = time.monotonic()
            with pytest.raises(InputError) as info:
                read(copy)
            assert time.monotonic() - start < 5, copy.name
            message = str(info.value)
            assert "\n" not in message and len(message) < 300 and copy.name in message, message
            codes[copy.name] = info.value.code
    assert codes["cut_1024.e57"] == codes["cut_last.e57"] == "truncated"
    assert codes[f"cut_{len(path.read_bytes()) // 2}.e57"] == "truncated"
    assert codes["random.e57"] == codes["flipped.e57"] == codes["bad_xml.e57"] == "unreadable"
    assert set(codes.values()) <= {"truncated", "unreadable"}, codes
    assert capfd.readouterr().err == ""  # libE57 prints nothing of its own


def test_spherical_scans_16_bit_colour_and_normals(tmp_path):
    path = tmp_path / "sphere.e57"
    n = 500
    rng = np.random.default_rng(3)
    ranges = rng.uniform(1.0, 20.0, n)
    azimuth = rng.uniform(-np.pi, np.pi, n)
    elevation = rng.uniform(-1.2, 1.2, n)
    state = rng.choice([0, 0, 0, 2], n)
    red = rng.integers(0, 65536, n)
    normals = rng.normal(size=(n, 3)).astype(np.float32)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    rotation = POSES[1][0]
    with pye57.E57(str(path), mode="w") as image:
        image.image_file.extensionsAdd("nor", "http://www.libe57.org/E57_NOR_surface_normals.txt")
        write_spherical_scan(image, ranges, azimuth, elevation, state, red, normals, rotation)
    keep = state == 0
    local = np.column_stack(
        [
            ranges * np.cos(elevation) * np.cos(azimuth),
            ranges * np.cos(elevation) * np.sin(azimuth),
            ranges * np.sin(elevation),
        ]
    )[keep]
    assert io.inspect_cloud(path) == io.CloudInfo("e57", n, True)
    cloud = io.read_cloud(path)
    np.testing.assert_allclose(cloud.points, posed(local, rotation, 0.0), rtol=0, atol=1e-9)
    np.testing.assert_allclose(cloud.normals, posed(normals[keep], rotation, 0.0), atol=1e-6)
    assert cloud.properties["red"].dtype == np.uint16
    np.testing.assert_array_equal(cloud.properties["red"], red[keep])
    assert list(cloud.properties) == ["red", "scan"]


def test_scans_without_colour_get_zeros(tmp_path):
    path = tmp_path / "mixed.e57"
    plain = {key: value for key, value in scan_data(N0, 0).items() if key.startswith("cart")}
    coloured = scan_data(N1, 1)
    with pye57.E57(str(path), mode="w") as image:
        image.write_scan_raw(plain)
        image.write_scan_raw(coloured)
    cloud = io.read_cloud(path)
    assert cloud.n_points == N0 + N1
    np.testing.assert_array_equal(cloud.properties["red"][:N0], 0)
    np.testing.assert_array_equal(cloud.properties["red"][N0:], coloured["colorRed"])
    np.testing.assert_array_equal(cloud.properties["scan"], np.repeat([0, 1], [N0, N1]))


def test_the_api_takes_e57_uploads(two_scans):
    """The upload's suffix survives (``service.uploads``) and its inspection passes."""
    from service.jobs import JobService
    from service.schemas import JobParametersIn
    from service.uploads import RAW_TYPES, _suffix_of

    path, _ = two_scans
    assert _suffix_of("Site Survey.E57") == ".e57"
    assert RAW_TYPES["application/octet-stream"] == ""  # a raw E57 body is sniffed
    info = JobService._inspect(path, JobParametersIn(), 10**6)
    assert (info.format, info.n_points, info.float64) == ("e57", N0 + N1, True)
    with pytest.raises(InputError) as info:
        JobService._inspect(path, JobParametersIn(output_format="las"), 10**6)
    assert info.value.code == "unsupported_output"
    with pytest.raises(InputError) as info:
        JobService._inspect(path, JobParametersIn(normals="input"), 10**6)
    assert info.value.code == "no_normals"


def test_detect_labels_an_uploaded_e57(client, two_scans):
    """End to end: POST /v1/detect with an E57; the labeled PLY keeps its properties."""
    path, scans = two_scans
    points, properties = expected_cloud(scans)
    response = client.post("/v1/detect", files={"file": ("site.e57", path.read_bytes())})
    assert response.status_code == 200, response.text
    result = path.parent / "result.ply"
    result.write_bytes(response.content)
    vertex = PlyData.read(str(result))["vertex"]
    assert len(vertex.data) == len(points)
    np.testing.assert_allclose(
        np.column_stack([vertex[axis] for axis in "xyz"]), points, rtol=0, atol=1e-9
    )
    for name in ("intensity", "red", "scan"):
        np.testing.assert_array_equal(vertex[name], properties[name])
    assert set(np.unique(vertex["sharp"])) <= {0, 1}
    os.remove(result)


def test_every_record_invalid_is_empty(tmp_path):
    """A scanner grid with no return anywhere: inspection passes (it counts records), the read
    says why nothing is left."""
    path = tmp_path / "dark.e57"
    n = 100
    with pye57.E57(str(path), mode="w") as image:
        image.image_file.extensionsAdd("nor", "http://www.libe57.org/E57_NOR_surface_normals.txt")
        zeros = np.zeros(n)
        state = np.full(n, 2)
        write_spherical_scan(
            image, zeros + 1, zeros, zeros, state, zeros, np.zeros((n, 3)), [1, 0, 0, 0]
        )
    assert io.inspect_cloud(path).n_points == n
    with pytest.raises(InputError) as info:
        io.read_cloud(path)
    assert info.value.code == "empty"
    assert str(info.value) == "all 100 points of 'dark.e57' are flagged invalid (no return)"


# ------------------------------------------------------------------------ hostile XML sections
# A crafted XML section with valid page checksums (``rewrite_xml``): what a corrupt byte cannot
# produce (libE57 checks a CRC on every page) but a hostile upload can.


def _first(old: str, new: str):
    def edit(xml: str) -> str:
        assert old in xml, old
        return xml.replace(old, new, 1)

    return edit


_LAUGHS = (
    '<!DOCTYPE e57Root [<!ENTITY a "aaaaaaaaaa">'
    + "".join(f'<!ENTITY {chr(98 + i)} "{("&" + chr(97 + i) + ";") * 10}">' for i in range(8))
    + "]>"
)
HOSTILE_XML = {
    # name: (edit, code of inspect_cloud or None where only the read finds it, code of read_cloud)
    "huge_count": (_first(f'recordCount="{N0}"', 'recordCount="1000000000000"'), "too_large"),
    "count_past_the_file": (_first(f'recordCount="{N0}"', 'recordCount="50000000"'), "truncated"),
    "negative_count": (_first(f'recordCount="{N0}"', 'recordCount="-5"'), "unreadable"),
    "count_plus_one": (_first(f'recordCount="{N0}"', f'recordCount="{N0 + 1}"'), None, "truncated"),
    "bad_offset": (_first('fileOffset="48"', 'fileOffset="99999999"'), None, "unreadable"),
    "no_z": (
        lambda xml: re.sub(r"<cartesianZ [^>]*(/>|>[^<]*</cartesianZ>)", "", xml, count=1),
        "bad_shape",
    ),
    "zero_rotation": (
        lambda xml: re.sub(
            r'<rotation type="Structure">.*?</rotation>',
            '<rotation type="Structure">'
            + "".join(f'<{axis} type="Float">0</{axis}>' for axis in "wxyz")
            + "</rotation>",
            xml,
            count=1,
            flags=re.S,
        ),
        "unreadable",
    ),
    "half_rotation": (
        lambda xml: re.sub(r'<w type="Float">[^<]*</w>', "", xml, count=1),
        "unreadable",
    ),
    # libE57 read a pose's Float text that is no finite number as 0: the scan was placed
    # where its file does not put it, silently (a translation of (NaN, -2, 0.5) read as x = 0)
    "nan_translation": (
        _first('<x type="Float">1e+01</x>', '<x type="Float">NaN</x>'),
        "unreadable",
    ),
    "text_translation": (
        _first('<x type="Float">1e+01</x>', '<x type="Float">abc</x>'),
        "unreadable",
    ),
    "inf_rotation": (
        lambda xml: re.sub(r'<w type="Float">[^<]*</w>', '<w type="Float">INF</w>', xml, count=1),
        "unreadable",
    ),
    "not_well_formed": (lambda xml: xml[: len(xml) // 2], "unreadable"),
    "billion_laughs": (
        lambda xml: xml.replace("?>", "?>" + _LAUGHS, 1).replace(
            "<![CDATA[ASTM E57 3D Imaging Data File]]>", "&i;"
        ),
        "unreadable",
    ),
    # libE57 takes minutes over these: refused from expat's streaming pass
    "deep": (
        _first(
            '<coordinateMetadata type="String"/>',
            '<coordinateMetadata type="String"/>' + '<a type="Structure">' * 100 + "</a>" * 100,
        ),
        "unreadable",
    ),
    "wide": (
        _first(
            '<coordinateMetadata type="String"/>',
            '<coordinateMetadata type="String"/><w type="Vector">'
            + '<v type="Float"/>' * 7000
            + "</w>",
        ),
        "unreadable",
    ),
}


@pytest.mark.parametrize("mutation", list(HOSTILE_XML))
def test_a_hostile_xml_section_is_refused_in_bounded_time(tmp_path, mutation):
    path = tmp_path / f"{mutation}.e57"
    with pye57.E57(str(path), mode="w") as image:
        image.write_scan_raw(scan_data(N0, 0), rotation=POSES[0][0], translation=POSES[0][1])
    edit, inspect_code, *read_code = HOSTILE_XML[mutation]
    rewrite_xml(path, edit)
    expected = {io.inspect_cloud: inspect_code, io.read_cloud: (read_code or [inspect_code])[0]}
    for read, code in expected.items():
        start = time.monotonic()
        if code is None:
            read(path)  # consistent XML: inspection passes, the points are read by the worker
            continue
        with pytest.raises(InputError) as info:
            read(path)
        assert time.monotonic() - start < 5, (mutation, read.__name__)
        assert info.value.code == code, (read.__name__, str(info.value))
        message = str(info.value)
        assert "\n" not in message and len(message) < 300 and path.name in message, message


def test_rewrite_xml_keeps_a_file_readable(two_scans):
    path, _ = two_scans
    before = io.read_cloud(path)
    rewrite_xml(path, lambda xml: xml)
    np.testing.assert_array_equal(io.read_cloud(path).points, before.points)
