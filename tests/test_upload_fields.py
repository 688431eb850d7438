"""A multipart upload whose file part is not named ``file`` is answered 400 ``missing_file``
naming the field it came in (it was 413 ``too_large`` "form field 'upload' is too long" past
64 KiB), and a second file part under any name is 400 ``bad_multipart``. The form's fields
together are capped as each one is: a stream of fields under new names, each under the cap, is
413 as they pass it (the API held every one in memory for as long as the client sent them:
300 MB of them, chunked, with a 1 MiB upload limit, took it from 82 to 654 MB resident)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from tests.service_fixtures import ply_bytes, wired_app
from worker.settings import Settings
from worker.storage import LocalStorage

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    from fastapi.testclient import TestClient

SMALL = ply_bytes(np.random.default_rng(0).normal(size=(200, 3)))
LARGE = ply_bytes(np.random.default_rng(0).normal(size=(20_000, 3)))  # over 64 KiB


@pytest.fixture()
def client(tmp_path):
    settings = Settings(
        data_dir=tmp_path / "app", broker_url="filesystem://", housekeeping_interval=3600
    )
    client = TestClient(wired_app(settings, LocalStorage(tmp_path / "data")))
    yield client
    client.close()


@pytest.mark.parametrize("body", [SMALL, LARGE], ids=["small", "large"])
def test_a_file_under_another_field_name_is_missing_file(client, body):
    response = client.post("/v1/jobs", files={"upload": ("cloud.ply", body)})
    assert response.status_code == 400, response.text
    problem = response.json()
    assert problem["code"] == "missing_file", problem
    assert "'upload'" in problem["detail"]


@pytest.mark.parametrize("order", ["file_first", "other_first"])
def test_two_file_parts_under_any_names_are_bad_multipart(client, order):
    parts = [("file", ("a.ply", SMALL)), ("extra", ("b.ply", LARGE))]
    if order == "other_first":
        parts.reverse()
    response = client.post("/v1/jobs", files=parts)
    assert response.status_code == 400, response.text
    assert response.json()["code"] == "bad_multipart", response.text


def test_a_file_field_sent_as_text_is_still_the_upload(client):
    response = client.post("/v1/jobs", files={"file": (None, b"1 2 3\n")})
    assert response.status_code == 422, response.text
    assert response.json()["code"] == "too_few_points"


def test_fields_under_new_names_are_capped_together(client):
    boundary = "fieldsBoundary"

    def body():
        for i in range(100):  # 6 MB of fields, each under the cap of one
            yield (
                f'--{boundary}\r\nContent-Disposition: form-data; name="f{i}"\r\n\r\n'.encode()
                + b"v" * 60_000
                + b"\r\n"
            )
        yield f"--{boundary}--\r\n".encode()

    response = client.post(
        "/v1/jobs",
        content=body(),
        headers={"content-type": f"multipart/form-data; boundary={boundary}"},
    )
    assert response.status_code == 413, response.text
    assert response.json()["code"] == "too_large"
    assert "fields together" in response.json()["detail"]


def test_a_client_gone_mid_upload_is_no_server_error(tmp_path, caplog):
    """A client that disconnects mid-body (a dropped link, a killed curl): its partial file is
    deleted and the answer is 400 ``upload_aborted``, logged as such; it was an "unhandled
    error" 500 with a ClientDisconnect traceback at ERROR, counted as the server's failure."""
    import asyncio

    settings = Settings(
        data_dir=tmp_path / "app", broker_url="filesystem://", housekeeping_interval=3600
    )
    storage = LocalStorage(tmp_path / "data")
    app = wired_app(settings, storage)
    messages = iter(
        [
            {"type": "http.request", "body": SMALL[:100], "more_body": True},
            {"type": "http.disconnect"},
        ]
    )
    sent = []

    async def receive():
        return next(messages)

    async def send(message):
        sent.append(message)

    scope = {
        "type": "http",
        "asgi": {"version": "3.0", "spec_version": "2.3"},
        "http_version": "1.1",
        "method": "POST",
        "scheme": "http",
        "path": "/v1/jobs",
        "raw_path": b"/v1/jobs",
        "query_string": b"",
        "root_path": "",
        "headers": [(b"content-type", b"application/x-ply"), (b"host", b"test")],
        "client": ("127.0.0.1", 1),
        "server": ("127.0.0.1", 80),
    }
    with caplog.at_level("INFO"):
        asyncio.run(app(scope, receive, send))
    assert sent[0]["type"] == "http.response.start" and sent[0]["status"] == 400, sent[:1]
    assert b'"upload_aborted"' in b"".join(m.get("body", b"") for m in sent[1:])
    assert not [r for r in caplog.records if r.levelname == "ERROR"], caplog.text
    assert not list(storage.uploads_dir.glob("*")), list(storage.uploads_dir.glob("*"))


def test_a_raw_upload_takes_its_filename_from_the_query(client):
    """``?filename=`` names a raw body (and gives its extension), as /docs says; it was refused
    422 "unknown parameter 'filename'"."""
    points = np.random.default_rng(0).normal(size=(200, 3))
    raw = {"content-type": "application/octet-stream"}
    text = "\n".join(" ".join(f"{v:.6f}" for v in p) for p in points).encode()
    job = client.post("/v1/jobs?filename=scan.xyz", content=text, headers=raw)
    assert job.status_code == 202, job.text
    assert job.json()["input"] == {"filename": "scan.xyz", "format": "xyz", "bytes": len(text)}
    five = b"\n".join(text.splitlines()[:5])
    few = client.post("/v1/detect?filename=scan.xyz", content=five, headers=raw)
    assert few.status_code == 422 and few.json()["code"] == "too_few_points", few.text


@pytest.mark.parametrize(
    "query, fields",
    [
        ("?threshold=0.1&threshold=0.9", {}),
        ("?threshold=0.1", {"threshold": "0.9"}),
        ("", {"threshold": ["0.1", "0.9"]}),
    ],
    ids=["query_twice", "query_and_form", "form_twice"],
)
def test_a_parameter_given_twice_is_refused_not_picked(client, query, fields):
    """Two values of one parameter ran the job with one of them, silently (the form's over the
    query's, the last of two)."""
    response = client.post(f"/v1/jobs{query}", data=fields, files={"file": ("a.ply", SMALL)})
    assert response.status_code == 422, response.text
    assert response.json()["code"] == "invalid_parameter"
    assert "'threshold'" in response.json()["detail"], response.text


@pytest.mark.parametrize("route", ["/v1/jobs", "/v1/detect"])
def test_a_compressed_body_is_refused_for_its_encoding(client, route):
    """A body sent with ``Content-Encoding: gzip`` (a client compressing its uploads) was read as
    the file itself: "'a.ply' is not a PLY file", or 415 "cannot tell the format"."""
    import gzip

    response = client.post(
        f"{route}?filename=a.ply",
        content=gzip.compress(SMALL),
        headers={"content-type": "application/octet-stream", "content-encoding": "gzip"},
    )
    assert response.status_code == 415, response.text
    assert response.json()["code"] == "unsupported_media_type"
    assert "Content-Encoding 'gzip'" in response.json()["detail"], response.text


def test_a_body_of_no_known_format_is_told_how_to_name_it(client):
    """The reader's "... or pass format=" named an argument of ``read_cloud`` that neither the
    API nor ``mslnet detect`` has (``format`` is refused as an unknown parameter)."""
    response = client.post(
        "/v1/jobs", content=b"\x00\x01 not a cloud", headers={"content-type": "text/plain"}
    )
    assert response.status_code == 415, response.text
    detail = response.json()["detail"]
    assert "format=" not in detail and "?filename=" in detail and ".ply" in detail, detail
