"""What a worker says of itself and runs with: one whose warm-up failed is not ready, and
``/readyz`` says why; one whose model file goes or changes after it started keeps the model it
started with (a real Redis, worker process and API)."""

from __future__ import annotations

import shutil
from pathlib import Path

import httpx

from tests.service_fixtures import (
    ApiServer,
    WorkerProcess,
    cube_points,
    redis_settings,
    running,
    submit,
    wait_for_job,
    wait_until,
)
from worker.storage import LocalStorage


def test_a_worker_whose_warm_up_fails_is_not_ready_and_readyz_says_why(tmp_path, model_path):
    """``MSLNET_DEVICE=meta``: torch takes the device and loads the model on it, so the worker
    starts (``model_refusal`` asks only that), but its warm-up's detection refuses it. The
    failure was logged and counted as a warm-up done: the worker said ready and ``/readyz``
    200 while every job would fail ``internal``."""
    redis, settings = redis_settings(
        tmp_path, model_path=model_path, device="meta", heartbeat_interval=0.5
    )
    worker, api = WorkerProcess(settings, tmp_path / "worker.log"), ApiServer(settings)
    storage = LocalStorage(settings.data_dir)
    try:
        worker.start(wait=False)

        def settled():  # its heartbeat once its pool process has warmed up, or failed to
            assert worker.process.poll() is None, worker.log_tail()
            for beat in storage.live_workers(5.0):
                if beat.get("pid") == worker.process.pid and (
                    beat.get("ready") or beat.get("warm_up_failed")
                ):
                    return beat
            return None

        beat = wait_until(settled, 120, interval=0.2, what="the worker's warm-up to end")
        assert beat["ready"] is False, beat
        assert beat["warm_up_failed"].startswith("ValueError: device must be"), beat
        api.start()
        answer = httpx.get(f"{api.url}/readyz", timeout=30)
        assert answer.status_code == 503, answer.text
        detail = answer.json()["detail"]
        assert "workers: 0 ready, 1 failed its warm-up (ValueError: device must be" in detail
        assert "\n" not in detail
    finally:
        api.stop()
        worker.stop()
        redis.stop()


def test_a_model_file_removed_or_replaced_after_the_worker_started_changes_nothing(
    tmp_path, model_path
):
    """Each pool process loaded the model from its file when it started: one started after the
    file was removed (the worker recycles its processes: ``MSLNET_MAX_TASKS_PER_CHILD``,
    ``MSLNET_MAX_MEMORY_PER_CHILD``) failed every job ``internal`` ("model file not found"),
    and one started after it was replaced would have run another model beside the first.
    The worker keeps the checkpoint it started with, and answers alike."""
    from mslcore.model import DEFAULT_MODEL

    model = tmp_path / "model.pt"
    shutil.copyfile(model_path or DEFAULT_MODEL, model)
    redis, settings = redis_settings(
        tmp_path, model_path=str(model), max_tasks_per_child=1, heartbeat_interval=0.5
    )
    points = cube_points(3_000, seed=8)
    with running(
        ApiServer(settings), [WorkerProcess(settings, tmp_path / "worker.log")], [redis]
    ) as client:
        first = wait_for_job(client, submit(client, points), timeout=120)
        assert first["state"] == "succeeded", first
        model.unlink()  # the next job runs in a pool process started after this
        gone = wait_for_job(client, submit(client, points), timeout=120)
        Path(model).write_bytes(b"a half-copied checkpoint")
        replaced = wait_for_job(client, submit(client, points), timeout=120)
    for job in (gone, replaced):
        assert job["state"] == "succeeded", job
        assert job["n_sharp"] == first["n_sharp"], job
