"""What a worker says of itself: one whose warm-up failed is not ready, and ``/readyz`` says
why (a real Redis, worker process and API)."""

from __future__ import annotations

import httpx

from tests.service_fixtures import ApiServer, WorkerProcess, redis_settings, wait_until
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
