"""Faults with real processes: a worker process killed mid-job, Redis restarted under the API."""

from __future__ import annotations

import os
import signal
import time

from tests.service_fixtures import cube_points, ply_bytes, wait_for_job, wait_until
from worker.storage import LocalStorage


def submit(client, points):
    response = client.post("/v1/jobs", files={"file": ("cloud.ply", ply_bytes(points))})
    assert response.status_code == 202, response.text
    return response.json()["id"]


def running_pid(storage: LocalStorage, job_id: str, not_pid: int | None = None) -> int:
    def pid():
        record = storage.read(job_id)
        if (
            record
            and record.state == "running"
            and record.stage not in (None, "read")
            and record.worker
        ):
            value = int(record.worker.rpartition(":")[2])
            return value if value != not_pid else None
        return None

    return wait_until(pid, 60, what=f"job {job_id} to run")


def test_worker_process_killed_mid_job_is_redelivered_then_given_up(client, stack):
    storage = LocalStorage(stack.settings.data_dir)
    job_id = submit(client, cube_points(60_000, seed=20))
    first = running_pid(storage, job_id)
    os.kill(first, signal.SIGKILL)
    # redelivered to a fresh worker process (acks_late + reject_on_worker_lost), which finishes it
    job = wait_for_job(client, job_id, timeout=90)
    assert job["state"] == "succeeded", job
    assert job["attempts"] == 2 and job["n_points"] == 60_000

    # a job that kills its worker every time ends failed with a reason (MSLNET_MAX_ATTEMPTS = 2)
    job_id = submit(client, cube_points(60_000, seed=21))
    pid = running_pid(storage, job_id)
    os.kill(pid, signal.SIGKILL)
    pid = running_pid(storage, job_id, not_pid=pid)
    os.kill(pid, signal.SIGKILL)
    job = wait_for_job(client, job_id, timeout=90)
    assert job["state"] == "failed" and job["error"]["code"] == "worker_lost", job
    assert "giving up" in job["error"]["message"]
    assert stack.worker.process.poll() is None  # the worker itself stayed up


def test_redis_restart_makes_the_api_not_ready_then_it_recovers(client, stack):
    assert client.get("/readyz").status_code == 200
    stack.redis.stop()
    try:
        ready = client.get("/readyz")
        assert ready.status_code == 503 and ready.json()["checks"]["broker"]["ok"] is False
        assert ready.json()["code"] == "not_ready"
        start = time.monotonic()
        refused = client.post("/v1/jobs", files={"file": ("c.ply", ply_bytes(cube_points(500)))})
        assert refused.status_code == 503 and refused.headers["retry-after"]
        assert refused.json()["code"] == "queue_unavailable"
        assert time.monotonic() - start < 10, "publishing must give up quickly while Redis is down"
        assert client.get("/healthz").status_code == 200
    finally:
        stack.redis.start()
    wait_until(lambda: client.get("/readyz").status_code == 200, 30, interval=0.3, what="readiness")
    job_id = submit(client, cube_points(900, seed=22))
    assert wait_for_job(client, job_id, timeout=90)["state"] == "succeeded"
