"""The Celery tasks: thin, idempotent, carrying job ids only.

``register_tasks`` binds them to an app with the settings and storage they use; the logic lives in
``worker.runner`` (jobs) and ``worker.callbacks`` (deliveries).
"""

from __future__ import annotations

import logging

from celery import Celery, Task
from celery.exceptions import SoftTimeLimitExceeded, TimeLimitExceeded

from worker import callbacks
from worker.app import (
    CALLBACK_BACKOFF_MAX,
    CALLBACK_MARGIN,
    CALLBACK_TASK,
    DETECT_TASK,
    FINISH_PRIORITY,
    TILE_TASK,
    WORK_PRIORITY,
)
from worker.jobs import JobRecord
from worker.processes import release_freed_memory
from worker.runner import JobRunner, worker_name
from worker.settings import Settings
from worker.states import CallbackState, callback_due
from worker.storage import Storage

log = logging.getLogger("mslnet.worker")


def register_tasks(app: Celery, settings: Settings, storage: Storage) -> JobRunner:
    def notify(job_id: str) -> None:
        app.send_task(CALLBACK_TASK, args=[job_id], queue=settings.queue, priority=FINISH_PRIORITY)

    def enqueue(kind: str, args: list) -> None:
        # a worker sends "detect" only for the assembly of a job whose tiles are all done
        task, priority = {
            "detect": (DETECT_TASK, FINISH_PRIORITY),
            "tile": (TILE_TASK, WORK_PRIORITY),
        }[kind]
        app.send_task(task, args=args, queue=settings.queue, priority=priority)

    runner = JobRunner(
        settings,
        storage,
        notify=notify,
        timeout_errors=(SoftTimeLimitExceeded,),
        enqueue=enqueue,
    )

    class DetectTask(Task):
        def on_failure(self, exc, task_id, args, kwargs, einfo):
            # the hard time limit: Celery's main process killed the pool process running it
            if isinstance(exc, TimeLimitExceeded) and args:
                runner.timed_out(args[0], tile=int(args[1]) if len(args) > 1 else None)

    @app.task(name=DETECT_TASK, base=DetectTask, acks_late=True, reject_on_worker_lost=True)
    def detect_job(job_id: str) -> None:
        try:
            runner.run(job_id, worker_name())
        finally:
            release_freed_memory()

    @app.task(
        name=TILE_TASK, base=DetectTask, bind=True, acks_late=True, reject_on_worker_lost=True
    )
    def tile_job(self, job_id: str, tile: int) -> None:
        try:
            runner.tiled.run_tile(job_id, int(tile), self.request.hostname or worker_name())
        finally:
            release_freed_memory()

    # httpx's timeout bounds each read, not the whole answer: a host that trickles its headers
    # a byte at a time would hold the pool process (and the jobs queued behind it) for the
    # jobs' time limit. One attempt gets ``callback_timeout`` plus a margin, then counts as failed.
    attempt_limit = settings.callback_timeout + CALLBACK_MARGIN

    @app.task(
        name=CALLBACK_TASK,
        bind=True,
        acks_late=True,
        priority=FINISH_PRIORITY,  # its retries too
        max_retries=settings.callback_retries,
        soft_time_limit=attempt_limit,
        time_limit=attempt_limit + CALLBACK_MARGIN,
    )
    def deliver_callback(self, job_id: str) -> None:
        record = storage.read(job_id)
        # a callback delivered (or failed for good) is not sent again by a second message of
        # it: a worker whose broker connection drops mid-task (a Redis restart) gives back the
        # messages it holds unacknowledged, this one's included, and the receiver got two POSTs
        if record is None or not record.callback_url or not callback_due(record.callback_state):
            return
        try:
            try:
                callbacks.deliver(record, settings)
            except SoftTimeLimitExceeded:
                raise callbacks.DeliveryError(
                    f"no complete answer within {attempt_limit:g} s"
                ) from None
        except callbacks.DeliveryError as exc:
            attempt = self.request.retries + 1
            if exc.permanent or self.request.retries >= settings.callback_retries:
                tries = f"{attempt} attempt{'s' if attempt > 1 else ''}"
                _set_callback_state(storage, job_id, f"{CallbackState.FAILED} after {tries}: {exc}")
                return
            _set_callback_state(
                storage, job_id, f"{CallbackState.RETRYING} (attempt {attempt}: {exc})"
            )
            countdown = min(2.0**self.request.retries, CALLBACK_BACKOFF_MAX)
            raise self.retry(countdown=countdown, exc=exc) from exc
        _set_callback_state(storage, job_id, CallbackState.DELIVERED)

    return runner


def _set_callback_state(storage: Storage, job_id: str, state: str) -> None:
    def change(record: JobRecord) -> JobRecord:
        record.callback_state = state[:300]
        return record

    storage.update(job_id, change)
