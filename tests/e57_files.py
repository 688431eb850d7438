"""Builders of the E57 files the tests of mslcore.io.e57 read, and what they should hold.

Posed box scans written with pye57 (``E57.write_scan_raw``); through its libE57 bindings what that
cannot write (spherical coordinates, 16-bit colours, normals, empty scans, images only); hostile
copies of a file (cut, random, flipped bytes); and ``rewrite_xml``, which replaces a file's XML
section with fresh page CRCs, so a crafted section gets past libE57's checksums as a hostile upload
would. Used by ``test_e57``; not a test module itself.
"""

from __future__ import annotations

import numpy as np
import pye57
from pye57 import libe57
from scipy.spatial.transform import Rotation

from worker.warmup import warm_up_cloud

N0, N1 = 300, 400
#: two poses: (w, x, y, z) unit quaternions and translations
POSES = [
    (np.array([np.cos(np.pi / 8), 0.0, 0.0, np.sin(np.pi / 8)]), np.array([10.0, -2.0, 0.5])),
    (np.array([0.5, 0.5, 0.5, 0.5]), np.array([-3.0, 4.0, 100.0])),
]


def box_points(n: int, seed: int) -> np.ndarray:
    """(n, 3) points on the surface of a 2 x 1 x 0.5 box, as float32 values (E57 singles)."""
    return warm_up_cloud(n, seed).astype(np.float32).astype(np.float64)


def posed(points: np.ndarray, quaternion: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """``points`` rotated by the (w, x, y, z) ``quaternion``, then moved by ``translation``."""
    w, x, y, z = quaternion
    return Rotation.from_quat([x, y, z, w]).apply(points) + translation


def scan_data(n: int, seed: int, invalid: bool = False) -> dict[str, np.ndarray]:
    """The columns of one cartesian scan for ``write_scan_raw``: box points, intensity, 8-bit
    colour, and with ``invalid`` some records flagged invalid."""
    rng = np.random.default_rng(seed + 100)
    points = box_points(n, seed)
    data = {
        "cartesianX": points[:, 0],
        "cartesianY": points[:, 1],
        "cartesianZ": points[:, 2],
        "intensity": rng.uniform(0.0, 1.0, n).astype(np.float32),
        "colorRed": rng.integers(0, 256, n).astype(np.uint8),
        "colorGreen": rng.integers(0, 256, n).astype(np.uint8),
        "colorBlue": rng.integers(0, 256, n).astype(np.uint8),
    }
    if invalid:  # 1: a direction only, 2: no return; both dropped
        data["cartesianInvalidState"] = rng.choice([0, 0, 0, 1, 2], n).astype(np.int8)
    return data


def expected_cloud(scans):
    """Merged points and properties of ``scans`` (posed with ``POSES``), invalid ones dropped."""
    points, columns = [], {"intensity": [], "red": [], "green": [], "blue": [], "scan": []}
    for index, (data, (rotation, translation)) in enumerate(zip(scans, POSES)):
        keep = data.get("cartesianInvalidState", np.zeros(len(data["cartesianX"]))) == 0
        local = np.column_stack([data[f"cartesian{axis}"][keep] for axis in "XYZ"])
        points.append(posed(local, rotation, translation))
        columns["intensity"].append(data["intensity"][keep])
        for name, field in (("red", "colorRed"), ("green", "colorGreen"), ("blue", "colorBlue")):
            columns[name].append(data[field][keep])
        columns["scan"].append(np.full(int(keep.sum()), index, np.uint16))
    return np.concatenate(points), {name: np.concatenate(v) for name, v in columns.items()}


def entry(file, guid: str):
    """An empty images2D or data3D entry (a structure with its guid)."""
    node = libe57.StructureNode(file)
    node.set("guid", libe57.StringNode(file, guid))
    return node


def write_images_only(path):
    """A file with one pinhole image (a 16-byte blob) and no data3D scans."""
    with pye57.E57(str(path), mode="w") as image:
        file = image.image_file
        picture = entry(file, "{image-0}")
        pinhole = libe57.StructureNode(file)
        blob = libe57.BlobNode(file, 16)
        pinhole.set("jpegImage", blob)
        pinhole.set("imageWidth", libe57.IntegerNode(file, 4))
        pinhole.set("imageHeight", libe57.IntegerNode(file, 4))
        picture.set("pinholeRepresentation", pinhole)
        image.root["images2D"].append(picture)
        blob.write(np.arange(16, dtype=np.uint8), 0, 16)


def write_empty_scan(path):
    """One data3D entry whose points list has no records (pye57's write_scan_raw needs some)."""
    with pye57.E57(str(path), mode="w") as image:
        file = image.image_file
        scan = entry(file, "{scan-0}")
        prototype = libe57.StructureNode(file)
        for axis in "XYZ":
            prototype.set(f"cartesian{axis}", libe57.FloatNode(file, 0.0))
        records = libe57.CompressedVectorNode(file, prototype, libe57.VectorNode(file, True))
        scan.set("points", records)
        image.data3d.append(scan)
        _, buffers = image.make_buffers(["cartesianX", "cartesianY", "cartesianZ"], 1)
        records.writer(buffers).close()


def hostile_copies(path, folder):
    """name -> bytes: cut copies, random bytes, a random header after the signature, a flipped
    body page."""
    data = path.read_bytes()
    rng = np.random.default_rng(7)
    copies = {f"cut_{size}.e57": data[:size] for size in (4, 47, 48, 1024, len(data) // 2)}
    copies["cut_last.e57"] = data[:-1]
    copies["random.e57"] = rng.integers(0, 256, 5000, dtype=np.uint8).tobytes()
    copies["signed_random.e57"] = b"ASTM-E57" + rng.integers(0, 256, 5000, np.uint8).tobytes()
    copies["appended.e57"] = data + bytes(1024)
    flipped = bytearray(data)
    flipped[1500:1600] = rng.integers(0, 256, 100, dtype=np.uint8).tobytes()
    copies["flipped.e57"] = bytes(flipped)
    xml = bytearray(data)
    offset = int.from_bytes(data[24:32], "little")
    xml[offset + 10 : offset + 40] = b"<" * 30
    copies["bad_xml.e57"] = bytes(xml)
    for name, body in copies.items():
        (folder / name).write_bytes(body)
    return [folder / name for name in copies]


def write_spherical_scan(image, ranges, azimuth, elevation, state, red, normals, rotation):
    """A scan in spherical coordinates with 16-bit red, normals (E57 extension) and a pose."""
    file = image.image_file
    scan = libe57.StructureNode(file)
    scan.set("guid", libe57.StringNode(file, "{spherical}"))
    pose = libe57.StructureNode(file)
    quaternion = libe57.StructureNode(file)
    for axis, value in zip("wxyz", rotation):
        quaternion.set(axis, libe57.FloatNode(file, float(value)))
    pose.set("rotation", quaternion)  # no translation: zero
    scan.set("pose", pose)
    prototype = libe57.StructureNode(file)
    for name in ("sphericalRange", "sphericalAzimuth", "sphericalElevation"):
        prototype.set(name, libe57.FloatNode(file, 0.0, libe57.E57_DOUBLE, -1e9, 1e9))
    prototype.set("sphericalInvalidState", libe57.IntegerNode(file, 0, 0, 2))
    prototype.set("colorRed", libe57.IntegerNode(file, 0, 0, 65535))
    for axis in "XYZ":
        prototype.set(f"nor:normal{axis}", libe57.FloatNode(file, 0.0, libe57.E57_SINGLE, -1, 1))
    records = libe57.CompressedVectorNode(file, prototype, libe57.VectorNode(file, True))
    scan.set("points", records)
    image.data3d.append(scan)
    columns = {
        "sphericalRange": ranges,
        "sphericalAzimuth": azimuth,
        "sphericalElevation": elevation,
        "sphericalInvalidState": state.astype(np.int16),
        "colorRed": red.astype(np.uint16),
        "nor:normalX": normals[:, 0].copy(),
        "nor:normalY": normals[:, 1].copy(),
        "nor:normalZ": normals[:, 2].copy(),
    }
    buffers = libe57.VectorSourceDestBuffer()
    for name, values in columns.items():
        buffers.append(libe57.SourceDestBuffer(file, name, values, len(values), True, True))
    writer = records.writer(buffers)
    writer.write(len(ranges))
    writer.close()


# ------------------------------------------------------------------------ hostile XML sections
# libE57 checks a CRC-32C on every 1024-byte page (1020 bytes and a checksum): a crafted XML
# section needs fresh ones to reach the parser.

_CRC_TABLE = []
for _byte in range(256):
    _crc = _byte
    for _ in range(8):
        _crc = (_crc >> 1) ^ 0x82F63B78 if _crc & 1 else _crc >> 1
    _CRC_TABLE.append(_crc)


def crc32c(data: bytes) -> int:
    """The CRC-32C (Castagnoli) of ``data``, as E57 pages carry it."""
    crc = 0xFFFFFFFF
    for byte in data:
        crc = _CRC_TABLE[(crc ^ byte) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFFFFFF


def rewrite_xml(path, edit) -> None:
    """Replace the XML section (at the end of a pye57 file) by ``edit(xml)``, re-paged with
    fresh CRCs and a matching header."""
    data = path.read_bytes()
    logical = b"".join(data[i : i + 1020] for i in range(0, len(data), 1024))
    xml_offset, xml_length = (int.from_bytes(data[i : i + 8], "little") for i in (24, 32))
    start = xml_offset - xml_offset // 1024 * 4
    xml = edit(logical[start : start + xml_length].decode()).encode()
    logical = bytearray(logical[:start] + xml)
    logical += bytes(-len(logical) % 1020)
    pages = len(logical) // 1020
    logical[16:40] = b"".join(v.to_bytes(8, "little") for v in (pages * 1024, xml_offset, len(xml)))
    chunks = (bytes(logical[i * 1020 : (i + 1) * 1020]) for i in range(pages))
    path.write_bytes(b"".join(chunk + crc32c(chunk).to_bytes(4, "big") for chunk in chunks))
