"""What both smoke recipes ask of the service they started: ``/readyz`` within the cold start,
``POST /v1/detect`` of the included examples/part.ply answered with a labeled binary PLY (every
input point, in input order, with ``sharp`` and ``sharpness``), and ``/docs`` with the Swagger UI
files it names served from the install. urllib and a small PLY reader: standard library only.
"""

from __future__ import annotations

import re
import struct
import time
import urllib.error
import urllib.request
import uuid
from pathlib import Path

from smoke.common import REPO, SmokeFailure, say, tail

PART = REPO / "examples" / "part.ply"
READY_TIMEOUT = 600.0  # a cold start compiles the kernels: about 20 s on two idle cores
DETECT_TIMEOUT = 300.0
# PLY property type -> struct code
PLY_TYPES = {
    "char": "b",
    "int8": "b",
    "uchar": "B",
    "uint8": "B",
    "short": "h",
    "int16": "h",
    "ushort": "H",
    "uint16": "H",
    "int": "i",
    "int32": "i",
    "uint": "I",
    "uint32": "I",
    "float": "f",
    "float32": "f",
    "double": "d",
    "float64": "d",
}


def http(method: str, url: str, body: bytes | None = None, headers=None, timeout: float = 10.0):
    """(status, headers, body) of one request; network errors raise OSError."""
    request = urllib.request.Request(url, data=body, method=method, headers=headers or {})
    try:
        with urllib.request.urlopen(request, timeout=timeout) as response:
            return response.status, response.headers, response.read()
    except urllib.error.HTTPError as error:
        return error.code, error.headers, error.read()


def wait_ready(base: str, alive, logs: list[Path]) -> float:
    """Poll ``/readyz`` until it answers 200; returns the seconds it took."""
    start = time.monotonic()
    last = "no answer"
    while time.monotonic() - start < READY_TIMEOUT:
        if (why := alive()) is not None:
            raise SmokeFailure(
                f"{why} before the service was ready:\n" + "\n".join(map(tail, logs))
            )
        try:
            status, _, body = http("GET", f"{base}/readyz", timeout=5)
            if status == 200:
                return time.monotonic() - start
            last = f"{status} {body[:300].decode(errors='replace')}"
        except OSError as error:
            last = str(error)
        time.sleep(0.5)
    raise SmokeFailure(
        f"/readyz not ready after {READY_TIMEOUT:g} s (last: {last}):\n"
        + "\n".join(map(tail, logs))
    )


def ply_table(data: bytes) -> tuple[int, list[tuple[str, str]], int]:
    """(vertex count, [(property, struct code)], byte offset of the body) of a binary LE PLY."""
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise SmokeFailure(f"not a PLY file: {data[:120]!r}")
    header = data[:end].decode("ascii").splitlines()
    if "format binary_little_endian 1.0" not in header:
        raise SmokeFailure("the PLY is not binary little-endian")
    count, properties, element = None, [], None
    for line in header:
        words = line.split()
        if words[:1] == ["element"]:
            element = words[1]
            if element == "vertex":
                count = int(words[2])
        elif words[:1] == ["property"] and element == "vertex":
            if words[1] == "list" or words[1] not in PLY_TYPES:
                raise SmokeFailure(f"unexpected vertex property: {line}")
            properties.append((words[2], PLY_TYPES[words[1]]))
    if count is None:
        raise SmokeFailure("the PLY has no vertex element")
    return count, properties, end + len(b"end_header\n")


def vertices(data: bytes) -> tuple[list[str], list[tuple]]:
    count, properties, offset = ply_table(data)
    layout = struct.Struct("<" + "".join(code for _, code in properties))
    if len(data) < offset + count * layout.size:
        raise SmokeFailure(f"the PLY holds fewer bytes than its {count} vertices need")
    rows = [layout.unpack_from(data, offset + i * layout.size) for i in range(count)]
    return [name for name, _ in properties], rows


def detect_part(base: str) -> None:
    """POST /v1/detect of examples/part.ply; the answer must label every point, in input order."""
    source = PART.read_bytes()
    boundary = uuid.uuid4().hex
    body = (
        (
            f'--{boundary}\r\nContent-Disposition: form-data; name="file"; filename="part.ply"\r\n'
            "Content-Type: application/octet-stream\r\n\r\n"
        ).encode()
        + source
        + f"\r\n--{boundary}--\r\n".encode()
    )
    start = time.monotonic()
    status, headers, answer = http(
        "POST",
        f"{base}/v1/detect",
        body,
        {"Content-Type": f"multipart/form-data; boundary={boundary}"},
        timeout=DETECT_TIMEOUT,
    )
    seconds = time.monotonic() - start
    if status != 200:
        raise SmokeFailure(f"POST /v1/detect answered {status}: {answer[:500]!r}")
    names_in, rows_in = vertices(source)
    names_out, rows_out = vertices(answer)
    for name in ("x", "y", "z", "nx", "ny", "nz", "sharp", "sharpness", "outlier"):
        if name not in names_out:
            raise SmokeFailure(f"the labeled PLY has no {name!r} property: {names_out}")
    if len(rows_out) != len(rows_in):
        raise SmokeFailure(f"{len(rows_in)} points sent, {len(rows_out)} answered")
    xyz_in = [names_in.index(axis) for axis in "xyz"]
    xyz_out = [names_out.index(axis) for axis in "xyz"]
    for i, (a, b) in enumerate(zip(rows_in, rows_out, strict=True)):
        if [a[j] for j in xyz_in] != [b[j] for j in xyz_out]:
            raise SmokeFailure(f"point {i} moved or is out of order: {a} -> {b}")
    sharp = names_out.index("sharp")
    sharpness = names_out.index("sharpness")
    if not all(row[sharp] in (0, 1) and 0.0 <= row[sharpness] <= 1.0 for row in rows_out):
        raise SmokeFailure("sharp must be 0/1 and sharpness within [0, 1]")
    n_sharp = sum(row[sharp] for row in rows_out)
    say(
        f"POST /v1/detect part.ply: 200 in {seconds:.1f} s, {len(rows_out)} of {len(rows_in)} "
        f"points labeled in input order, {n_sharp} sharp (job {headers.get('X-Mslnet-Job')})"
    )


def docs_assets(base: str) -> None:
    """``/docs`` and the Swagger UI files it names answer 200 from this install (package data)."""
    status, _, page = http("GET", f"{base}/docs")
    if status != 200:
        raise SmokeFailure(f"GET /docs answered {status}")
    urls = re.findall(r'(?:src|href)="([^"]+)"', page.decode())
    if not urls or not all(url.startswith("/static/") for url in urls):
        raise SmokeFailure(f"/docs names files outside /static: {urls}")
    for url in urls:
        status, _, _ = http("GET", f"{base}{url}")
        if status != 200:
            raise SmokeFailure(f"GET {url} (named by /docs) answered {status}")
    say(f"/docs: {len(urls)} Swagger UI files served from the install")
