"""Curves through the job API: a job run with curves=true, its four downloads read back by real
readers, the 404 of a job run without, and the tenant rules of results (real HTTP, Redis and
worker)."""

from __future__ import annotations

import io
import json

import ezdxf
import httpx
import pytest

from mslcore.training.synthetic import TEST_SETS, make_cloud
from tests.service_fixtures import ApiServer, assert_problem, ply_bytes, wait_for_job


@pytest.fixture(scope="module")
def part_ply() -> bytes:
    return ply_bytes(make_cloud(TEST_SETS["clean"]["seeds"][5], n_points=8_000).points)


def submit(client, data: bytes, **params):
    return client.post(
        "/v1/jobs",
        files={"file": ("part.ply", data, "application/octet-stream")},
        data={k: str(v) for k, v in params.items()},
    )


def assert_error(response, status: int, code: str):
    assert_problem(response, status, code)


def test_a_job_run_with_curves_offers_them_in_four_formats(client, part_ply):
    with_curves = submit(client, part_ply, curves="true", name="part")
    without = submit(client, part_ply)
    assert with_curves.status_code == without.status_code == 202, with_curves.text
    assert with_curves.json()["parameters"]["curves"] is True
    job = wait_for_job(client, with_curves.json()["id"])
    assert job["state"] == "succeeded", job
    assert job["links"]["curves"] == f"/v1/jobs/{job['id']}/curves" and "curves" in job["timings"]

    data = client.get(job["links"]["curves"])  # json by default
    assert data.status_code == 200 and data.headers["content-type"].startswith("application/json")
    assert 'filename="part.curves.json"' in data.headers["content-disposition"]
    curves = data.json()
    assert curves["curves"] and {"kind", "closed", "points"} <= set(curves["curves"][0])
    n = len(curves["curves"])

    geo = client.get(job["links"]["curves"], params={"format": "geojson"})
    lines = [f for f in geo.json()["features"] if f["geometry"]["type"] == "LineString"]
    assert len(lines) == n
    dxf = client.get(job["links"]["curves"], params={"format": "dxf"})
    doc = ezdxf.read(io.StringIO(dxf.content.decode()))
    assert len(doc.modelspace().query("POLYLINE")) == n
    obj = client.get(job["links"]["curves"], params={"format": "obj"}).text
    assert sum(line.startswith("l ") for line in obj.splitlines()) == n
    assert_error(
        client.get(job["links"]["curves"], params={"format": "svg"}), 422, "invalid_parameter"
    )

    plain = wait_for_job(client, without.json()["id"])
    assert plain["state"] == "succeeded" and "curves" not in plain["links"]
    assert_error(client.get(f"/v1/jobs/{plain['id']}/curves"), 404, "no_curves")
    assert_error(client.get("/v1/jobs/0123456789abcdef0123456789abcdef/curves"), 404, "not_found")


def test_curves_follow_the_tenant_rules_of_results(stack, part_ply):
    settings = stack.settings.model_copy(update={"api_keys": ["key-a", "key-b"]})
    api = ApiServer(settings)
    api.start()
    try:
        with (
            httpx.Client(base_url=api.url, timeout=60, headers={"X-API-Key": "key-a"}) as a,
            httpx.Client(base_url=api.url, timeout=60, headers={"X-API-Key": "key-b"}) as b,
        ):
            job = submit(a, part_ply, curves="true").json()["id"]
            assert wait_for_job(a, job)["state"] == "succeeded"
            assert a.get(f"/v1/jobs/{job}/curves").status_code == 200
            assert_error(b.get(f"/v1/jobs/{job}/curves"), 404, "not_found")
            json.dumps(a.get(f"/v1/jobs/{job}").json())
    finally:
        api.stop()


def test_each_curves_format_is_sent_as_its_registered_media_type(client, part_ply):
    """An OBJ was sent as text/plain and a DXF as application/dxf: each now goes as its
    registered type (``mslcore.config.CURVE_MEDIA_TYPES``), also to HEAD."""
    job = wait_for_job(client, submit(client, part_ply, curves="true").json()["id"])
    assert job["state"] == "succeeded", job
    expected = {
        "json": "application/json",
        "obj": "model/obj",
        "dxf": "image/vnd.dxf",
        "geojson": "application/geo+json",
    }
    for fmt, media in expected.items():
        for method in ("GET", "HEAD"):
            answer = client.request(method, job["links"]["curves"], params={"format": fmt})
            assert answer.status_code == 200, (fmt, method, answer.text)
            assert answer.headers["content-type"].split(";")[0] == media, (fmt, method)
