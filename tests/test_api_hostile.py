"""The API's upload inspection against hostile headers: it reads headers only (``inspect_cloud``),
so no upload makes it allocate what a header claims or wait on a parse; the full read is the
worker's. Real processes (the session's Redis, worker and uvicorn), as in test_api.py.

The API runs in a thread of this process, so its memory is this process's: the peak resident
size (``VmHWM``) is reset before each upload and read after it.
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from service.errors import STATUS
from tests import hostile_files as hf
from tests.sandbox import Sandbox

MiB = 1 << 20
#: what one inspection may add to the API process's peak memory
INSPECTION_PEAK = 64 * MiB


def reset_peak() -> None:
    Path("/proc/self/clear_refs").write_text("5")


def peak_growth(before: int) -> int:
    return max(0, _status("VmHWM") - before)


def _status(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) * 1024
    return 0


def upload(client, path: str, name: str, data: bytes):
    """POST ``data`` as a file; returns (response, seconds, peak memory growth of the API)."""
    reset_peak()
    before = _status("VmRSS")
    start = time.monotonic()
    response = client.post(path, files={"file": (name, data)})
    return response, time.monotonic() - start, peak_growth(before)


@pytest.mark.parametrize("route", ["/v1/jobs", "/v1/detect"])
def test_the_227_byte_las_of_issue_11_gets_a_400_at_once(client, route):
    response, seconds, growth = upload(client, route, "hostile.las", hf.hostile_las_227())
    assert response.status_code == 400, response.text
    error = response.json()
    assert error["code"] == "unreadable" and "4294967295 variable-length" in error["detail"]
    assert seconds < 5 and growth < INSPECTION_PEAK, (seconds, growth)
    assert client.get("/healthz").status_code == 200


@pytest.mark.parametrize("route", ["/v1/jobs", "/v1/detect"])
def test_an_npz_bomb_is_refused_from_its_member_header(client, tmp_path, route):
    # 480 MB of zeros deflated into half a MB, one row more than MSLNET_MAX_POINTS allows
    path = hf.npz_bomb(tmp_path / "bomb.npz", 20_000_001)
    response, seconds, growth = upload(client, route, "bomb.npz", path.read_bytes())
    assert response.status_code == 422, response.text
    assert response.json()["code"] == "too_many_points"
    assert seconds < 5 and growth < INSPECTION_PEAK, (seconds, growth)


def test_mutated_headers_get_the_inspections_answer(client, tmp_path_factory):
    """Each mutant: the 4xx (and code) that ``inspect_cloud`` gives it, or 202 when its header
    is consistent; within seconds and bounded memory. Accepted jobs are deleted at once."""
    files = {kind: hf.make(kind, tmp_path_factory.mktemp("valid")) for kind in hf.KINDS}
    folder = tmp_path_factory.mktemp("mutants")
    sandbox = Sandbox()
    sandbox.start()

    def check(kind, what, path):
        expected = sandbox.call(path, "inspect")
        assert expected["outcome"] in ("ok", "input_error"), expected
        response, seconds, growth = upload(client, "/v1/jobs", path.name, path.read_bytes())
        assert seconds < 5 and growth < INSPECTION_PEAK, (kind, what, seconds, growth)
        if expected["outcome"] == "ok":
            assert response.status_code == 202, (kind, what, response.text)
            client.delete(f"/v1/jobs/{response.json()['id']}")
        else:
            assert response.status_code == STATUS[expected["code"]], (kind, what)
            assert response.json()["code"] == expected["code"], (kind, what)

    try:
        hf.check_mutants(hf.over_claims(files) | hf.byte_mutants(files), folder, check, examples=30)
    finally:
        sandbox.stop()


def multipart(boundary: str, data: bytes) -> bytes:
    return (
        (
            f'--{boundary}\r\nContent-Disposition: form-data; name="file"; filename="c.ply"\r\n\r\n'
        ).encode()
        + data
        + f"\r\n--{boundary}--\r\n".encode()
    )


@pytest.mark.parametrize("route", ["/v1/jobs", "/v1/detect"])
def test_a_boundary_longer_than_the_parser_takes_is_a_400_not_a_500(client, tmp_path, route):
    boundary = "b" * 300  # python-multipart refuses more than 256 bytes, as it is built
    response = client.post(
        route,
        content=multipart(boundary, hf.make("ply", tmp_path).read_bytes()),
        headers={"content-type": f"multipart/form-data; boundary={boundary}"},
    )
    assert response.status_code == 400, response.text
    assert response.json()["code"] == "bad_multipart"
    assert client.get("/healthz").status_code == 200  # the next request on the connection
