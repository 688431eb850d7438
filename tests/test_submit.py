"""``mslnet submit`` against the session's real stack (API, Redis, worker) over HTTP: the result
it writes is the job's, a retry after a dropped answer names the same job, and every refusal
is one line with the exit status ``mslnet detect`` would give."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from tests.conftest import TEST_API_KEY
from tests.service_fixtures import free_port, generated_part, ply_bytes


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


class DroppingProxy:
    """A TCP relay to ``port`` of one HTTP/1.1 request a connection (sent on with ``Connection:
    close``), which hangs up on the client instead of relaying the answer of the first
    ``POST`` (the server has made the job, the client never hears of it), and in the middle of
    the body of the first result download."""

    def __init__(self, port: int) -> None:
        self.target, self.dropped, self.cut, self.heads = port, 0, 0, []
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.port = self.listener.getsockname()[1]
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self) -> None:
        while True:
            try:
                client, _ = self.listener.accept()
            except OSError:
                return
            threading.Thread(target=self._relay, args=(client,), daemon=True).start()

    def _relay(self, client: socket.socket) -> None:
        with client:
            data = b""
            while b"\r\n\r\n" not in data:
                if not (chunk := client.recv(65536)):
                    return
                data += chunk
            head, _, body = data.partition(b"\r\n\r\n")
            self.heads.append(head.lower())
            lines = [
                line for line in head.split(b"\r\n") if not line.lower().startswith(b"connection:")
            ]
            length = next(
                (
                    int(line.split(b":")[1])
                    for line in lines
                    if line.lower().startswith(b"content-length:")
                ),
                0,
            )
            while len(body) < length:
                body += client.recv(65536)
            with socket.create_connection(("127.0.0.1", self.target)) as upstream:
                upstream.sendall(b"\r\n".join([*lines, b"Connection: close"]) + b"\r\n\r\n" + body)
                answer = b""
                while chunk := upstream.recv(65536):
                    answer += chunk
            if lines[0].startswith(b"POST") and not self.dropped:
                self.dropped += 1
                return  # the job is made; its answer never reaches the client
            if b"/result" in lines[0] and not self.cut:
                self.cut += 1
                answer = answer[: len(answer) // 2]  # the headers and part of the body
            client.sendall(answer)

    def close(self) -> None:
        self.listener.close()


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
