"""Periodic sweeps of storage by the API: expiry (TTL), stale running jobs, leftovers."""

from __future__ import annotations

import contextlib
import logging
import os
import time
from collections.abc import Callable

from worker.jobs import JobError, JobRecord, LocalStorage
from worker.settings import Settings

log = logging.getLogger("mslnet.service")


def sweep(
    settings: Settings,
    storage: LocalStorage,
    now: float | None = None,
    requeue: Callable[[str], None] | None = None,
) -> dict[str, int]:
    """One pass; returns how many jobs were expired, purged, requeued and marked lost.

    A ``running`` job whose heartbeat is older than ``stale_after`` lost its worker (a machine or
    container gone with its whole worker; a lost pool process is redelivered by Celery itself):
    it is queued again through ``requeue`` while it has attempts left, else marked failed.
    """
    now = time.time() if now is None else now
    counts = {"expired": 0, "purged": 0, "requeued": 0, "lost": 0}
    for record in storage.list():
        if record.state == "expired":
            if now > (record.expires_at or now) + settings.result_ttl:
                storage.delete(record.id)
                counts["purged"] += 1
        elif record.finished and record.expires_at is not None and now > record.expires_at:
            storage.delete_files(record.id)
            storage.update(record.id, _expire)
            counts["expired"] += 1
        elif (
            record.state == "running"
            and now - (record.heartbeat_at or record.started_at or now) > settings.stale_after
        ):
            if storage.update(record.id, lambda r: _lose(r, now, settings)) is not None:
                counts["lost"] += 1
    for entry in os.scandir(storage.uploads_dir):  # uploads abandoned mid-stream by a crash
        with contextlib.suppress(FileNotFoundError):
            if now - entry.stat().st_mtime > 3600:
                os.unlink(entry.path)
    storage.prune_keys(2 * settings.result_ttl)
    if any(counts.values()):
        log.info("housekeeping: %s", counts)
    return counts


def _expire(record: JobRecord) -> JobRecord | None:
    if not record.finished or record.state == "expired":
        return None
    record.state, record.results = "expired", []
    return record


def _recover(job_id: str, settings: Settings, storage: LocalStorage, now: float, requeue) -> str:
    def requeued(record: JobRecord) -> JobRecord | None:
        if record.state != "running" or now - (record.heartbeat_at or now) <= settings.stale_after:
            return None
        if requeue is None or record.attempts >= settings.max_attempts:
            return _lose(record, now, settings)
        record.state, record.stage, record.progress = "queued", None, 0.0
        return record

    record = storage.update(job_id, requeued)
    if record is None or record.state != "queued":
        return "lost"
    try:
        requeue(job_id)
    except Exception as exc:
        log.warning("could not requeue job %s: %s", job_id, exc)
        storage.update(job_id, lambda r: _lose(r, now, settings) if r.state == "queued" else None)
        return "lost"
    return "requeued"


def _lose(record: JobRecord, now: float, settings: Settings) -> JobRecord | None:
    record.state = "failed"
    record.error = JobError(
        code="worker_lost",
        message=f"the worker running this job ({record.worker}) "
        f"stopped answering for over {settings.stale_after:g} s",
    )
    record.finished_at, record.expires_at = now, now + settings.result_ttl
    return record
