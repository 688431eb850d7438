"""The API's periodic sweep: the job records are the truth, and the sweep makes the rest agree.

- A finished job past its TTL expires (files deleted, record kept one more TTL), then is purged.
- A ``running`` job whose worker went silent (a killed worker, a machine gone) is queued again
  while it has attempts left, else failed (``worker_lost``, or ``timeout`` past the hard limit);
  a job failed so (its assembler, or its planner, gone) loses its work files at once.
- A ``queued`` job whose message the broker no longer holds (Redis restarted without persistence
  or flushed, an API killed between recording and queueing) is queued again, and so is the
  assembly of a job whose tiles are all done (``lifecycle.awaits_assembly``: no worker of it to
  go silent; its task may wait behind other jobs as long as they take).
- The same for each tile of a job split into tiles (``worker.tiled``): a silent tile, or one
  whose message is gone, is queued again.
- A finished job's callback still due (``pending``, ``retrying ...``) whose message the broker no
  longer holds (the broker down when the job ended, or restarted empty since) is queued again,
  once it ended ``MSLNET_STALE_AFTER`` ago: the process that ends a job queues its callback
  just after writing the record, so a younger one may still be on its way.
- What a killed process left with no record to name it goes: an upload half-received an hour
  ago, a job folder a DELETE renamed away and had not deleted yet (``Storage.drop_trash``), the
  heartbeat of a worker not heard of for ``HEARTBEAT_TTL`` (``Storage.prune_heartbeats``), the
  files an API stored an hour ago for a job it was killed before recording
  (``Storage.drop_unrecorded``: an upload on its way to an S3 store).

Every change goes through ``worker.lifecycle`` under the record's lock, so a job that finished
while the sweep looked is left as it finished. Work is proportional to the unfinished and due
jobs (the job index), never to the history.
"""

from __future__ import annotations

import contextlib
import logging
import os
import time

from worker import lifecycle
from worker.client import BrokerUnavailable, QueueClient, callback_key
from worker.index import IndexRow
from worker.jobs import index_row
from worker.settings import Settings
from worker.states import JobState, TileState
from worker.storage import HEARTBEAT_TTL, UNRECORDED_ROW_AGE, Storage
from worker.tiled import drop_work

log = logging.getLogger("mslnet.service")
#: seconds an upload may sit half-written before it counts as abandoned by a crash
ABANDONED_UPLOAD_AGE = 3600.0


def sweep(
    settings: Settings,
    storage: Storage,
    queue: QueueClient | None,
    now: float | None = None,
) -> dict[str, int]:
    """One pass; returns how many jobs were expired, purged, requeued and ended as lost, and
    how many callbacks were queued again.

    Without ``queue`` nothing is published: recovered jobs wait ``queued`` for the next sweep
    that has one.
    """
    now = time.time() if now is None else now
    counts = {"expired": 0, "purged": 0, "requeued": 0, "lost": 0, "callbacks": 0}
    expire_ids, purge_ids = storage.index.due(now, settings.result_ttl)
    for job_id in expire_ids:
        record = storage.update(
            job_id,
            lambda r: lifecycle.expire(r) if now > (r.expires_at or now) else None,
        )
        if record is not None and record.state == JobState.EXPIRED:
            storage.delete_files(job_id)
            counts["expired"] += 1
    for job_id in purge_ids:
        record = storage.read(job_id)
        if record is None or (
            record.state == JobState.EXPIRED
            and now > (record.expires_at or now) + settings.result_ttl
        ):
            storage.delete(job_id)
            counts["purged"] += 1
    rows, callbacks = storage.index.unfinished(), storage.index.callbacks_due()
    # what the broker holds is read before the records, so a job taken meanwhile reads running
    # (and a callback delivered meanwhile reads delivered)
    held = queue.held_jobs() if queue is not None and (rows or callbacks) else None
    _recover(settings, storage, queue, held, now, rows, counts)
    _recover_callbacks(settings, storage, queue, held, now, callbacks, counts)
    for entry in os.scandir(storage.uploads_dir):
        with contextlib.suppress(FileNotFoundError):
            if now - entry.stat().st_mtime > ABANDONED_UPLOAD_AGE:
                os.unlink(entry.path)
    storage.prune_keys(2 * settings.result_ttl)
    storage.drop_trash()
    storage.prune_heartbeats(now - HEARTBEAT_TTL)
    storage.drop_unrecorded(now - ABANDONED_UPLOAD_AGE)
    if any(counts.values()):
        log.info("housekeeping: %s", counts)
    return counts


def _recover(
    settings: Settings,
    storage: Storage,
    queue: QueueClient | None,
    held: set[str] | None,
    now: float,
    rows: list[IndexRow],
    counts: dict[str, int],
) -> None:
    for row in rows:
        record = storage.read(row.id)
        if record is None:
            if now - row.created_at > UNRECORDED_ROW_AGE:  # else being made (``create``)
                storage.index.remove(row.id)
            continue
        if index_row(record) != row:  # a process was killed between the record and its row
            storage.index.put(index_row(record))
        if (
            record.state == JobState.RUNNING
            and record.stage == "tiles"
            and record.tiles is not None
        ):
            _recover_tiles(settings, storage, queue, held, now, record, counts)
            continue
        publish = False
        if lifecycle.silent(record, now, settings):
            record = storage.update(
                row.id, lambda r: lifecycle.recover(r, now=now, settings=settings)
            )
            if record is not None and record.finished:
                counts["lost"] += 1
                drop_work(storage, record.id)  # a tiled job's, or a planner's killed mid-plan
            publish = record is not None and record.state == JobState.QUEUED
        elif held is not None and record.id not in held:
            if record.state == JobState.QUEUED:
                publish = now - record.created_at > settings.stale_after
            elif lifecycle.awaits_assembly(record):  # since its last tile was done
                publish = now - (record.heartbeat_at or now) > settings.stale_after
        if publish and queue is not None:
            tiles = record.tiles
            assembly = tiles is not None and tiles.done == tiles.total  # what is left of it
            try:  # a duplicate delivery is harmless: runs are idempotent
                (queue.submit_assembly if assembly else queue.submit)(record.id)
            except BrokerUnavailable as exc:
                log.warning("could not requeue job %s: %s", record.id, exc)
                continue
            counts["requeued"] += 1


def _recover_tiles(
    settings: Settings,
    storage: Storage,
    queue: QueueClient | None,
    held: set[str] | None,
    now: float,
    record,
    counts: dict[str, int],
) -> None:
    """A tiled job's tiles: a silent one is queued again, and so is a queued one whose message
    the broker no longer holds (the planner killed while queueing them, a flushed Redis)."""
    record = (
        storage.update(record.id, lambda r: lifecycle.recover_tiles(r, now=now, settings=settings))
        or record
    )
    if record.finished or record.tiles is None or queue is None:
        return
    for t, run in enumerate(record.tiles.runs):
        if run.state != TileState.QUEUED:
            continue
        missing = held is not None and f"{record.id}:{t}" not in held
        if run.queued_at == now or (
            missing and now - (run.queued_at or now) > settings.stale_after
        ):
            try:
                queue.submit_tile(record.id, t)
            except BrokerUnavailable as exc:
                log.warning("could not requeue tile %d of job %s: %s", t, record.id, exc)
                return
            counts["requeued"] += 1


def _recover_callbacks(
    settings: Settings,
    storage: Storage,
    queue: QueueClient | None,
    held: set[str] | None,
    now: float,
    job_ids: list[str],
    counts: dict[str, int],
) -> None:
    """Each due callback whose message the broker does not hold is queued again (see the
    module docstring). Only a message really gone is queued again, so a second delivery stays
    as rare as a delivery cut short (receivers get each callback at least once)."""
    if queue is None or held is None:
        return
    for job_id in job_ids:
        record = storage.read(job_id)
        if record is None:
            storage.index.remove(job_id)
            continue
        row = index_row(record)
        if not row.callback_due:  # a process was killed between the record and its row
            storage.index.put(row)
            continue
        if (
            callback_key(job_id) in held
            or now - (record.finished_at or now) <= settings.stale_after
        ):
            continue
        try:
            queue.submit_callback(job_id)
        except BrokerUnavailable as exc:
            log.warning("could not requeue the callback of job %s: %s", job_id, exc)
            return
        counts["callbacks"] += 1
