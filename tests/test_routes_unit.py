"""Fast unit tests of the routes and ``JobService``: FastAPI's TestClient on ``create_app``'s app,
its dependencies (``service.deps``) overridden with real objects: the job storage of each kind
(``LocalStorage`` on tmp_path; ``SharedStorage`` on a real redis-server with local blobs) and a
filesystem queue. No server process and no worker: the real-stack tests (test_api*.py) run those.
"""

from __future__ import annotations

import base64
import hashlib
import json
import shutil
import uuid
import warnings
from http import HTTPStatus

import numpy as np
import pytest

from service.deps import get_jobs
from service.jobs import JobService, encode_cursor
from tests.service_fixtures import (
    PROBLEM_MEMBERS,
    RedisServer,
    assert_problem,
    ply_bytes,
    wired_app,
)
from worker.blobs import LocalBlobs
from worker.client import QueueClient
from worker.index import IndexRow, JobIndex, PageKey
from worker.jobs import TileProgress, TileRun
from worker.settings import Settings
from worker.states import JobState
from worker.storage import LocalStorage

with warnings.catch_warnings():  # Starlette's note that its TestClient will move to httpx2
    warnings.simplefilter("ignore")
    from fastapi.testclient import TestClient

KEY, OTHER, ADMIN = "unit-tenant-key", "unit-other-key", "unit-admin-key"
UPLOAD_LIMIT = 64 * 1024
CLOUD = ply_bytes(np.random.default_rng(0).normal(size=(200, 3)))


def auth(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


@pytest.fixture(scope="module")
def redis_server(tmp_path_factory):
    if shutil.which("redis-server") is None:
        pytest.skip("no redis-server on PATH (apt-get install redis-server)")
    server = RedisServer(tmp_path_factory.mktemp("redis"))
    server.start()
    yield server
    server.stop()


def open_storage(kind: str, tmp_path, request):
    if kind == "local":
        return LocalStorage(tmp_path / "data")
    from worker.shared_storage import SharedStorage

    redis = request.getfixturevalue("redis_server")
    return SharedStorage(
        redis.url, LocalBlobs(tmp_path / "blobs"), tmp_path / "scratch", uuid.uuid4().hex
    )


@pytest.fixture(params=["local", "shared"])
def storage(request, tmp_path):
    return open_storage(request.param, tmp_path, request)


@pytest.fixture()
def settings(tmp_path):
    return Settings(
        data_dir=tmp_path / "app",
        broker_url="filesystem://",
        api_keys=[KEY, OTHER],
        admin_keys=[ADMIN],
        max_upload_bytes=UPLOAD_LIMIT,
        housekeeping_interval=3600,
    )


@pytest.fixture()
def app(settings, storage):
    """The app, its settings, storage and jobs given by ``dependency_overrides``."""
    return wired_app(settings, storage)


@pytest.fixture()
def client(app):
    client = TestClient(app, headers=auth(KEY))  # not entered: no lifespan, no housekeeping
    yield client
    client.close()


def submit(client, name: str = "cloud.ply", key: str = KEY) -> dict:
    response = client.post("/v1/jobs", files={"file": (name, CLOUD)}, headers=auth(key))
    assert response.status_code == 202, response.text
    assert response.headers["location"] == f"/v1/jobs/{response.json()['id']}"
    return response.json()


def test_a_misspelt_parameter_is_refused_not_ignored(client):
    """``thresold=0.9`` ran the job with the default threshold, silently: now 422, naming it,
    whether it came as a form field or a query parameter (``format`` is /v1/detect's own)."""
    for kwargs in ({"data": {"thresold": "0.9"}}, {"params": {"thresold": "0.9"}}):
        response = client.post(
            "/v1/jobs", files={"file": ("c.ply", CLOUD)}, headers=auth(KEY), **kwargs
        )
        assert response.status_code == 422, response.text
        assert response.json()["code"] == "invalid_parameter"
        assert "unknown parameter 'thresold'" in response.json()["detail"]
    response = client.post("/v1/jobs", params={"format": "json"}, files={"file": ("c.ply", CLOUD)})
    assert response.status_code == 422 and "'format'" in response.json()["detail"]


# -- problem documents ---------------------------------------------------------------------------
def test_every_error_is_a_problem_document(client, settings):
    job = submit(client)
    big = b"ply\n" + b"0" * (UPLOAD_LIMIT + 1)
    cases = [
        (client.get(f"/v1/jobs/{'0' * 32}"), 404, "not_found"),
        (client.get("/no/such/page"), 404, "not_found"),
        (client.get(f"/v1/jobs/{job['id']}", headers=auth(OTHER)), 404, "not_found"),
        (client.get("/v1/jobs", params={"limit": 0}), 422, "invalid_parameter"),
        (client.get("/v1/jobs", params={"state": "bogus"}), 422, "invalid_parameter"),
        (client.post("/v1/jobs", params={"threshold": 2}), 422, "invalid_parameter"),
        (client.get(f"/v1/jobs/{job['id']}/result"), 409, "not_finished"),
        (client.put("/v1/jobs"), 405, "method_not_allowed"),
        (
            client.post("/v1/jobs", content=b"x", headers={"Content-Type": "image/png"}),
            415,
            "unsupported_media_type",
        ),
        (
            client.post("/v1/jobs", content=big, headers={"Content-Type": "model/ply"}),
            413,
            "too_large",
        ),
        (client.post("/v1/jobs", files={"file": ("e.ply", b"")}), 400, "empty_body"),
        (client.post("/v1/jobs", files={"file": ("cut.ply", CLOUD[:-500])}), 400, "truncated"),
        (client.get("/metrics"), 403, "forbidden"),
    ]
    for response, status, code in cases:
        problem = assert_problem(response, status, code)
        assert set(problem) == PROBLEM_MEMBERS, problem
        assert problem["title"] == HTTPStatus(status).phrase
    assert "'cut.ply' is truncated" in cases[-2][0].json()["detail"]
    # headers that go with a problem stay: WWW-Authenticate on a 401
    anonymous = client.get("/v1/jobs", headers={"Authorization": ""})
    assert assert_problem(anonymous, 401, "unauthorized")["detail"].startswith("a valid API key")
    assert anonymous.headers["www-authenticate"] == "Bearer"


def test_a_full_queue_is_a_429_problem_with_retry_after(app, client, settings, storage):
    full = settings.model_copy(update={"max_queued": 0})
    jobs = JobService(full, storage, QueueClient(full))
    app.dependency_overrides[get_jobs] = lambda: jobs
    refused = client.post("/v1/jobs", files={"file": ("c.ply", CLOUD)})
    assert "0 jobs are waiting" in assert_problem(refused, 429, "queue_full")["detail"]
    assert refused.headers["retry-after"] == "10"


def test_readyz_not_ready_is_a_problem_with_its_checks_for_key_holders(client):
    anonymous = client.get("/readyz", headers={"Authorization": ""})
    assert set(assert_problem(anonymous, 503, "not_ready")) == PROBLEM_MEMBERS
    keyed = assert_problem(client.get("/readyz"), 503, "not_ready")
    assert keyed["checks"]["workers"] == {"ok": False, "detail": "0 ready"}
    assert keyed["detail"] == "workers: 0 ready"


def test_the_openapi_documents_errors_as_problem_documents(client):
    schema = client.get("/openapi.json").json()
    problem = schema["components"]["schemas"]["Problem"]
    assert set(problem["required"]) == {"type", "title", "status", "detail", "code"}
    assert problem["properties"]["status"]["type"] == "integer"
    ref = {"$ref": "#/components/schemas/Problem"}
    documented = 0
    for path, operations in schema["paths"].items():
        for operation in operations.values():
            for status, response in operation["responses"].items():
                if status[0] in "45":
                    assert response["content"] == {"application/problem+json": {"schema": ref}}, (
                        path,
                        status,
                    )
                    documented += 1
    assert documented > 50
    job = schema["paths"]["/v1/jobs/{job_id}"]["get"]
    assert "ETag" in job["responses"]["200"]["headers"] and "304" in job["responses"]
    listing = schema["paths"]["/v1/jobs"]["get"]
    assert "cursor" in {p["name"] for p in listing["parameters"]}
    assert "offset" not in {p["name"] for p in listing["parameters"]}


# -- ETag and If-None-Match ----------------------------------------------------------------------
def test_a_job_record_answers_its_etag_and_304_while_unchanged(client):
    job = submit(client)
    url = f"/v1/jobs/{job['id']}"
    first = client.get(url)
    etag = first.headers["etag"]
    assert first.status_code == 200 and first.json() == job
    assert etag == f'"{hashlib.sha256(first.content).hexdigest()[:32]}"'  # strong: the bytes'
    assert first.headers["cache-control"] == "private, no-cache"
    assert client.get(url).headers["etag"] == etag  # the same record, the same tag
    for sent in (etag, f"W/{etag}", f'"other", {etag}', "*"):
        unchanged = client.get(url, headers={"If-None-Match": sent})
        assert unchanged.status_code == 304, sent
        assert unchanged.content == b"" and unchanged.headers["etag"] == etag
    assert client.get(url, headers={"If-None-Match": '"other"'}).status_code == 200
    # another tenant learns nothing from a tag: 404 as without one
    hidden = client.get(url, headers={**auth(OTHER), "If-None-Match": "*"})
    assert_problem(hidden, 404, "not_found")
    # a change of the record changes its tag
    assert client.post(f"{url}/cancel").json()["state"] == "cancelled"
    changed = client.get(url, headers={"If-None-Match": etag})
    assert changed.status_code == 200 and changed.json()["state"] == "cancelled"
    assert changed.headers["etag"] != etag


def test_a_job_record_sends_counts_as_ints(client):
    job = client.get(f"/v1/jobs/{submit(client)['id']}").json()
    assert type(job["n_points"]) is int and job["n_points"] == 200
    assert type(job["input"]["bytes"]) is int and job["input"]["bytes"] == len(CLOUD)
    assert type(job["attempts"]) is int
    limits = client.get("/v1/info").json()["limits"]
    for name in ("max_upload_bytes", "max_points", "detect_max_points", "max_queued"):
        assert type(limits[name]) is int, name
    page = client.get("/v1/jobs").json()
    assert type(page["total"]) is int and type(page["limit"]) is int


# -- cursor pagination ---------------------------------------------------------------------------
def pages(client, first_url: str, **headers) -> list[dict]:
    """Every page from ``first_url`` on, following the Link headers; checks each page's links."""
    answers, url = [], first_url
    while url is not None:
        response = client.get(url, headers=headers)
        assert response.status_code == 200, response.text
        page = response.json()
        answers.append(page)
        link = response.headers.get("link")
        if page["next_cursor"] is None:
            assert link is None and page["next"] is None
        else:
            assert link == f'<{page["next"]}>; rel="next"'
            assert f"cursor={page['next_cursor']}" in page["next"]
        url = page["next"]
    return answers


def test_the_job_list_pages_by_cursor_with_link_headers(client):
    mine = [submit(client, f"c{i}.ply")["id"] for i in range(7)]
    theirs = [submit(client, f"o{i}.ply", key=OTHER)["id"] for i in range(2)]
    listed = pages(client, "/v1/jobs?limit=3")
    assert [len(p["jobs"]) for p in listed] == [3, 3, 1]
    assert {p["total"] for p in listed} == {7} and {p["limit"] for p in listed} == {3}
    ids = [job["id"] for p in listed for job in p["jobs"]]
    assert ids == mine[::-1]  # newest first: no duplicate, no gap, another tenant's none
    created = [job["created_at"] for p in listed for job in p["jobs"]]
    assert created == sorted(created, reverse=True)
    everyone = pages(client, "/v1/jobs?limit=4", **auth(ADMIN))
    assert [job["id"] for p in everyone for job in p["jobs"]] == (mine + theirs)[::-1]
    # jobs created between two pages shift nothing: the cursor is a place in the order
    second = client.get(listed[0]["next"])
    submit(client, "late.ply")
    assert client.get(listed[0]["next"]).json()["jobs"] == second.json()["jobs"]
    # one page holds everything: no cursor, no Link
    (whole,) = pages(client, "/v1/jobs?limit=500")
    assert len(whole["jobs"]) == 8 and whole["total"] == 8


def test_filters_stay_on_every_page(client):
    ids = [submit(client, f"c{i}.ply")["id"] for i in range(5)]
    for job_id in ids[1:4]:
        client.post(f"/v1/jobs/{job_id}/cancel")
    listed = pages(client, "/v1/jobs?state=cancelled&limit=2")
    assert [len(p["jobs"]) for p in listed] == [2, 1]
    assert "state=cancelled" in listed[0]["next"]
    assert [job["id"] for p in listed for job in p["jobs"]] == ids[3:0:-1]
    assert {job["state"] for p in listed for job in p["jobs"]} == {"cancelled"}
    assert {p["total"] for p in listed} == {3}


@pytest.mark.parametrize(
    "cursor",
    [
        "zz",
        "!!!!",
        base64.urlsafe_b64encode(b"not json").decode(),
        base64.urlsafe_b64encode(b'[1.5, "not-an-id"]').decode(),
        base64.urlsafe_b64encode(b'["1.5", "' + b"a" * 32 + b'"]').decode(),
        base64.urlsafe_b64encode(b'[NaN, "' + b"a" * 32 + b'"]').decode(),
        base64.urlsafe_b64encode(b'{"created_at": 1}').decode(),
        "a" * 201,
    ],
)
def test_a_bad_cursor_is_a_422_problem(client, cursor):
    refused = client.get("/v1/jobs", params={"cursor": cursor})
    problem = assert_problem(refused, 422, "invalid_parameter")
    assert problem["detail"].startswith("cursor")


# -- the indexes' keyset pages -------------------------------------------------------------------
@pytest.fixture(params=["local", "shared"])
def index(request, tmp_path):
    if request.param == "local":
        return JobIndex(tmp_path / "index.db")
    return open_storage("shared", tmp_path, request).index


def test_both_indexes_page_in_one_order_through_ties_and_deletions(index):
    rng = np.random.default_rng(3)
    rows = [
        IndexRow(
            uuid.UUID(int=int(rng.integers(2**62)) << 64).hex,
            "alice" if i % 3 else None,
            "queued" if i % 2 else "failed",
            1.7e9 + (i // 4) * 0.001 + 1e-7,  # four jobs share each creation time
            None,
            None,
        )
        for i in range(30)
    ]
    for row in rows:
        index.put(row)
    for every, owner, state in [
        (True, None, None),
        (False, "alice", None),
        (False, None, "failed"),
    ]:
        expected = sorted(
            (r for r in rows if (every or r.owner == owner) and state in (None, r.state)),
            key=lambda r: (r.created_at, r.id),
            reverse=True,
        )
        for limit in (1, 3, 4, 7, 100):
            seen, after = [], None
            while True:
                page = index.page(
                    owner=owner, every_owner=every, state=state, limit=limit, after=after
                )
                assert page.total == len(expected) and len(page.ids) <= limit
                seen += page.ids
                if page.next is None:
                    break
                assert page.next.id == page.ids[-1]
                after = page.next
            assert seen == [r.id for r in expected], (every, owner, state, limit)
    # the cursor's own job deleted between two pages: the next page still starts after it
    everything = sorted(rows, key=lambda r: (r.created_at, r.id), reverse=True)
    first = index.page(owner=None, every_owner=True, state=None, limit=5)
    index.remove(first.ids[-1])
    second = index.page(owner=None, every_owner=True, state=None, limit=5, after=first.next)
    assert second.ids == [r.id for r in everything[5:10]]


def test_a_cursor_holds_its_key_exactly():
    key = PageKey(1712345678.123456789, "f" * 32)
    cursor = encode_cursor(key)
    assert "=" not in cursor and cursor.isascii()
    assert json.loads(base64.urlsafe_b64decode(cursor + "=" * (-len(cursor) % 4))) == list(key)


def test_a_cancel_that_ends_a_tiled_job_drops_its_work_files(client, storage):
    """No tile task may come to tidy them: the broker may have lost the tiles' messages."""
    job_id = submit(client)["id"]

    def tiles_running(record):
        record.state, record.stage, record.worker = JobState.RUNNING, "tiles", None
        record.tiles = TileProgress(total=2, runs=[TileRun(), TileRun()])
        return record

    storage.update(job_id, tiles_running)
    work = storage.key(job_id, "work/tile-0.npz")
    storage.local(work).parent.mkdir(parents=True, exist_ok=True)
    storage.local(work).write_bytes(b"a tile's answers")
    storage.share(work)
    assert client.post(f"/v1/jobs/{job_id}/cancel").json()["state"] == "cancelled"
    assert not storage.has(work) and not storage.local(work).exists()


def _succeed(storage, job_id: str) -> str:
    """Make job ``job_id`` succeeded with ``CLOUD`` as its PLY result; the result's key."""

    def succeeded(record):
        record.state, record.results = JobState.SUCCEEDED, ["ply"]
        return record

    storage.update(job_id, succeeded)
    key = storage.result_key(job_id, "ply")
    storage.local(key).parent.mkdir(parents=True, exist_ok=True)
    storage.local(key).write_bytes(CLOUD)
    storage.share(key)
    return key


@pytest.mark.parametrize("late", [False, True])
def test_a_result_deleted_after_its_check_is_410_not_a_500(app, client, storage, late):
    """A DELETE (or the expiry sweep) landing between the route's check and the response's
    first read: the answer is the gone job's 410, where it was a 500 (``RuntimeError: File at
    path ... does not exist``; 59 of 300 GETs racing a DELETE over a socket). ``late``: once
    the response is made (a store's blob stat'ed), before it reads a byte."""
    import asyncio

    from service.auth import Caller
    from service.downloads import download
    from service.errors import ApiError

    job_id = submit(client)["id"]
    _succeed(storage, job_id)
    jobs = app.dependency_overrides[get_jobs]()
    file = jobs.result(job_id, None, None, Caller(None, True))  # the route's checks pass
    if not late:
        storage.delete(job_id)  # then the DELETE lands

    async def respond():
        response = download(storage, file)
        if late:
            storage.delete(job_id)
        scope = {"type": "http", "method": "GET", "headers": [], "path": "/"}

        async def receive():
            return {"type": "http.disconnect"}

        async def send(message):
            raise AssertionError(f"nothing may be sent of a vanished file: {message}")

        await response(scope, receive, send)

    with pytest.raises(ApiError) as gone:
        asyncio.run(respond())
    assert gone.value.status == 410 and gone.value.code == "expired"


def test_head_answers_what_get_would_without_the_body(client, storage):
    """RFC 9110: HEAD of any GET path (a result's size before a download, a probe's /healthz)
    answers GET's status and headers, no body; it was 405 everywhere."""
    job_id = submit(client)["id"]
    for path in ("/healthz", f"/v1/jobs/{job_id}", f"/v1/jobs/{job_id}/result", "/v1/jobs/none"):
        got, head = client.get(path), client.head(path)
        assert head.status_code == got.status_code, (path, head.status_code, head.text)
        assert head.content == b"", path
        assert head.headers.get("content-type") == got.headers.get("content-type"), path

    _succeed(storage, job_id)
    head = client.head(f"/v1/jobs/{job_id}/result")
    assert head.status_code == 200 and head.content == b""
    if "content-length" in head.headers:  # a local file's size; a store's stream is chunked
        assert int(head.headers["content-length"]) == len(CLOUD)
    assert client.head("/v1/detect").status_code == 405  # a POST-only path stays so


@pytest.mark.parametrize(
    "query",
    ["status=failed", "state=failed&state=queued", "limt=1"],
    ids=["misspelt", "repeated", "misspelt_limit"],
)
def test_a_listing_query_it_does_not_take_is_refused_not_ignored(client, query):
    """``?status=failed`` listed every job (the filter is ``state``): a script deleting what it
    lists deleted them all. A repeated filter ran the last one silently."""
    submit(client)
    problem = assert_problem(client.get(f"/v1/jobs?{query}"), 422, "invalid_parameter")
    assert query.split("=")[0] in problem["detail"], problem["detail"]


def test_other_routes_refuse_a_query_they_do_not_take(client):
    job_id = submit(client)["id"]
    assert_problem(client.get(f"/v1/jobs/{job_id}/result?fromat=las"), 422, "invalid_parameter")
    assert_problem(client.delete(f"/v1/jobs/{job_id}?forse=1"), 422, "invalid_parameter")
    assert client.get(f"/v1/jobs/{job_id}").status_code == 200
    assert client.get("/v1/jobs?state=queued&limit=5").json()["total"] == 1


def test_a_range_it_cannot_serve_is_a_problem_document(client, storage):
    """Starlette answers a bad Range with text/plain (416 with no body at all), where every
    error of the API is a problem document; a store's stream was sent whole, Range or not."""
    job_id = submit(client)["id"]
    _succeed(storage, job_id)
    result = f"/v1/jobs/{job_id}/result"
    beyond = client.get(result, headers={"Range": f"bytes={len(CLOUD) + 10}-"})
    assert_problem(beyond, 416, "range_not_satisfiable")
    assert beyond.headers["content-range"] == f"bytes */{len(CLOUD)}"
    assert_problem(client.get(result, headers={"Range": "bytes=abc"}), 400, "bad_request")
    assert client.get(result, headers={"Range": "bytes=0-9"}).content == CLOUD[:10]


@pytest.mark.parametrize("path", ["/", "/static/app.js", "/static/swagger-ui/swagger-ui.css"])
def test_a_range_the_dashboard_cannot_serve_is_a_problem_document(settings, path):
    """The dashboard's and the docs' files answered a bad Range with Starlette's text/plain
    (416 with no body), where a job's file answers a problem document."""
    from service.app import create_app

    with TestClient(create_app(settings)) as client:
        size = len(client.get(path).content)
        beyond = client.get(path, headers={"Range": f"bytes={size + 10}-"})
        assert_problem(beyond, 416, "range_not_satisfiable")
        assert beyond.headers["content-range"] == f"bytes */{size}"
        assert_problem(client.get(path, headers={"Range": "bytes=abc"}), 400, "bad_request")
        assert client.get(path, headers={"Range": "bytes=0-9"}).status_code == 206


def test_a_caller_without_a_key_hears_401_before_any_query_check(client):
    response = client.get("/v1/jobs?status=failed", headers={"Authorization": ""})
    assert_problem(response, 401, "unauthorized")
