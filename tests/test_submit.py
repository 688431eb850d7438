"""``mslnet submit`` against the session's real stack (API, Redis, worker) over HTTP: the result
it writes is the job's, a retry after a dropped answer names the same job, and every refusal
is one line with the exit status ``mslnet detect`` would give."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
import pytest

from tests.conftest import TEST_API_KEY
from tests.service_fixtures import DroppingProxy, free_port, generated_part, ply_bytes


def submit(*args, timeout: float = 120):
    return subprocess.run(
        [sys.executable, "-m", "mslcore.cli", "submit", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@pytest.fixture(scope="module")
def part(tmp_path_factory):
    path = tmp_path_factory.mktemp("submit") / "part.ply"
    path.write_bytes(ply_bytes(generated_part(3000, seed=7)))
    return path


def _total(stack) -> int:
    return stack.client.get("/v1/jobs", params={"limit": 1}).json()["total"]


def test_submit_writes_the_jobs_result_and_its_curves(stack, part, tmp_path):
    before = _total(stack)
    out = tmp_path / "part.sharp.ply"
    server = ("--server", stack.api.url, "--api-key", TEST_API_KEY)
    run = submit(part, "-o", out, "--curves", "json", "--set", "threshold=0.6", *server)
    assert run.returncode == 0, run.stderr
    job_id = run.stdout.split("(job ")[1].split(")")[0]
    assert _total(stack) == before + 1
    job = stack.client.get(f"/v1/jobs/{job_id}").json()
    assert job["parameters"]["threshold"] == 0.6 and job["parameters"]["curves"] is True
    result = stack.client.get(f"/v1/jobs/{job_id}/result", params={"format": "ply"})
    assert out.read_bytes() == result.content
    curves = json.loads((tmp_path / "part.sharp.curves.json").read_text())
    assert curves == stack.client.get(f"/v1/jobs/{job_id}/curves").json()
    assert f"{job['n_sharp']:,} of 3,000 points sharp" in run.stdout


def test_a_retry_after_a_dropped_answer_names_the_same_job(stack, part, tmp_path):
    proxy = DroppingProxy(int(stack.api.url.rsplit(":", 1)[1]))
    try:
        before = _total(stack)
        out = tmp_path / "part.npz"
        url = f"http://127.0.0.1:{proxy.port}"
        run = submit(part, "-o", out, "--server", url, "--api-key", TEST_API_KEY)
        assert run.returncode == 0, run.stderr
        assert proxy.dropped == 1 and proxy.cut == 1
        assert _total(stack) == before + 1  # the retry's key found the job the drop hid
        job_id = run.stdout.split("(job ")[1].split(")")[0]
        whole = stack.client.get(f"/v1/jobs/{job_id}/result", params={"format": "npz"})
        assert out.read_bytes() == whole.content  # the cut download went on where it stopped
        results = [head for head in proxy.heads if b"/result" in head.split(b"\r\n")[0]]
        assert len(results) == 2 and b"\r\nrange: bytes=" in results[1]
        assert f"\r\nif-range: {whole.headers['etag']}".encode() in results[1]  # this version
        assert len(np.load(out)["sharp"]) == 3000
    finally:
        proxy.close()


def test_refusals_are_one_line_with_detects_exit_status(stack, part, tmp_path):
    out = tmp_path / "o.ply"
    no_key = submit(part, "-o", out, "--server", stack.api.url)
    assert no_key.returncode == 2 and "--api-key or MSLNET_API_KEY" in no_key.stderr
    few = tmp_path / "few.xyz"
    few.write_text("0 0 0\n1 0 0\n")
    refused = submit(few, "-o", out, "--server", stack.api.url, "--api-key", TEST_API_KEY)
    assert refused.returncode == 2 and "HTTP 4" in refused.stderr, refused.stderr
    start = time.monotonic()
    nobody = submit(part, "-o", out, "--server", f"http://127.0.0.1:{free_port()}")
    assert nobody.returncode == 1 and "cannot reach" in nobody.stderr
    assert time.monotonic() - start < 30  # no retries for a server that never answered
    bad_url = submit(part, "-o", out, "--server", "localhost:8000")
    assert bad_url.returncode == 2 and "expected an http:// or https:// URL" in bad_url.stderr
    for run in (no_key, refused, nobody):
        assert run.stderr.count("\n") == 1 and "Traceback" not in run.stderr, run.stderr
    assert not out.exists()
