"""The API's edges (issue 11, item 6): upload read timeouts against a client that stalls
mid-body, probes that say more only to key holders, no address or path in any body, security
headers on every response, ``/docs`` from our own files.

Real HTTP on loopback: the app under uvicorn, a real redis-server, raw sockets for the clients
that misbehave. No worker: nothing here needs a job to run.
"""

from __future__ import annotations

import base64
import contextlib
import hashlib
import json
import re
import socket
import time

import httpx
import pytest

from service.app import STATIC_DIR
from tests.service_fixtures import (
    PROBLEM_MEMBERS,
    ApiServer,
    RedisServer,
    assert_problem,
    cube_points,
    free_port,
    ply_bytes,
    wait_until,
)
from worker.settings import Settings

KEY, ADMIN = "surface-tenant-key", "surface-admin-key"
IDLE, TOTAL = 1.5, 4.0
SECURITY_HEADERS = {
    "x-content-type-options": "nosniff",
    "referrer-policy": "no-referrer",
    "x-frame-options": "DENY",
}


@pytest.fixture(scope="module")
def redis(tmp_path_factory):
    server = RedisServer(tmp_path_factory.mktemp("redis"))
    server.start()
    yield server
    server.stop()


def serve(settings: Settings):
    api = ApiServer(settings)
    api.start()
    return api


@pytest.fixture(scope="module")
def api(redis, tmp_path_factory):
    """Keys on, short upload timeouts, a broker that answers, no worker."""
    settings = Settings(
        data_dir=tmp_path_factory.mktemp("surface") / "data",
        broker_url=redis.url,
        api_keys=[KEY],
        admin_keys=[ADMIN],
        upload_idle_timeout=IDLE,
        upload_timeout=TOTAL,
        housekeeping_interval=3600,
        publish_timeout=1.0,
    )
    server = ApiServer(settings)

    def boom():  # a route that fails, to see a 500 answered with the headers too
        raise RuntimeError("boom")

    server.app.add_api_route("/boom", boom, include_in_schema=False)
    server.start()
    yield server
    server.stop()


@pytest.fixture(scope="module")
def broker_down(tmp_path_factory):
    """An open API (no keys: every caller sees the checks) whose broker port has no listener."""
    port = free_port()
    settings = Settings(
        data_dir=tmp_path_factory.mktemp("down") / "data",
        broker_url=f"redis://127.0.0.1:{port}/0",
        housekeeping_interval=3600,
        publish_timeout=1.0,
    )
    server = serve(settings)
    yield server, port
    server.stop()


def uploads(server: ApiServer) -> list:
    return list((server.app.state.settings.data_dir / "uploads").iterdir())


# -- upload timeouts -----------------------------------------------------------------------------
def open_upload(port: int, path: str, content_type: str, declared: int, first: bytes):
    """A raw socket that has sent a POST's headers (``Content-Length: declared``) and ``first``."""
    sock = socket.create_connection(("127.0.0.1", port), timeout=10)
    head = (
        f"POST {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nAuthorization: Bearer {KEY}\r\n"
        f"Content-Type: {content_type}\r\nContent-Length: {declared}\r\n\r\n"
    )
    sock.sendall(head.encode() + first)
    return sock


def read_answer(sock: socket.socket, until_close: bool = True) -> tuple[int, dict, dict, float]:
    """(status, headers, JSON body, monotonic time of the first byte). With ``until_close``, reads
    until the server closes the connection (it must after a 408: the unread body leaves it
    unusable); else up to the end of the body."""
    data = sock.recv(65536)
    answered = time.monotonic()
    while b"\r\n\r\n" not in data or until_close:
        if not (chunk := sock.recv(65536)):
            break
        data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    headers = {k.lower(): v for k, v in (line.split(": ", 1) for line in lines[1:])}
    while len(body) < int(headers["content-length"]):
        body += sock.recv(65536)
    return int(lines[0].split()[1]), headers, json.loads(body), answered


def multipart_start(data: bytes) -> tuple[str, bytes]:
    return "multipart/form-data; boundary=b0undary", (
        b'--b0undary\r\nContent-Disposition: form-data; name="file"; filename="c.ply"\r\n'
        b"Content-Type: application/octet-stream\r\n\r\n" + data
    )


@pytest.mark.parametrize("route", ["/v1/jobs", "/v1/detect"])
@pytest.mark.parametrize("body", ["multipart", "raw"])
def test_a_client_that_stalls_mid_body_gets_408_and_its_partial_file_is_deleted(api, route, body):
    cloud = ply_bytes(cube_points(5000))
    content_type, first = (
        multipart_start(cloud[:3000]) if body == "multipart" else ("model/ply", cloud[:3000])
    )
    sock = open_upload(api.port, route, content_type, len(cloud) + 500, first)
    sent = time.monotonic()
    wait_until(lambda: uploads(api), 1.0, what="the partial upload on disk")
    status, headers, answer, answered = read_answer(sock)  # the client sends nothing more
    assert status == 408, answer
    assert answer["code"] == "upload_timeout"
    assert f"no data arrived for {IDLE:g} s" in answer["detail"]
    assert IDLE - 0.2 < answered - sent < IDLE + 2.0
    assert headers["connection"] == "close"
    assert uploads(api) == []


def test_a_trickling_upload_is_cut_off_at_the_overall_deadline(api):
    """One byte every half second never trips the idle timeout; the upload's deadline ends it."""
    cloud = ply_bytes(cube_points(5000))
    sock = open_upload(api.port, "/v1/jobs", "model/ply", len(cloud), cloud[:100])
    sent = time.monotonic()
    sock.settimeout(0.5)
    answer = b""
    for byte in cloud[100:]:
        try:
            sock.sendall(bytes([byte]))
            answer = sock.recv(65536)
        except TimeoutError:
            continue
        except OSError:  # the server closed after answering
            break
        break
    answered = time.monotonic()
    assert answer.startswith(b"HTTP/1.1 408"), answer
    sock.settimeout(5)
    with contextlib.suppress(OSError):  # the rest of the answer, up to the server's close
        while chunk := sock.recv(65536):
            answer += chunk
    error = json.loads(answer.partition(b"\r\n\r\n")[2])
    assert error["code"] == "upload_timeout" and f"within {TOTAL:g} s" in error["detail"]
    assert TOTAL - 0.2 < answered - sent < TOTAL + 2.0
    sock.close()
    assert uploads(api) == []


def test_pauses_shorter_than_the_idle_timeout_are_fine(api):
    cloud = ply_bytes(cube_points(2000))
    sock = open_upload(api.port, "/v1/jobs", "model/ply", len(cloud), cloud[:2000])
    for start in range(2000, len(cloud), 8000):
        time.sleep(IDLE / 3)
        sock.sendall(cloud[start : start + 8000])
    status, _, job, _ = read_answer(sock, until_close=False)
    sock.close()
    assert status == 202, job
    headers = {"X-API-Key": KEY}
    assert httpx.delete(f"{api.url}/v1/jobs/{job['id']}", headers=headers).status_code == 204


def test_uploads_still_arriving_hold_no_queue_slot(redis, tmp_path):
    """An upload held its admission slot while its body arrived: as many hung uploads as
    ``MSLNET_MAX_QUEUED`` (1000 sockets opened in 2.3 s did it) answered every other client 429
    ``queue_full`` with no job queued, for up to ``MSLNET_UPLOAD_TIMEOUT``. Now a slot is taken
    once the body is in; the cap still holds, at the door and after the body."""
    settings = Settings(
        data_dir=tmp_path / "data",
        broker_url=redis.url,
        queue="slots",
        api_keys=[KEY],
        max_queued=2,
        housekeeping_interval=3600,
    )
    api = serve(settings)
    cloud = ply_bytes(cube_points(2000))
    content_type, body = multipart_start(cloud)
    body += b"\r\n--b0undary--\r\n"
    hung = [open_upload(api.port, "/v1/jobs", content_type, len(body), body[:1000]) for _ in "ab"]
    try:
        wait_until(lambda: len(uploads(api)) == 2, 5.0, what="both hung uploads on disk")
        with httpx.Client(base_url=api.url, headers={"X-API-Key": KEY}, timeout=10) as client:
            for _ in range(2):
                answer = client.post("/v1/jobs", files={"file": ("c.ply", cloud)})
                assert answer.status_code == 202, answer.text
            full = client.post("/v1/jobs", files={"file": ("c.ply", cloud)})
            assert_problem(full, 429, "queue_full")
        hung[0].sendall(body[1000:])  # in past the door, refused once its body is in
        status, _, answer, _ = read_answer(hung[0], until_close=False)
        assert status == 429 and answer["code"] == "queue_full", answer
        wait_until(lambda: len(uploads(api)) == 1, 5.0, what="its partial file deleted")
    finally:
        for sock in hung:
            sock.close()
        api.stop()


# -- probes for key holders only, nothing of the host in bodies ----------------------------------
def test_readyz_shows_its_checks_to_key_holders_only(api):
    for headers in ({}, {"X-API-Key": "not-a-key"}):
        anonymous = httpx.get(f"{api.url}/readyz", headers=headers)
        problem = assert_problem(anonymous, 503, "not_ready")  # no worker in this module
        assert set(problem) == PROBLEM_MEMBERS  # no checks
        assert "API key" in problem["detail"]
    for key in (KEY, ADMIN):
        keyed = httpx.get(f"{api.url}/readyz", headers={"Authorization": f"Bearer {key}"})
        checks = assert_problem(keyed, 503, "not_ready")["checks"]
        assert checks["broker"] == {"ok": True, "detail": "ok"}
        assert checks["storage"] == {"ok": True, "detail": "writable"}
        assert checks["workers"]["ok"] is False
        assert keyed.json()["detail"] == "workers: 0 ready"
        assert str(api.app.state.settings.data_dir) not in keyed.text


def test_metrics_need_an_admin_key_when_keys_are_set(api):
    assert httpx.get(f"{api.url}/metrics").status_code == 401
    tenant = httpx.get(f"{api.url}/metrics", headers={"X-API-Key": KEY})
    assert tenant.status_code == 403 and tenant.json()["code"] == "forbidden"
    admin = httpx.get(f"{api.url}/metrics", headers={"X-API-Key": ADMIN})
    assert admin.status_code == 200 and "mslnet_http_requests_total" in admin.text


def test_no_broker_address_or_data_dir_in_bodies_while_the_broker_is_down(broker_down):
    server, port = broker_down
    secrets = (f":{port}", "127.0.0.1", str(server.app.state.settings.data_dir))
    ready = httpx.get(f"{server.url}/readyz")
    assert ready.status_code == 503
    assert ready.json()["checks"]["broker"] == {
        "ok": False,
        "detail": "the broker does not answer (ConnectionError)",
    }
    refused = httpx.post(
        f"{server.url}/v1/jobs", files={"file": ("c.ply", ply_bytes(cube_points(500)))}
    )
    assert refused.status_code == 503 and refused.json()["code"] == "queue_unavailable"
    for body in (ready.text, refused.text):
        assert not any(secret in body for secret in secrets), body


# -- security headers and /docs ------------------------------------------------------------------
def directives(policy: str) -> dict[str, list[str]]:
    return {d.split()[0]: d.split()[1:] for d in policy.split(";") if d.strip()}


def inline_hash(html: str) -> str:
    """The CSP hash a browser computes for a page's one inline script."""
    (body,) = re.findall(r"<script(?![^>]*src=)[^>]*>(.*?)</script>", html, re.S)
    return "'sha256-" + base64.b64encode(hashlib.sha256(body.encode()).digest()).decode() + "'"


def test_every_response_carries_the_security_headers(api):
    with httpx.Client(base_url=api.url) as client:
        answers = [
            client.get("/"),
            client.get("/static/app.js"),
            client.get("/healthz"),
            client.get("/v1/info"),
            client.get("/v1/jobs"),  # 401
            client.get("/no/such/page"),  # 404
            client.post("/v1/jobs", headers={"X-API-Key": KEY, "Content-Type": "image/png"}),
            client.get("/openapi.json"),
            client.get("/boom"),
        ]
    assert [a.status_code for a in answers] == [200, 200, 200, 200, 401, 404, 415, 200, 500]
    for answer in answers[4:7] + answers[8:]:  # every error, a 500 too, is a problem document
        assert_problem(answer, answer.status_code)
    index_hash = inline_hash((STATIC_DIR / "index.html").read_text())
    for answer in answers:
        for name, value in SECURITY_HEADERS.items():
            assert answer.headers[name] == value, (answer.url, name)
        policy = directives(answer.headers["content-security-policy"])
        assert policy["default-src"] == ["'self'"] and policy["frame-ancestors"] == ["'none'"]
        assert policy["script-src"] == ["'self'", index_hash]  # the dashboard's import map
        assert policy["object-src"] == ["'none'"] and policy["base-uri"] == ["'none'"]
        assert "'unsafe-inline'" not in answer.headers["content-security-policy"]


def test_docs_load_only_our_own_files(api):
    docs = httpx.get(f"{api.url}/docs")
    assert docs.status_code == 200
    for name, value in SECURITY_HEADERS.items():
        assert docs.headers[name] == value
    policy = directives(docs.headers["content-security-policy"])
    assert policy["script-src"] == ["'self'", inline_hash(docs.text)]
    assert policy["frame-ancestors"] == ["'none'"]
    urls = re.findall(r'(?:src|href)="([^"]+)"', docs.text)
    assert len(urls) == 3 and all(url.startswith("/static/") for url in urls), urls
    assert "//" not in docs.text.replace("<!--", "")  # no absolute URL anywhere in the page
    assert 'validatorUrl": null' in docs.text  # no badge from the public validator
    kinds = {".js": "javascript", ".css": "text/css", ".png": "image/png"}
    for url in urls:
        asset = httpx.get(f"{api.url}{url}")
        assert asset.status_code == 200, url
        assert next(v for k, v in kinds.items() if url.endswith(k)) in asset.headers["content-type"]
    assert httpx.get(f"{api.url}/redoc").status_code == 404
