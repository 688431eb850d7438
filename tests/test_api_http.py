"""HTTP semantics a demanding client relies on, over real HTTP to the session's stack (a real
redis-server, a worker, the API under uvicorn): the ``Allow`` of a 405, conditional and partial
downloads of a result, content negotiation by ``Accept``, what a page of another origin may
read."""

from __future__ import annotations

import json
import re
from urllib.parse import unquote

import httpx
import pytest

from tests.service_fixtures import (
    BAD_FRAMING,
    ApiServer,
    assert_problem,
    cube_points,
    ply_bytes,
    raw_answer,
    wait_for_job,
)


@pytest.fixture(scope="module")
def finished(stack) -> dict:
    """One succeeded job of a small cube, shared by the download tests."""
    response = stack.client.post(
        "/v1/jobs", files={"file": ("cube.ply", ply_bytes(cube_points(2000, seed=3)))}
    )
    assert response.status_code == 202, response.text
    job = wait_for_job(stack.client, response.json()["id"])
    assert job["state"] == "succeeded", job
    return job


@pytest.mark.parametrize(
    ("method", "path", "takes"),
    [
        ("PUT", "/v1/jobs", "GET, HEAD, POST"),
        ("PATCH", "/v1/jobs/{id}", "DELETE, GET, HEAD"),
        ("DELETE", "/v1/jobs/{id}/result", "GET, HEAD"),
        ("GET", "/v1/jobs/{id}/cancel", "POST"),
        ("POST", "/static/app.js", "GET, HEAD"),  # StaticFiles' 405 named no method
    ],
)
def test_a_405_allows_every_method_of_its_path(client, finished, method, path, takes):
    """``Allow`` named the methods of the path's first route alone: ``PUT /v1/jobs`` answered
    ``Allow: POST`` (it lists jobs with GET too), a job's path ``Allow: GET`` (DELETE too),
    the dashboard's files no ``Allow`` at all."""
    url = path.format(id=finished["id"])
    problem = assert_problem(client.request(method, url), 405, "method_not_allowed")
    assert client.request(method, url).headers["allow"] == takes
    assert f"{method} is not taken at {url}; it takes {takes}" == problem["detail"]


def test_a_result_answers_304_to_a_client_whose_copy_is_current(client, finished):
    """A result answered its ETag and Last-Modified, then sent the whole file again to the
    ``If-None-Match`` / ``If-Modified-Since`` of a client or cache that holds it."""
    url = finished["links"]["result"]
    first = client.get(url)
    assert first.status_code == 200 and first.content
    etag, modified = first.headers["etag"], first.headers["last-modified"]
    earlier = "Thu, 01 Jan 1970 00:00:00 GMT"
    for headers in (
        {"If-None-Match": etag},
        {"If-None-Match": f'"other", W/{etag}'},
        {"If-None-Match": "*"},
        {"If-Modified-Since": modified},
        {"If-None-Match": etag, "Range": "bytes=0-9"},
    ):
        for method in ("GET", "HEAD"):
            unchanged = client.request(method, url, headers=headers)
            assert unchanged.status_code == 304, (method, headers, unchanged.text)
            assert unchanged.content == b"" and unchanged.headers["etag"] == etag
            assert unchanged.headers["last-modified"] == modified
    for headers in (
        {"If-None-Match": '"other"'},
        {"If-Modified-Since": earlier},
        {"If-Modified-Since": "yesterday"},
        {"If-None-Match": '"other"', "If-Modified-Since": modified},  # the tag decides
    ):
        again = client.get(url, headers=headers)
        assert again.status_code == 200 and again.content == first.content, headers


def test_a_range_of_a_unit_it_does_not_know_is_ignored(client, finished):
    """RFC 9110: a server MUST ignore a Range of a unit it does not understand (and send the
    whole file); ``Range: items=0-5`` was refused 400. A bytes range is served as before."""
    url = finished["links"]["result"]
    whole = client.get(url).content
    for unit in ("items=0-5", "pages=1", "none"):
        response = client.get(url, headers={"Range": unit})
        assert response.status_code == 200 and response.content == whole, (unit, response.text)
        assert "content-range" not in response.headers
    part = client.get(url, headers={"Range": "Bytes=0-9"})
    assert part.status_code == 206 and part.content == whole[:10]
    assert part.headers["content-range"] == f"bytes 0-9/{len(whole)}"
    assert_problem(client.get(url, headers={"Range": "bytes=abc"}), 400, "bad_request")


@pytest.mark.parametrize(
    ("accept", "format"),
    [
        ("application/x-ply;q=0, application/json", "json"),
        ("application/x-ply;q=0.1, application/json;q=0.9", "json"),
        ("application/json;q=0.5, application/x-ply", "ply"),
        ("application/json, application/x-ply", "json"),  # equals: the first listed
        ("application/json;q=0", "ply"),  # refused: the job's own format
        ("image/png", "ply"),
        # the job wrote no laz: the best of those it wrote (it answered 404 format_unavailable)
        ("application/vnd.laszip, application/json;q=0.5", "json"),
        ("application/vnd.las;q=0.9, application/x-npz;q=0.1", "npz"),
    ],
)
def test_a_result_is_chosen_by_accept_weights_and_varies_on_accept(
    client, finished, accept, format
):
    """``Accept`` chose the first listed type it knew whatever its ``q``: ``x-ply;q=0`` (the
    client refuses PLY) got the PLY. Its answer must say ``Vary: Accept`` so that no cache
    hands one client's PLY to another that asked for JSON."""
    response = client.get(finished["links"]["result"], headers={"Accept": accept})
    assert response.status_code == 200, response.text
    assert f'.sharp.{format}"' in response.headers["content-disposition"], accept
    assert "accept" in {v.strip().lower() for v in response.headers["vary"].split(",")}
    etag = response.headers["etag"]
    unchanged = client.get(
        finished["links"]["result"], headers={"Accept": accept, "If-None-Match": etag}
    )
    assert unchanged.status_code == 304 and "accept" in unchanged.headers["vary"].lower()


def test_accept_naming_only_formats_the_job_did_not_write_is_a_404_naming_them(client, finished):
    response = client.get(finished["links"]["result"], headers={"Accept": "application/vnd.las"})
    assert_problem(response, 404, "format_unavailable")
    assert "no las result" in response.json()["detail"]


@pytest.mark.parametrize(
    ("accept", "status", "answer"),
    [
        ("application/vnd.laszip, application/json;q=0.5", 200, "application/json"),
        ("application/vnd.las;q=0.9, application/x-npz;q=0.1", 200, "application/x-npz"),
        ("application/vnd.las, application/x-ply;q=0", 422, "unsupported_output"),
    ],
)
def test_detect_answers_a_non_las_upload_in_the_best_format_accept_takes(
    client, accept, status, answer
):
    """``POST /v1/detect`` asked the job for the LAZ that ``Accept`` prefers and refused a PLY
    upload 422 ``unsupported_output``, though the client takes JSON at a lower q; where Accept
    takes only LAS/LAZ the refusal stands."""
    body = ply_bytes(cube_points(1500, seed=5))
    response = client.post(
        "/v1/detect", files={"file": ("c.ply", body)}, headers={"Accept": accept}, timeout=120
    )
    assert response.status_code == status, response.text
    if status == 200:
        assert response.headers["content-type"].startswith(answer)
    else:
        assert response.json()["code"] == answer


def test_a_result_is_served_as_the_media_type_accept_names_it_by(client, finished):
    """PLY and NPZ results were served as ``application/octet-stream``, though ``Accept``
    names them ``application/x-ply`` and ``application/x-npz``: a client that asked for a PLY
    was answered a type it had not asked for, and that type asked for chose nothing. Now one
    media type per format, both ways."""
    formats = [name.removeprefix("result_") for name in finished["links"] if "result_" in name]
    assert {"ply", "json", "npz"} <= set(formats), formats
    for fmt in formats:
        by_format = client.get(finished["links"][f"result_{fmt}"])
        media = by_format.headers["content-type"].partition(";")[0]
        assert media != "application/octet-stream", fmt
        by_accept = client.get(finished["links"]["result"], headers={"Accept": media})
        assert by_accept.headers["content-type"] == by_format.headers["content-type"], fmt
        assert by_accept.content == by_format.content, fmt
    assert client.head(finished["links"]["view"]).headers["content-type"] == "application/x-ply"


def test_a_page_of_another_origin_may_read_a_downloads_name_and_range(stack, finished):
    """With ``MSLNET_CORS_ORIGINS``, a page of that origin could not read a result's
    Content-Disposition (its file name) nor Content-Range / Accept-Ranges (to resume it): they
    were not in Access-Control-Expose-Headers. A second API on the stack's broker and storage."""
    origin = "http://dash.example"
    api = ApiServer(stack.settings.model_copy(update={"cors_origins": [origin]}))
    api.start()
    try:
        response = httpx.get(
            api.url + finished["links"]["result"],
            headers={**stack.client.headers, "Origin": origin, "Range": "bytes=0-9"},
        )
    finally:
        api.stop()
    assert response.status_code == 206 and response.headers["access-control-allow-origin"] == origin
    exposed = {
        h.strip().lower() for h in response.headers["access-control-expose-headers"].split(",")
    }
    assert {"content-disposition", "content-range", "accept-ranges", "etag"} <= exposed, exposed


def test_a_compressed_upload_is_told_the_codings_it_may_use(client):
    """A body with ``Content-Encoding: gzip`` is 415; RFC 7694 has the answer name the codings
    the server takes (``Accept-Encoding``), so a client that compresses uploads knows to send
    the file as it is: the 415 named none, the same answer as a wrong content type."""
    import gzip

    response = client.post(
        "/v1/jobs?filename=c.ply",
        content=gzip.compress(ply_bytes(cube_points(300))),
        headers={"Content-Type": "application/x-ply", "Content-Encoding": "gzip"},
    )
    assert_problem(response, 415, "unsupported_media_type")
    assert response.headers["accept-encoding"] == "identity"


def test_a_multipart_body_cut_before_its_closing_boundary_is_refused(client, stack):
    """A multipart body that stops before ``--boundary--`` (a client or proxy that cut it,
    with a Content-Length of what it did send) was taken as whole: an XYZ cloud cut in half
    made a job of half its points. Now 400 ``bad_multipart``, no job, no file left."""
    rows = "\n".join(" ".join(f"{v:.6f}" for v in p) for p in cube_points(400)) + "\n"
    head = b'--XyZ\r\nContent-Disposition: form-data; name="file"; filename="scan.xyz"\r\n\r\n'
    cut = rows.encode()[: len(rows) // 2]
    cut = head + cut[: cut.rindex(b"\n") + 1]
    listed = client.get("/v1/jobs").json()["total"]
    response = client.post(
        "/v1/jobs", content=cut, headers={"Content-Type": "multipart/form-data; boundary=XyZ"}
    )
    problem = assert_problem(response, 400, "bad_multipart")
    assert "closing boundary (--XyZ--)" in problem["detail"]
    assert client.get("/v1/jobs").json()["total"] == listed
    assert not list((stack.storage_root / "uploads").iterdir())
    whole = head + rows.encode() + b"\r\n--XyZ--"  # the CRLF after the close is optional
    response = client.post(
        "/v1/jobs", content=whole, headers={"Content-Type": "multipart/form-data; boundary=XyZ"}
    )
    assert response.status_code == 202 and response.json()["n_points"] == 400, response.text


def test_a_download_is_named_for_clients_that_read_filename_alone(client):
    """A result of a non-ASCII name was named by ``filename*`` alone (a store's stream named
    every result so), which ``curl -OJ`` does not read: it saved the file as ``result``. Now
    an ASCII ``filename`` too, before the UTF-8 ``filename*`` (RFC 6266, 4.3)."""
    response = client.post(
        "/v1/jobs",
        files={"file": ("c.ply", ply_bytes(cube_points(1500, seed=4)))},
        data={"name": "Wälzlager Ø12"},
    )
    job = wait_for_job(client, response.json()["id"])
    assert job["state"] == "succeeded", job
    disposition = client.head(job["links"]["result"]).headers["content-disposition"]
    plain = re.search(r'(?<![*\w])filename="([^"]*)"', disposition)
    utf8 = re.search(r"filename\*=UTF-8''(\S+)", disposition, re.IGNORECASE)
    assert plain and plain.group(1) == "W_lzlager _12.sharp.ply", disposition
    assert utf8 and unquote(utf8.group(1)) == "Wälzlager Ø12.sharp.ply", disposition


@pytest.mark.parametrize(
    "name, filename, expected",
    [
        ("..", "c.ply", "c.sharp.ply"),
        ("\x00", "c.ply", "c.sharp.ply"),
        (" . ", "..ply", "cloud.sharp.ply"),
    ],
)
def test_a_job_named_only_dots_or_control_characters_downloads_under_a_sensible_name(
    client, name, filename, expected
):
    """A job named ``..`` was downloaded as ``...sharp.ply`` and one named ``\\x00`` as
    ``.sharp.ply`` (a hidden file): a name with nothing left but dots and blanks gives way to
    the upload's filename, and that to ``cloud``."""
    response = client.post(
        "/v1/jobs",
        files={"file": (filename, ply_bytes(cube_points(1500, seed=4)))},
        data={"name": name},
    )
    assert response.status_code == 202, response.text
    job = wait_for_job(client, response.json()["id"])
    assert job["state"] == "succeeded", job
    disposition = client.head(job["links"]["result"]).headers["content-disposition"]
    assert f'filename="{expected}"' in disposition, disposition


def test_a_jobs_json_result_names_the_ply_list_properties_it_left_out(client, tmp_path):
    """A PLY upload's vertex list property is in no output: its job's JSON says so
    (``left_out``) where it said nothing."""
    import numpy as np
    from plyfile import PlyData, PlyElement

    points = cube_points(1500, seed=6)
    vertex = np.empty(len(points), [("x", "f4"), ("y", "f4"), ("z", "f4"), ("tags", "O")])
    for axis, name in enumerate("xyz"):
        vertex[name] = points[:, axis]
    vertex["tags"] = [np.zeros(i % 2, dtype=np.int32) for i in range(len(points))]
    PlyData([PlyElement.describe(vertex, "vertex")]).write(str(tmp_path / "t.ply"))
    response = client.post("/v1/jobs", files={"file": ("t.ply", (tmp_path / "t.ply").read_bytes())})
    job = wait_for_job(client, response.json()["id"])
    assert job["state"] == "succeeded", job
    assert client.get(job["links"]["result_json"]).json()["left_out"] == ["tags"]


@pytest.mark.parametrize("case", sorted(BAD_FRAMING))
def test_a_request_of_broken_framing_is_answered_a_problem_document(stack, case):
    """A Content-Length that is no number (or given twice), a broken chunked body, a header
    line without a colon: uvicorn's parser refused them with a text/plain 400 ("Invalid HTTP
    request received."), where every other error of the API is a problem document."""
    status, headers, body = raw_answer(stack.api.url, BAD_FRAMING[case])
    assert status == "HTTP/1.1 400 Bad Request", (status, body)
    assert headers["content-type"] == "application/problem+json", headers
    assert int(headers["content-length"]) == len(body) and headers["connection"] == "close"
    problem = json.loads(body)
    assert problem["status"] == 400 and problem["code"] == "bad_request", problem
    assert "\n" not in problem["detail"] and "HTTP framing" in problem["detail"]
    assert stack.client.get("/healthz").status_code == 200  # the server goes on
