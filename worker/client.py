"""What the API process needs from the queue: submit by task name, check the broker. No torch.

The API never imports the task code; it sends ``mslnet.detect`` with the job id by name, with a
bounded publish (``.delay()`` would block while the broker is down: DESIGN.md §6).

What goes back to HTTP clients (the ``BrokerUnavailable`` message, ``broker_ok``'s detail) never
names the broker's address; the exception behind it goes to this process's log.
"""

from __future__ import annotations

import logging
import threading

from worker.app import CALLBACK_TASK, DETECT_TASK, create_celery
from worker.settings import Settings

log = logging.getLogger("mslnet.queue")


class BrokerUnavailable(RuntimeError):
    """The broker could not be reached within ``MSLNET_PUBLISH_TIMEOUT``."""


class QueueClient:
    """Submits jobs to the worker queue and reports whether the broker answers."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self._app = None
        self._lock = threading.Lock()

    @property
    def app(self):
        with self._lock:
            if self._app is None:
                self._app = create_celery(self.settings)
            return self._app

    def _send(self, task: str, job_id: str, countdown: float | None = None) -> None:
        try:
            self.app.send_task(
                task,
                args=[job_id],
                queue=self.settings.queue,
                countdown=countdown,
                retry=True,
                retry_policy={
                    "max_retries": 2,
                    "interval_start": 0.0,
                    "interval_step": 0.3,
                    "interval_max": 0.5,
                },
            )
        except Exception as exc:  # kombu raises OperationalError, redis-py its own errors
            log.warning("sending %s for job %s failed: %s", task, job_id, exc)
            raise BrokerUnavailable("the job queue is unreachable; retry in a few seconds") from exc

    def submit(self, job_id: str) -> None:
        """Queue the detection of a job whose record and input are already in storage."""
        self._send(DETECT_TASK, job_id)

    def submit_callback(self, job_id: str, countdown: float | None = None) -> None:
        self._send(CALLBACK_TASK, job_id, countdown)

    def broker_ok(self) -> tuple[bool, str]:
        """(reachable, detail) within about one second; the detail names no address."""
        url = self.settings.require_broker()
        try:
            if url.startswith(("redis://", "rediss://", "redis+socket://", "unix://")):
                import redis

                client = redis.Redis.from_url(
                    url.replace("redis+socket://", "unix://"),
                    socket_connect_timeout=1.0,
                    socket_timeout=1.0,
                )
                try:
                    client.ping()
                finally:
                    client.close()
            else:
                with self.app.connection_for_write() as connection:
                    connection.ensure_connection(max_retries=1, timeout=1.0)
        except Exception as exc:
            log.warning("the broker does not answer: %s", exc)
            return False, f"the broker does not answer ({type(exc).__name__})"
        return True, "ok"
