"""The job API end to end over real HTTP, with a real Redis and a real worker process."""

from __future__ import annotations

import json

import numpy as np

from tests.conftest import TEST_ADMIN_KEY, VIEW_POINTS
from tests.service_fixtures import (
    assert_problem,
    cube_points,
    generated_part,
    ply_bytes,
    read_ply_table,
    wait_for_job,
)


def submit(client, data: bytes, filename="cube.ply", **params):
    return client.post(
        "/v1/jobs",
        files={"file": (filename, data, "application/octet-stream")},
        data={k: str(v) for k, v in params.items()},
    )


def test_submit_poll_download(client):
    points = cube_points(3000, seed=1)
    response = submit(client, ply_bytes(points), name="cube")
    assert response.status_code == 202, response.text
    job = response.json()
    assert response.headers["location"] == f"/v1/jobs/{job['id']}"
    assert job["state"] in ("queued", "running") and job["name"] == "cube"
    job = wait_for_job(client, job["id"])
    assert job["state"] == "succeeded", job
    assert job["n_points"] == 3000 and 0 <= job["n_sharp"] <= 3000
    assert {"read", "graph", "inference", "write"} <= set(job["timings"])
    assert job["progress"] == 1.0 and job["finished_at"] and job["expires_at"]

    ply = client.get(job["links"]["result_ply"])
    assert ply.status_code == 200
    props, table = read_ply_table(ply.content)
    assert len(table) == 3000
    assert {"x", "y", "z", "nx", "ny", "nz", "sharp", "sharpness"} <= {p for p, _ in props}
    np.testing.assert_allclose(table["x"], points[:, 0].astype(np.float32))
    assert int(table["sharp"].sum()) == job["n_sharp"]

    summary = client.get(
        f"/v1/jobs/{job['id']}/result", headers={"Accept": "application/json"}
    ).json()
    assert summary["n_points"] == 3000 and len(summary["sharp_indices"]) == job["n_sharp"]
    assert summary["min_feature_points"] >= 2  # the model card's speck size
    assert np.array_equal(np.flatnonzero(table["sharp"]), summary["sharp_indices"])
    json.dumps(summary)


def test_a_job_larger_than_the_view_is_viewed_as_its_sharp_points_and_a_sample(client):
    points = generated_part(3 * VIEW_POINTS // 2, seed=5)
    job = wait_for_job(client, submit(client, ply_bytes(points), name="part").json()["id"])
    assert job["state"] == "succeeded" and 0 < job["n_sharp"] < VIEW_POINTS // 2, job
    _, result = read_ply_table(client.get(job["links"]["result_ply"]).content)
    response = client.get(job["links"]["view"])
    assert response.status_code == 200
    assert "part.view.ply" in response.headers["content-disposition"]
    _, view = read_ply_table(response.content)
    rows = view["index"].astype(np.int64)
    assert len(view) == VIEW_POINTS and np.all(np.diff(rows) > 0)
    assert set(np.flatnonzero(result["sharp"])) <= set(rows)  # every sharp point is drawn
    for name in ("x", "y", "z", "sharp", "sharpness", "outlier"):
        np.testing.assert_array_equal(view[name], result[name][rows])
    # the rest is spread over the whole file: every tenth of it is drawn
    tenths = np.bincount(rows * 10 // len(points), minlength=10)
    assert tenths.min() > 0.6 * VIEW_POINTS / 10, tenths

    small = wait_for_job(client, submit(client, ply_bytes(points[:VIEW_POINTS])).json()["id"])
    whole = client.get(small["links"]["view"])  # no larger than a view: the PLY result itself
    assert whole.content == client.get(small["links"]["result_ply"]).content


def test_thin_band_job_is_recorded_and_labels_fewer_points(client):
    data = ply_bytes(cube_points(3000, seed=3))
    standard = submit(client, data, name="standard")
    thin = submit(client, data, name="thin", band="thin")
    assert standard.status_code == thin.status_code == 202, thin.text
    assert thin.json()["parameters"]["band"] == "thin"
    assert standard.json()["parameters"]["band"] is None  # the default: standard
    standard, thin = (wait_for_job(client, r.json()["id"]) for r in (standard, thin))
    assert standard["state"] == thin["state"] == "succeeded", thin
    assert client.get(f"/v1/jobs/{thin['id']}").json()["parameters"]["band"] == "thin"
    assert 0 < thin["n_sharp"] < standard["n_sharp"]


def test_min_feature_points_zero_keeps_every_detection(client):
    data = ply_bytes(cube_points(3000, seed=3))
    every = submit(client, data, threshold=0.3, min_feature_points=0)
    assert every.status_code == 202, every.text
    assert every.json()["parameters"]["min_feature_points"] == 0
    job = wait_for_job(client, every.json()["id"])
    assert job["state"] == "succeeded", job
    _, table = read_ply_table(client.get(job["links"]["result_ply"]).content)
    np.testing.assert_array_equal(table["sharp"] == 1, table["sharpness"] >= np.float32(0.3))


def raw(client, body, content_type="application/octet-stream", **kwargs):
    return client.post("/v1/jobs", content=body, headers={"Content-Type": content_type}, **kwargs)


def assert_error(response, status: int, code: str | None = None):
    return assert_problem(response, status, code)


def test_raw_body_upload_and_list(client):
    points = cube_points(2000, seed=2)
    response = raw(
        client, ply_bytes(points, ascii=True), "application/x-ply", params={"name": "raw-cube"}
    )
    assert response.status_code == 202, response.text
    job = wait_for_job(client, response.json()["id"])
    assert job["state"] == "succeeded" and job["input"]["format"] == "ply"
    npz = client.get(f"/v1/jobs/{job['id']}/result", params={"format": "npz"})
    import io as stdio

    arrays = np.load(stdio.BytesIO(npz.content))
    assert arrays["points"].shape == (2000, 3) and arrays["sharp"].shape == (2000,)

    listed = client.get("/v1/jobs", params={"state": "succeeded", "limit": 1})
    page = listed.json()
    assert page["total"] >= 1 and len(page["jobs"]) == 1 and page["jobs"][0]["state"] == "succeeded"
    if page["total"] > 1:
        assert page["next"] and listed.headers["link"] == f'<{page["next"]}>; rel="next"'
        second = client.get(page["next"]).json()["jobs"]
        assert second[0]["state"] == "succeeded" and second[0]["id"] != page["jobs"][0]["id"]
    assert_error(client.get("/v1/jobs", params={"state": "bogus"}), 422, "invalid_parameter")


def test_bad_input_is_refused_and_service_keeps_serving(client, stack):
    good = ply_bytes(cube_points(500))
    cases = [
        (submit(client, good[:-700]), 400, "truncated"),
        (raw(client, good, "image/png"), 415, "unsupported_media_type"),
        (raw(client, b""), 400, "empty_body"),
        (submit(client, b""), 400, "empty_body"),
        (submit(client, b"\x00\x01garbage" * 10, filename="blob.bin"), 415, "unknown_format"),
        (
            submit(client, ply_bytes(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.0]]))),
            422,
            "too_few_points",
        ),
        (submit(client, good, threshold=2), 422, "invalid_parameter"),
        (submit(client, good, normals="magic"), 422, "invalid_parameter"),
        (submit(client, good, band="bogus"), 422, "invalid_parameter"),
        (submit(client, good, min_feature_points=-1), 422, "invalid_parameter"),
        (raw(client, good, params={"band": "bogus"}), 422, "invalid_parameter"),
        (submit(client, good, normals="input"), 422, "no_normals"),
        (submit(client, good, output_format="las"), 422, "unsupported_output"),
        (submit(client, good, callback_url="http://10.0.0.1/hook"), 422, "callback_not_allowed"),
        (client.post("/v1/jobs", data={"name": "no file"}), 415, None),
    ]
    for response, status, code in cases:
        assert_error(response, status, code)
    before = {p.name for p in (stack.storage_root / "jobs").iterdir()}
    assert not list((stack.storage_root / "uploads").iterdir()), "refused uploads must not linger"
    # the service still serves, and none of the refused uploads became a job
    assert client.get("/healthz").json() == {"status": "ok"}
    assert {p.name for p in (stack.storage_root / "jobs").iterdir()} == before

    # what only a full parse finds (a NaN coordinate) is the worker's: the job fails with the
    # reason, which /v1/detect answers as 422
    nan = cube_points(500)
    nan[7, 1] = np.nan
    detect = client.post("/v1/detect", files={"file": ("nan.ply", ply_bytes(nan))})
    assert_error(detect, 422, "non_finite")
    accepted = submit(client, ply_bytes(nan))
    assert accepted.status_code == 202, accepted.text
    job = wait_for_job(client, accepted.json()["id"])
    assert job["state"] == "failed" and job["error"]["code"] == "non_finite", job


def test_upload_over_the_limit_is_413(client, stack):
    limit = stack.settings.max_upload_bytes
    big = b"ply\n" + b"0" * (limit + 1024)
    assert_error(submit(client, big), 413, "too_large")

    def chunks():  # no Content-Length: the cap applies while streaming
        for _ in range(limit // 65536 + 2):
            yield b"1 2 3\n" * 10923

    assert_error(raw(client, chunks(), "text/plain"), 413, "too_large")
    assert not list((stack.storage_root / "uploads").iterdir())
    assert client.get("/healthz").status_code == 200


def test_unknown_job_result_before_completion_and_auth(client, stack):
    assert_error(client.get("/v1/jobs/0123456789abcdef0123456789abcdef"), 404, "not_found")
    assert_error(client.get("/v1/jobs/../../etc/passwd"), 404)
    assert_error(client.get("/v1/jobs/nonsense/result"), 404, "not_found")
    assert_error(client.post("/v1/jobs/0123456789abcdef0123456789abcdef/cancel"), 404, "not_found")

    import httpx

    with httpx.Client(base_url=stack.api.url, timeout=10) as anonymous:
        assert_error(anonymous.get("/v1/jobs"), 401, "unauthorized")
        assert_error(anonymous.get("/v1/jobs", headers={"X-API-Key": "wrong"}), 401, "unauthorized")
        assert anonymous.get("/v1/jobs", headers={"X-API-Key": "test-key-123"}).status_code == 200
        assert anonymous.get("/healthz").status_code == 200  # probes stay open

    # a job held in the queue (the worker frozen, so no race): no result yet, and cancellable
    with stack.worker.frozen():
        job = submit(client, ply_bytes(cube_points(2000, seed=3))).json()
        assert_error(client.get(f"/v1/jobs/{job['id']}/result"), 409, "not_finished")
        cancelled = client.post(f"/v1/jobs/{job['id']}/cancel")
        assert cancelled.status_code == 202 and cancelled.json()["state"] == "cancelled"
    final = wait_for_job(client, job["id"])
    assert final["state"] == "cancelled"
    assert_error(client.get(f"/v1/jobs/{job['id']}/result"), 409, "job_cancelled")
    again = client.post(f"/v1/jobs/{job['id']}/cancel")  # cancelling twice is harmless
    assert again.status_code == 202 and again.json()["state"] == "cancelled"


def test_idempotency_key_returns_the_same_job(client, stack):
    body = ply_bytes(cube_points(800, seed=4))
    first = client.post(
        "/v1/jobs", files={"file": ("a.ply", body)}, headers={"Idempotency-Key": "retry-me-1"}
    )
    second = client.post(
        "/v1/jobs", files={"file": ("a.ply", body)}, headers={"Idempotency-Key": "retry-me-1"}
    )
    assert first.status_code == second.status_code == 202
    assert first.json()["id"] == second.json()["id"]
    assert second.headers["location"] == f"/v1/jobs/{first.json()['id']}"
    other = client.post(
        "/v1/jobs", files={"file": ("a.ply", body)}, headers={"Idempotency-Key": "another"}
    )
    assert other.json()["id"] != first.json()["id"]
    # the same key with another upload, or other parameters, is a client bug: 422, no new job
    for changed in (
        {"files": {"file": ("a.ply", ply_bytes(cube_points(800, seed=5)))}},
        {"files": {"file": ("a.ply", body)}, "data": {"threshold": "0.7"}},
    ):
        reused = client.post("/v1/jobs", headers={"Idempotency-Key": "retry-me-1"}, **changed)
        assert_error(reused, 422, "idempotency_key_reused")
        assert first.json()["id"] in reused.json()["detail"]
    wait_for_job(client, other.json()["id"])


def test_detect_answers_the_result_directly(client):
    body = ply_bytes(cube_points(1500, seed=5))
    response = client.post("/v1/detect", files={"file": ("c.ply", body)}, params={"format": "json"})
    assert response.status_code == 200, response.text
    summary = response.json()
    assert summary["n_points"] == 1500 and "sharp_indices" in summary
    job_id = response.headers["x-mslnet-job"]
    assert client.get(f"/v1/jobs/{job_id}").json()["state"] == "succeeded"

    ply = client.post("/v1/detect", content=body, headers={"Content-Type": "application/x-ply"})
    assert ply.status_code == 200 and ply.content.startswith(b"ply")
    assert len(read_ply_table(ply.content)[1]) == 1500

    too_big = client.post("/v1/detect", files={"file": ("c.ply", ply_bytes(cube_points(25_000)))})
    problem = assert_error(too_big, 422, "too_many_points")
    assert "POST /v1/jobs takes up to" in problem["detail"]  # what to do instead


def test_probes_metrics_info_and_docs(client):
    ready = client.get("/readyz")
    assert ready.status_code == 200, ready.text
    assert ready.json()["status"] == "ready"
    info = client.get("/v1/info").json()
    assert info["auth_required"] is True and "ply" in info["input_formats"]
    assert info["limits"]["max_upload_bytes"] == 4 * 1024 * 1024
    assert isinstance(info["limits"]["max_points"], int)  # a count, never 20000000.0
    assert_error(client.get("/metrics"), 403, "forbidden")  # a tenant's key
    job = submit(client, ply_bytes(cube_points(600, seed=5))).json()  # a run's stages, whatever
    wait_for_job(client, job["id"])  # the tests before this one (it ran alone)
    text = client.get("/metrics", headers={"Authorization": f"Bearer {TEST_ADMIN_KEY}"}).text
    assert "mslnet_http_requests_total" in text
    assert 'mslnet_job_stage_seconds_count{stage="inference"}' in text
    assert "mslnet_queue_depth" in text
    assert client.get("/docs").status_code == 200
    schema = client.get("/openapi.json").json()
    assert {"Job", "JobList", "Problem"} <= set(schema["components"]["schemas"])
    assert "multipart/form-data" in schema["paths"]["/v1/jobs"]["post"]["requestBody"]["content"]
    assert_error(client.get("/no/such/route"), 404, "not_found")


def test_delete_removes_job_and_files(client, stack):
    job = submit(client, ply_bytes(cube_points(600, seed=6))).json()
    wait_for_job(client, job["id"])
    folder = stack.storage_root / "jobs" / job["id"]
    assert (folder / "result.ply").is_file()
    assert_error(client.post(f"/v1/jobs/{job['id']}/cancel"), 409, "already_finished")
    assert client.delete(f"/v1/jobs/{job['id']}").status_code == 204
    assert not folder.exists()
    assert_error(client.get(f"/v1/jobs/{job['id']}"), 404, "not_found")


def test_a_result_gone_from_under_its_job_is_410_not_a_crash(client, stack):
    """The expiry sweep or a DELETE may remove a job's files between the record's check and
    the read (here: removed by hand): the download says they are gone, 410, not a 500."""
    job = submit(client, ply_bytes(cube_points(600, seed=7)), curves="true").json()
    assert wait_for_job(client, job["id"])["state"] == "succeeded"
    folder = stack.storage_root / "jobs" / job["id"]
    for name in ("result.ply", "curves.json"):
        (folder / name).unlink()
    for path in ("result?format=ply", "view", "curves?format=json"):
        assert_error(client.get(f"/v1/jobs/{job['id']}/{path}"), 410, "expired")
    assert client.get(f"/v1/jobs/{job['id']}/result?format=json").status_code == 200


def test_open_api_cors_and_back_pressure(stack):
    """A second API on the same broker and storage: no keys (open), CORS on, no queue room."""
    import httpx

    from tests.service_fixtures import ApiServer

    settings = stack.settings.model_copy(
        update={
            "api_keys": [],
            "admin_keys": [],
            "cors_origins": ["http://dash.example"],
            "max_queued": 0,
        }
    )
    api = ApiServer(settings)
    api.start()
    try:
        with httpx.Client(base_url=api.url, timeout=30) as anonymous:
            assert anonymous.get("/v1/jobs").status_code == 200  # no keys configured: open
            assert anonymous.get("/v1/info").json()["auth_required"] is False
            preflight = anonymous.options(
                "/v1/jobs",
                headers={"Origin": "http://dash.example", "Access-Control-Request-Method": "POST"},
            )
            assert preflight.headers["access-control-allow-origin"] == "http://dash.example"
            full = anonymous.post(
                "/v1/jobs", files={"file": ("c.ply", ply_bytes(cube_points(300)))}
            )
            assert_error(full, 429, "queue_full")
            assert full.headers["retry-after"]
    finally:
        api.stop()


def test_the_api_process_never_imports_torch(tmp_path):
    import subprocess
    import sys

    code = (
        "import sys\n"
        "from worker.settings import Settings\n"
        "from service.app import create_app\n"
        f"app = create_app(Settings(data_dir={str(tmp_path)!r}, broker_url='redis://127.0.0.1:1/0'))\n"
        "app.openapi()\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] == 'torch' or m in ('mslcore.model', 'mslcore.pipeline'))\n"
        "assert not bad, bad\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr


def test_a_job_belongs_to_the_key_that_created_it(stack):
    """Tenants: two keys and an admin key on a second API (same broker, storage and worker)."""
    import httpx

    from tests.service_fixtures import ApiServer

    settings = stack.settings.model_copy(
        update={"api_keys": ["key-a", "key-b"], "admin_keys": ["key-admin"]}
    )
    api = ApiServer(settings)
    api.start()

    def as_key(key):
        return httpx.Client(base_url=api.url, timeout=60, headers={"X-API-Key": key})

    try:
        with as_key("key-a") as a, as_key("key-b") as b, as_key("key-admin") as admin:
            first = a.post(
                "/v1/jobs",
                files={"file": ("a.ply", ply_bytes(cube_points(500)))},
                headers={"Idempotency-Key": "same"},
            )
            assert first.status_code == 202, first.text
            job = first.json()["id"]
            done = wait_for_job(a, job)
            assert done["state"] == "succeeded", done
            ids = lambda client: {j["id"] for j in client.get("/v1/jobs?limit=500").json()["jobs"]}  # noqa: E731
            assert job in ids(a) and job in ids(admin) and job not in ids(b)
            assert b.get("/v1/jobs").json()["total"] == 0
            for method, path in (
                ("GET", f"/v1/jobs/{job}"),
                ("GET", f"/v1/jobs/{job}/result"),
                ("POST", f"/v1/jobs/{job}/cancel"),
                ("DELETE", f"/v1/jobs/{job}"),
            ):
                assert_error(b.request(method, path), 404, "not_found")
            # the same idempotency key from another tenant is another job, not A's
            other = b.post(
                "/v1/jobs",
                files={"file": ("b.ply", ply_bytes(cube_points(400)))},
                headers={"Idempotency-Key": "same"},
            )
            assert other.status_code == 202 and other.json()["id"] != job
            assert a.get(f"/v1/jobs/{job}/result").status_code == 200
            assert admin.get(f"/v1/jobs/{job}").json()["id"] == job
            assert admin.delete(f"/v1/jobs/{job}").status_code == 204
            assert a.get(f"/v1/jobs/{job}").status_code == 404
            wait_for_job(b, other.json()["id"])
    finally:
        api.stop()


def test_errors_name_the_clients_file_not_the_servers(client):
    # found by the API from the header: a vertex count the file is far too short for
    truncated = ply_bytes(cube_points(900, seed=8))[:-4000]
    refused = client.post("/v1/jobs", files={"file": ("scan-42.ply", truncated)})
    assert refused.status_code in (400, 422), refused.text
    message = refused.json()["detail"]
    assert "scan-42.ply" in message and "input" not in message and ".part" not in message
    # found by the worker's full read: a word where a number belongs
    text = ply_bytes(cube_points(900, seed=9), ascii=True).replace(b"\n0.", b"\nnan-ish 0.", 1)
    job = client.post("/v1/jobs", files={"file": ("scan-43.ply", text)}).json()
    job = wait_for_job(client, job["id"])
    assert job["state"] == "failed", job
    assert "scan-43.ply" in job["error"]["message"] and "input.ply" not in job["error"]["message"]


def test_an_obj_uploads_vertex_colours_come_back_in_its_ply_result(client):
    """An OBJ of ``v x y z r g b`` lines (MeshLab's 0-1 colours) came back with no colour:
    its PLY result had x y z and the detection only, where a PLY's colours are kept."""
    points = cube_points(2000, seed=6)
    rgb = np.random.default_rng(6).integers(0, 256, size=(len(points), 3))
    text = "".join(
        "v {:.6f} {:.6f} {:.6f} {:.6g} {:.6g} {:.6g}\n".format(*p, *(c / 255))
        for p, c in zip(points, rgb)
    )
    job = submit(client, text.encode(), filename="scan.obj").json()
    job = wait_for_job(client, job["id"])
    assert job["state"] == "succeeded", job
    props, table = read_ply_table(client.get(job["links"]["result_ply"]).content)
    assert ("red", "uchar") in props and ("blue", "uchar") in props, props
    assert np.array_equal(np.stack([table["red"], table["green"], table["blue"]], 1), rgb)
