"""The worker through the real stack: cancellation, callbacks, expiry, stale jobs, accuracy."""

from __future__ import annotations

import contextlib
import hashlib
import hmac
import json
import os
import threading
import time
from http.server import BaseHTTPRequestHandler, HTTPServer

import httpx
import numpy as np
import pytest

from service import housekeeping
from tests.conftest import VIEW_POINTS
from tests.service_fixtures import (
    ApiServer,
    WorkerProcess,
    cube_points,
    ply_bytes,
    read_ply_table,
    wait_for_job,
    wait_until,
)
from worker.jobs import JobRecord
from worker.settings import Settings
from worker.storage import LocalStorage


def submit(client, points, **params):
    response = client.post(
        "/v1/jobs",
        files={"file": ("cloud.ply", ply_bytes(points))},
        data={k: str(v) for k, v in params.items()},
    )
    assert response.status_code == 202, response.text
    return response.json()


def test_cancel_running_and_queued_jobs(client, stack):
    running = submit(client, cube_points(60_000, seed=10))
    queued = submit(client, cube_points(1000, seed=11))
    lock = stack.storage_root / "jobs" / running["id"] / "job.lock"
    mid_pipeline = ("graph", "neighbourhoods", "normals", "descriptors")

    def cancel_both_mid_pipeline():
        """With the worker frozen mid-pipeline (no race with a fast machine), cancel both jobs."""
        with stack.worker.frozen(job_lock=lock):
            if client.get(f"/v1/jobs/{running['id']}").json()["stage"] not in mid_pipeline:
                return False
            # the small job waits behind the running one (one worker process): cancelled at once
            assert client.post(f"/v1/jobs/{queued['id']}/cancel").json()["state"] == "cancelled"
            answer = client.post(f"/v1/jobs/{running['id']}/cancel").json()
            assert answer["state"] == "running"  # the worker stops at its next check
            return True

    wait_until(cancel_both_mid_pipeline, 60, what="the big job to be mid-pipeline")
    final = wait_for_job(client, running["id"], timeout=60)
    assert final["state"] == "cancelled" and final["finished_at"]
    assert not list((stack.storage_root / "jobs" / running["id"]).glob("result.*"))
    # the queued job's message still reaches the worker, which skips it
    time.sleep(1.0)
    assert client.get(f"/v1/jobs/{queued['id']}").json()["state"] == "cancelled"
    after = submit(client, cube_points(800, seed=12))
    assert wait_for_job(client, after["id"])["state"] == "succeeded"


class _Hook(BaseHTTPRequestHandler):
    received: list = []
    fail_first = 0

    def do_POST(self):  # noqa: N802
        body = self.rfile.read(int(self.headers["Content-Length"]))
        type(self).received.append((dict(self.headers), body))
        status = 500 if len(type(self).received) <= type(self).fail_first else 204
        self.send_response(status)
        self.end_headers()

    def log_message(self, *args):
        pass


def test_callback_is_signed_retried_and_allow_listed(client, stack):
    _Hook.received, _Hook.fail_first = [], 1
    server = HTTPServer(("127.0.0.1", 0), _Hook)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        url = f"http://127.0.0.1:{server.server_port}/hook"
        job = submit(client, cube_points(1000, seed=13), callback_url=url)
        wait_for_job(client, job["id"])
        final = wait_until(
            lambda: (
                (j := client.get(f"/v1/jobs/{job['id']}").json())["callback_state"] == "delivered"
                and j
            ),
            30,
            what="the callback to be delivered",
        )
        assert len(_Hook.received) == 2  # one failure (500), then the retry
        headers, body = _Hook.received[-1]
        stamp = headers["X-Mslnet-Timestamp"]
        expected = hmac.new(
            b"test-secret", stamp.encode() + b"." + body, hashlib.sha256
        ).hexdigest()
        assert headers["X-Mslnet-Signature"] == f"sha256={expected}"
        payload = json.loads(body)
        assert payload["id"] == job["id"] and payload["state"] == "succeeded"
        assert payload["n_points"] == final["n_points"] == 1000
    finally:
        server.shutdown()
    refused = client.post(
        "/v1/jobs",
        files={"file": ("c.ply", ply_bytes(cube_points(100)))},
        data={"callback_url": "http://localhost:9/hook"},
    )
    assert refused.status_code == 422 and refused.json()["code"] == "callback_not_allowed"


class _Answers(BaseHTTPRequestHandler):
    """A callback host answering each path as ``plan`` says: a list of (status, headers), the
    last one repeated; ``hits`` counts the POSTs per path."""

    plan: dict = {}
    hits: dict = {}

    def do_POST(self):  # noqa: N802
        self.rfile.read(int(self.headers["Content-Length"]))
        seen = type(self).hits.setdefault(self.path, 0)
        type(self).hits[self.path] = seen + 1
        answers = type(self).plan[self.path]
        status, headers = answers[min(seen, len(answers) - 1)]
        self.send_response(status)
        for name, value in headers.items():
            self.send_header(name, value)
        self.send_header("Content-Length", "0")
        self.end_headers()

    def log_message(self, *args):
        pass


def test_a_redirect_or_a_4xx_fails_the_callback_at_once_and_429_is_retried(client, stack):
    _Answers.hits = {}
    _Answers.plan = {
        "/moved": [(307, {"Location": "http://10.0.0.7/internal/hook"})],
        "/gone": [(404, {})],
        "/busy": [(429, {}), (204, {})],
    }
    server = HTTPServer(("127.0.0.1", 0), _Answers)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        jobs = {
            path: submit(
                client,
                cube_points(800, seed=15),
                callback_url=f"http://127.0.0.1:{server.server_port}{path}",
            )["id"]
            for path in _Answers.plan
        }

        def settled():
            states = {
                p: client.get(f"/v1/jobs/{i}").json()["callback_state"] for p, i in jobs.items()
            }
            done = all(s and s.startswith(("failed", "delivered")) for s in states.values())
            return states if done else None

        states = wait_until(settled, 60, interval=0.2, what="the callbacks to settle")
        time.sleep(1.5)  # a retry, were one due, would land by now (the backoff starts at 1 s)
        assert _Answers.hits == {"/moved": 1, "/gone": 1, "/busy": 2}, (_Answers.hits, states)
        moved = states["/moved"]
        assert moved == (
            "failed after 1 attempt: the callback host redirected (307) to "
            "http://10.0.0.7/internal/hook; redirects are not followed"
        ), moved
        assert states["/gone"] == "failed after 1 attempt: the callback answered 404"
        assert states["/busy"] == "delivered"
    finally:
        server.shutdown()


def test_a_job_cancelled_while_queued_still_calls_back_once(client, stack):
    _Answers.hits, _Answers.plan = {}, {"/ended": [(204, {})]}
    server = HTTPServer(("127.0.0.1", 0), _Answers)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        with stack.worker.frozen():  # the job stays queued: no worker takes it
            job = submit(
                client,
                cube_points(800, seed=16),
                callback_url=f"http://127.0.0.1:{server.server_port}/ended",
            )
            assert client.post(f"/v1/jobs/{job['id']}/cancel").json()["state"] == "cancelled"
        wait_until(
            lambda: client.get(f"/v1/jobs/{job['id']}").json()["callback_state"] == "delivered",
            30,
            what="the cancelled job's callback",
        )
        time.sleep(1.0)  # the job's own message reaches the worker too: no second callback
        assert _Answers.hits == {"/ended": 1}
    finally:
        server.shutdown()


def test_expiry_and_stale_jobs(client, stack):
    job = submit(client, cube_points(VIEW_POINTS + 100, seed=14))  # a view is written too
    job = wait_for_job(client, job["id"])
    storage = LocalStorage(stack.settings.data_dir)
    assert (stack.storage_root / "jobs" / job["id"] / "view.ply").is_file()
    # the sweeps below run a day ahead, where every running job reads silent: one of the shared
    # stack's still running then (an earlier test's, on a loaded machine) would be counted lost
    # too, or queued again under its worker. So none is queued or running before they start.
    try:
        wait_until(lambda: not storage.index.unfinished(), 120, what="the stack to be idle")
    except AssertionError as exc:
        raise AssertionError(f"{exc}: {storage.index.unfinished()}") from None
    # a job whose worker vanished without a trace (its heartbeat stopped long ago), the client's
    from service.auth import owner_of
    from tests.conftest import TEST_API_KEY

    lost = JobRecord(
        id="f" * 32,
        owner=owner_of(TEST_API_KEY),
        state="running",
        created_at=time.time() - 600,
        started_at=time.time() - 600,
        heartbeat_at=time.time() - 600,
        worker="elsewhere:1",
        attempts=stack.settings.max_attempts,
        input_format="ply",
        input_filename="x.ply",
    )
    upload = storage.new_upload_path()
    upload.write_bytes(b"ply\n")
    storage.create(lost, upload)
    later = time.time() + stack.settings.result_ttl + 1
    counts = housekeeping.sweep(stack.settings, storage, None, now=later)
    assert counts["expired"] >= 1 and counts["lost"] == 1
    record = client.get(f"/v1/jobs/{lost.id}").json()
    assert record["state"] == "failed" and record["error"]["code"] == "worker_lost"
    assert client.get(f"/v1/jobs/{job['id']}").json()["state"] == "expired"
    gone = client.get(f"/v1/jobs/{job['id']}/result")
    assert gone.status_code == 410 and gone.json()["code"] == "expired"
    assert not list((stack.storage_root / "jobs" / job["id"]).glob("result.*"))
    assert not (stack.storage_root / "jobs" / job["id"] / "view.ply").exists()
    assert client.get(f"/v1/jobs/{job['id']}/view").status_code == 410
    housekeeping.sweep(stack.settings, storage, None, now=later + 3 * stack.settings.result_ttl)
    assert client.get(f"/v1/jobs/{job['id']}").status_code == 404


def test_settings_refuse_a_visibility_timeout_below_the_hard_limit():
    with pytest.raises(ValueError, match="visibility_timeout"):
        Settings(task_time_limit=3600, visibility_timeout=600)
    assert Settings(api_keys="a, b,,c").api_keys == ["a", "b", "c"]


def test_end_to_end_labels_match_ground_truth(client, model_path):
    if model_path is not None:
        pytest.skip(
            "no shipped model (mslcore/weights/mslnet-default.pt): the F1 floor needs a trained model"
        )
    from mslcore.training.synthetic import make_cloud

    cloud = make_cloud(3, n_points=8000)
    job = submit(client, cloud.points)
    job = wait_for_job(client, job["id"])
    assert job["state"] == "succeeded", job
    _, table = read_ply_table(client.get(job["links"]["result_ply"]).content)
    assert len(table) == len(cloud.points)
    predicted = table["sharp"].astype(bool)
    tp = np.sum(predicted & cloud.labels)
    f1 = 2 * tp / max(1, predicted.sum() + cloud.labels.sum())
    assert f1 > 0.5, f"F1 {f1:.3f}"


def test_worker_container_healthcheck(stack, tmp_path):
    import subprocess
    import sys

    from tests.service_fixtures import settings_env

    ok = subprocess.run(
        [sys.executable, "-m", "worker.healthcheck"],
        env=settings_env(stack.settings),
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert ok.returncode == 0, ok.stdout + ok.stderr
    empty = stack.settings.model_copy(update={"data_dir": tmp_path})
    bad = subprocess.run(
        [sys.executable, "-m", "worker.healthcheck"],
        env=settings_env(empty),
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert bad.returncode == 1


def test_readyz_waits_for_the_worker_warm_up(stack, tmp_path):
    """A fresh worker heartbeats ``ready: false`` while its pool process loads the model and runs
    the warm-up detection; /readyz answers 503 ("warming up") until then, 200 after."""
    from tests.conftest import TEST_API_KEY

    settings = stack.settings.model_copy(update={"data_dir": tmp_path / "data", "queue": "warm"})
    api = ApiServer(settings)
    api.start()
    worker = WorkerProcess(settings, tmp_path / "worker.log")
    heartbeat = settings.data_dir / "workers"
    seen_heartbeats, seen_answers = [], []
    try:
        worker.start(wait=False)
        # the checks are shown to key holders only
        with httpx.Client(
            base_url=api.url, timeout=10, headers={"X-API-Key": TEST_API_KEY}
        ) as client:

            def ready():
                for path in heartbeat.glob("*.json") if heartbeat.is_dir() else ():
                    with contextlib.suppress(OSError, ValueError):
                        seen_heartbeats.append(json.loads(path.read_text())["ready"])
                answer = client.get("/readyz")
                seen_answers.append((answer.status_code, answer.json()["checks"]["workers"]))
                return answer.status_code == 200

            wait_until(ready, 120, interval=0.05, what="readiness after the warm-up")
            ready()  # the heartbeat read just before the 200 may predate the one it saw
    finally:
        worker.stop()
        api.stop()
    assert seen_heartbeats[0] is False and seen_heartbeats[-1] is True, seen_heartbeats
    warming = [check for status, check in seen_answers if status == 503 and check["ok"] is False]
    assert any("warming up" in check["detail"] for check in warming), seen_answers
    assert "warmed up in" in (tmp_path / "worker.log").read_text()


_FIRST_JOB_AFTER_WARM_UP = """
import sys, numba
from worker.warmup import warm_up
warm_up()
def compiled():
    return {
        f"{module.__name__}.{name}": len(kernel.signatures)
        for module in list(sys.modules.values())
        if (getattr(module, "__name__", None) or "").startswith("mslcore")
        for name, kernel in list(vars(module).items())
        if isinstance(kernel, numba.core.registry.CPUDispatcher)
    }
before = compiled()
from mslcore.curves import trace_curves
from mslcore.pipeline import detect_file
detection = detect_file(sys.argv[1], sys.argv[2])  # as the worker runs a job with curves=true
trace_curves(detection.points, detection)
print(sorted(name for name, n in compiled().items() if n != before.get(name, 0)))
"""


def test_the_warm_up_compiles_every_kernel_of_the_readmes_first_job(tmp_path):
    """``mslnet serve: ready`` came before the README's first job (examples/part.ply, 12,000
    points, whole) could run without compiling: on a fresh install it took 17-21 s where the
    next took 0.7 s, and the first ``curves=true`` job 13 s. The warm-up ran a 2,000-point
    preview and a 1,000-point-tile detection only: the whole-cloud roughness (a view of the
    neighbourhoods) and the Morton order's crowded-cell check (above 4,096 points) compiled
    on the first job, and curve tracing was never warmed. Run in a fresh process: numba
    loads kernels from its disk cache, but only those the process calls."""
    import subprocess
    import sys

    from tests.service_fixtures import REPO

    run = subprocess.run(
        [sys.executable, "-c", _FIRST_JOB_AFTER_WARM_UP, "examples/part.ply", tmp_path / "o.ply"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip().splitlines()[-1] == "[]", run.stdout


def test_a_pool_process_hands_back_the_heap_its_task_freed():
    """A task's smaller arrays live on the C heap, whose pages outlive them; the tasks hand them
    back after every job and tile (``release_freed_memory``). Freed blocks between blocks still
    held are beyond the reach of ``free``'s own trimming at the heap's top."""
    from worker import processes

    if processes._MALLOC_TRIM is None:
        pytest.skip("the C library has no malloc_trim (not glibc)")

    def resident_mb() -> float:
        with open("/proc/self/statm") as statm:
            return int(statm.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20

    blocks = [np.ones(8192) for _ in range(4000)]  # 64 KiB each: on the heap, 250 MiB
    kept = blocks[::10]
    del blocks
    freed = resident_mb()
    processes.release_freed_memory()
    assert freed - resident_mb() > 100, (freed, resident_mb())
    assert all(block[0] == 1.0 for block in kept)  # what is still held is untouched
