"""Job storage across machines that share nothing but Redis and an object store.

With ``MSLNET_STORAGE_URL=s3://bucket/prefix`` the API and every worker keep:

- the job files (uploads, results, a tiled job's work files) in the object store under
  ``jobs/<id>/``, through ``worker.blobs``; each process reads and writes local copies under its
  own ``MSLNET_DATA_DIR`` (``local``, ``fetch``, ``share``), and a tile reads only the blocks of
  the tiled cloud it needs (``array``: range requests);
- the small mutable state in Redis (the broker's server, its database given by
  ``MSLNET_BROKER_URL``): each job record as JSON, changed in a WATCH/MULTI transaction (the
  record lock of the local layout), with the index rows in the same transaction, so record and
  index never disagree; idempotency keys, cancel flags and worker heartbeats as expiring keys.

Redis then holds the records, so it must persist (AOF, as any production Redis); the files are
in the store. The interface is ``LocalStorage``'s, so the runner, the API and the sweep do not
know which one they use.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import shutil
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

import numpy as np

from worker.blobs import BlobFile, BlobNotFound, Blobs
from worker.index import (
    RESERVATION_TTL,
    IndexRow,
    Page,
    PageKey,
    dead_reservations,
    reservation_token,
)
from worker.jobs import JobRecord, index_row, valid_job_id
from worker.states import EXPIRABLE_STATES, JobState
from worker.storage import HEARTBEAT_TTL, Storage

#: seconds an Idempotency-Key's binding lives in Redis
KEY_TTL = 2 * 86_400
#: seconds a request waits for the maker of the job a key names to record it before it takes
#: the key over (the maker stores the upload first: up to ``MSLNET_MAX_UPLOAD_BYTES``)
KEY_MAKER_WAIT = 30.0

_RESERVE = """
redis.call('ZREMRANGEBYSCORE', KEYS[1], '-inf', ARGV[1])
local n = redis.call('ZCARD', KEYS[1]) + redis.call('ZCARD', KEYS[2])
if n >= tonumber(ARGV[2]) then return 0 end
redis.call('ZADD', KEYS[1], ARGV[3], ARGV[4])
return 1
"""


class RedisIndex:
    """``worker.index.JobIndex``'s questions, answered from sorted sets (score: creation time):
    every job, per owner, per state, per owner and state; finish and expiry times; the jobs whose
    callback is due (``idx:callbacks``, by finish time); the reservations of the queue's
    admission. A row written by an earlier version (no ``callback_due``) reads as not due."""

    def __init__(self, client, prefix: str) -> None:
        self.client, self.p = client, prefix
        self.created = False
        self._reserve = client.register_script(_RESERVE)

    def _sets(self, row: IndexRow) -> list[str]:
        owner = row.owner or "-"
        return [
            f"{self.p}idx:all",
            f"{self.p}idx:o:{owner}",
            f"{self.p}idx:s:{row.state}",
            f"{self.p}idx:os:{owner}:{row.state}",
        ]

    def stage(self, pipe, old: IndexRow | None, new: IndexRow | None) -> None:
        """Queue on ``pipe`` (in its MULTI) the changes from row ``old`` to row ``new``."""
        job_id = (new or old).id
        if old is not None:
            for key in self._sets(old):
                pipe.zrem(key, job_id)
            pipe.zrem(f"{self.p}idx:finished", job_id)
            pipe.zrem(f"{self.p}idx:expires", job_id)
            pipe.zrem(f"{self.p}idx:callbacks", job_id)
            pipe.delete(f"{self.p}row:{job_id}")
        if new is not None:
            for key in self._sets(new):
                pipe.zadd(key, {job_id: new.created_at})
            if new.finished_at is not None:
                pipe.zadd(f"{self.p}idx:finished", {job_id: new.finished_at})
            if new.expires_at is not None:
                pipe.zadd(f"{self.p}idx:expires", {job_id: new.expires_at})
            if new.callback_due:
                pipe.zadd(f"{self.p}idx:callbacks", {job_id: new.finished_at or new.created_at})
            pipe.set(f"{self.p}row:{job_id}", json.dumps(list(new)))

    def row(self, job_id: str) -> IndexRow | None:
        raw = self.client.get(f"{self.p}row:{job_id}")
        return None if raw is None else IndexRow(*json.loads(raw))

    def put(self, row: IndexRow, *, reservation: str | None = None) -> None:
        old = self.row(row.id)
        with self.client.pipeline() as pipe:
            self.stage(pipe, old, row)
            if reservation is not None:
                pipe.zrem(f"{self.p}reservations", reservation)
            pipe.execute()

    def remove(self, job_id: str) -> None:
        old = self.row(job_id)
        if old is not None:
            with self.client.pipeline() as pipe:
                self.stage(pipe, old, None)
                pipe.execute()

    def rebuild(self, rows: Iterable[IndexRow]) -> None:
        for row in rows:
            self.put(row)

    def page(
        self,
        *,
        owner: str | None,
        every_owner: bool,
        state: str | None,
        limit: int,
        after: PageKey | None = None,
    ) -> Page:
        """``JobIndex.page`` from the matching sorted set, whose reverse order (score, then
        member, descending) is ``PageKey``'s. After a key: the jobs of the key's score below its
        id, then the first ones of lower scores, read in one MULTI with the count."""
        o = owner or "-"
        if every_owner:
            key = f"{self.p}idx:s:{state}" if state else f"{self.p}idx:all"
        else:
            key = f"{self.p}idx:os:{o}:{state}" if state else f"{self.p}idx:o:{o}"
        with self.client.pipeline() as pipe:
            pipe.zcard(key)
            if after is None:
                pipe.zrevrange(key, 0, limit, withscores=True)
            else:
                score = after.created_at
                pipe.zrevrangebyscore(key, score, score, withscores=True)
                pipe.zrevrangebyscore(
                    key, f"({score!r}", "-inf", start=0, num=limit + 1, withscores=True
                )
            total, *found = pipe.execute()
        keys = [PageKey(score, member.decode()) for part in found for member, score in part]
        if after is not None:
            keys = [k for k in keys if k < after]
        return Page(
            [k.id for k in keys[:limit]], keys[limit - 1] if len(keys) > limit else None, int(total)
        )

    def counts(self) -> dict[str, int]:
        with self.client.pipeline(transaction=False) as pipe:
            for state in JobState:
                pipe.zcard(f"{self.p}idx:s:{state}")
            return {s: int(n) for s, n in zip(JobState, pipe.execute(), strict=True) if n}

    def _rows(self, ids) -> list[IndexRow]:
        if not ids:
            return []
        raws = self.client.mget([f"{self.p}row:{i.decode()}" for i in ids])
        return [IndexRow(*json.loads(r)) for r in raws if r is not None]

    def unfinished(self) -> list[IndexRow]:
        ids = self.client.zrange(f"{self.p}idx:s:queued", 0, -1)
        ids += self.client.zrange(f"{self.p}idx:s:running", 0, -1)
        return sorted(self._rows(ids), key=lambda r: r.created_at)

    def due(self, now: float, purge_after: float) -> tuple[list[str], list[str]]:
        rows = self._rows(self.client.zrangebyscore(f"{self.p}idx:expires", "-inf", now))
        expire = [r.id for r in rows if r.state in EXPIRABLE_STATES]
        purge = [
            r.id for r in rows if r.state == JobState.EXPIRED and r.expires_at < now - purge_after
        ]
        return expire, purge

    def callbacks_due(self) -> list[str]:
        return [i.decode() for i in self.client.zrange(f"{self.p}idx:callbacks", 0, -1)]

    def finished_since(self, since: float) -> list[str]:
        rows = self._rows(self.client.zrangebyscore(f"{self.p}idx:finished", since, "+inf"))
        return [r.id for r in rows if r.state != JobState.EXPIRED]

    def reserve(self, limit: int, now: float | None = None) -> str | None:
        now = time.time() if now is None else now
        token = reservation_token()
        held = [t.decode() for t in self.client.zrange(f"{self.p}reservations", 0, -1)]
        if gone := dead_reservations(held):
            self.client.zrem(f"{self.p}reservations", *gone)
        keys = [f"{self.p}reservations", f"{self.p}idx:s:queued"]
        taken = self._reserve(keys=keys, args=[now - RESERVATION_TTL, limit, now, token])
        return token if taken else None

    def release(self, token: str) -> None:
        self.client.zrem(f"{self.p}reservations", token)


def _binding(raw: bytes) -> tuple[str, str, str]:
    """An Idempotency-Key's binding: (job id, fingerprint, its maker while it records the job,
    else "")."""
    job_id, fingerprint, maker, *_ = (*raw.decode().split("\n"), "", "")
    return job_id, fingerprint, maker


class RangeArray:
    """A ``.npy`` blob of rows read one block of rows at a time (``blocks``: (m + 1,) row
    offsets, a tiled cloud's tiles), on demand and kept for this array's life: ``a[ids]``
    fetches just the blocks ``ids`` fall in."""

    def __init__(self, blobs: Blobs, key: str, blocks: np.ndarray) -> None:
        head = io.BytesIO(blobs.read_range(key, 0, 4096))
        version = np.lib.format.read_magic(head)
        read_header = (
            np.lib.format.read_array_header_1_0
            if version == (1, 0)
            else np.lib.format.read_array_header_2_0
        )
        shape, _, dtype = read_header(head)
        self.blobs, self.key, self.offset = blobs, key, head.tell()
        self.shape, self.dtype, self.blocks = shape, dtype, np.asarray(blocks)
        self._row_bytes = int(np.prod(shape[1:])) * dtype.itemsize
        self._cache: dict[int, np.ndarray] = {}

    def __len__(self) -> int:
        return self.shape[0]

    def _block(self, b: int) -> np.ndarray:
        if b not in self._cache:
            start, stop = int(self.blocks[b]), int(self.blocks[b + 1])
            data = self.blobs.read_range(
                self.key, self.offset + start * self._row_bytes, (stop - start) * self._row_bytes
            )
            self._cache[b] = np.frombuffer(data, dtype=self.dtype).reshape(-1, *self.shape[1:])
        return self._cache[b]

    def __getitem__(self, ids) -> np.ndarray:
        ids = np.asarray(ids, dtype=np.int64)
        which = np.searchsorted(self.blocks, ids, side="right") - 1
        out = np.empty((len(ids), *self.shape[1:]), dtype=self.dtype)
        for b in np.unique(which):
            chosen = which == b
            out[chosen] = self._block(int(b))[ids[chosen] - self.blocks[b]]
        return out


class SharedStorage(Storage):
    """Records in Redis, files in ``blobs``, local copies under ``scratch`` (see the module
    docstring)."""

    def __init__(self, redis_url: str, blobs: Blobs, scratch: Path | str, namespace: str) -> None:
        import redis

        self.root = Path(scratch)
        self.uploads_dir = self.root / "uploads"
        self.uploads_dir.mkdir(parents=True, exist_ok=True)
        self.blobs = blobs
        self.client = redis.Redis.from_url(redis_url, socket_connect_timeout=5, socket_timeout=30)
        self.p = f"mslnet:{hashlib.sha256(namespace.encode()).hexdigest()[:12]}:"
        self.index = RedisIndex(self.client, self.p)

    # -- records -------------------------------------------------------------------------------
    def _job_key(self, job_id: str) -> str:
        return f"{self.p}job:{job_id}"

    def _making(self, job_id: str) -> None:
        """Note that the files of ``job_id`` are being stored before its record is written
        (which drops the note, in its transaction): an API killed in between (the upload, up
        to ``MSLNET_MAX_UPLOAD_BYTES``, still on its way to the store) left files that no
        record names, which the sweep deletes (``drop_unrecorded``)."""
        self.client.zadd(f"{self.p}making", {job_id: time.time()})

    def drop_unrecorded(self, before: float) -> None:
        """Delete the files of the jobs whose making began before ``before`` and that have no
        record (``_making``)."""
        for raw in self.client.zrangebyscore(f"{self.p}making", "-inf", before):
            job_id = raw.decode()
            if valid_job_id(job_id) and self.read(job_id) is None:
                self.blobs.delete_prefix(self.key(job_id, ""))
            self.client.zrem(f"{self.p}making", job_id)

    def create(self, record: JobRecord, input_file: Path, reservation: str | None = None) -> None:
        self._making(record.id)
        self.blobs.put_file(self.input_key(record), input_file)
        input_file.unlink(missing_ok=True)
        with self.client.pipeline() as pipe:
            pipe.set(self._job_key(record.id), record.model_dump_json(), nx=True)
            self.index.stage(pipe, None, index_row(record))
            if reservation is not None:
                pipe.zrem(f"{self.p}reservations", reservation)
            pipe.zrem(f"{self.p}making", record.id)
            pipe.execute()

    def read(self, job_id: str) -> JobRecord | None:
        if not valid_job_id(job_id):
            return None
        raw = self.client.get(self._job_key(job_id))
        return None if raw is None else JobRecord.model_validate_json(raw)

    def update(
        self, job_id: str, change: Callable[[JobRecord], JobRecord | None]
    ) -> JobRecord | None:
        """Read, change and write a record in one optimistic transaction (retried when another
        process changed it meanwhile); ``change`` returns None to leave it."""
        from redis.exceptions import WatchError

        key = self._job_key(job_id)
        with self.client.pipeline() as pipe:
            while True:
                try:
                    pipe.watch(key)
                    raw = pipe.get(key)
                    if raw is None:
                        return None
                    record = JobRecord.model_validate_json(raw)
                    changed = change(record.model_copy(deep=True))
                    if changed is None:
                        pipe.unwatch()
                        return record
                    pipe.multi()
                    pipe.set(key, changed.model_dump_json())
                    if index_row(changed) != index_row(record):
                        self.index.stage(pipe, index_row(record), index_row(changed))
                    pipe.execute()
                    return changed
                except WatchError:
                    continue

    def read_many(self, job_ids: list[str]) -> list[JobRecord]:
        if not job_ids:
            return []
        raws = self.client.mget([self._job_key(i) for i in job_ids])
        return [JobRecord.model_validate_json(r) for r in raws if r is not None]

    def scan(self) -> Iterator[JobRecord]:
        for key in self.client.scan_iter(match=f"{self.p}job:*", count=500):
            raw = self.client.get(key)
            if raw is not None:
                yield JobRecord.model_validate_json(raw)

    def delete(self, job_id: str) -> bool:
        """Remove a job: its files first, then its record. A process killed in between leaves
        the record, so the DELETE asked again or the job's expiry ends it; the other way round
        it left files that no record names, for good. Then its files again: those a worker
        still running it shared meanwhile (later ones, its task ``discard``s)."""
        record = self.read(job_id)
        if record is None:
            return False
        self.delete_files(job_id)
        with self.client.pipeline() as pipe:
            pipe.delete(self._job_key(job_id))
            self.index.stage(pipe, index_row(record), None)
            pipe.execute()
        self.delete_files(job_id)
        return True

    def delete_files(self, job_id: str) -> None:
        self.blobs.delete_prefix(self.key(job_id, ""))
        self.drop_local(job_id)

    def discard(self, job_id: str) -> None:
        """Remove the files a worker shared for a job deleted under it; nothing while the job
        has a record."""
        if self.read(job_id) is None:
            self.delete_files(job_id)

    def request_cancel(self, job_id: str) -> None:
        self.client.set(f"{self.p}cancel:{job_id}", "1", ex=7 * 86_400)

    def cancel_requested(self, job_id: str) -> bool:
        with self.client.pipeline(transaction=False) as pipe:
            pipe.exists(f"{self.p}cancel:{job_id}")
            pipe.exists(self._job_key(job_id))
            flagged, present = pipe.execute()
        return bool(flagged) or not present

    # -- idempotency ---------------------------------------------------------------------------
    def _idempotency_key(self, key: str) -> str:
        return f"{self.p}idem:{hashlib.sha256(key.encode()).hexdigest()}"

    def job_for_key(self, key: str) -> tuple[JobRecord, str] | None:
        raw = self.client.get(self._idempotency_key(key))
        if raw is None:
            return None
        job_id, fingerprint, _ = _binding(raw)
        record = self.read(job_id)
        return None if record is None else (record, fingerprint)

    def create_for_key(
        self,
        key: str,
        record: JobRecord,
        input_file: Path,
        fingerprint: str,
        reservation: str | None = None,
    ) -> tuple[JobRecord, str] | None:
        """``LocalStorage.create_for_key`` on Redis, which has no lock that dies with its holder.

        The key is bound first to the job and its maker (``<host>:<pid>:<random>``), then the
        job is recorded in a transaction that holds only while the key still names this maker,
        and that drops the maker from the binding. A request that finds the key bound to a
        job with no record and a maker waits for the record, up to ``KEY_MAKER_WAIT`` (or not
        at all when that maker was a process of this host that is gone: ``dead_reservations``),
        then takes the key over; a maker slower than that then finds the key taken, drops what
        it stored and answers the job of whoever took it (waiting twice as long for it). No
        maker: the job was deleted, the key is free."""
        from redis.exceptions import WatchError

        name = self._idempotency_key(key)
        mine = f"{record.id}\n{fingerprint}\n{reservation_token()}"
        patience = KEY_MAKER_WAIT
        while True:
            if (found := self._take_key(name, mine, patience)) is not None:
                return found
            self._making(record.id)
            self.blobs.put_file(self.input_key(record), input_file)
            with self.client.pipeline() as pipe:
                try:
                    pipe.watch(name)
                    if pipe.get(name) == mine.encode():
                        pipe.multi()
                        pipe.set(self._job_key(record.id), record.model_dump_json(), nx=True)
                        self.index.stage(pipe, None, index_row(record))
                        if reservation is not None:
                            pipe.zrem(f"{self.p}reservations", reservation)
                        pipe.set(name, f"{record.id}\n{fingerprint}", ex=KEY_TTL)
                        pipe.zrem(f"{self.p}making", record.id)
                        pipe.execute()
                        input_file.unlink(missing_ok=True)
                        return None
                    pipe.unwatch()
                except WatchError:
                    pass  # the key changed meanwhile: taken over, or recorded by its taker
            self.blobs.delete_prefix(self.key(record.id, ""))
            self.client.zrem(f"{self.p}making", record.id)
            # taken over: wait longer for the taker than it waited for this request, so that
            # two slow uploads under one key do not take it from each other in turn
            patience *= 2

    def _take_key(self, name: str, mine: str, patience: float) -> tuple[JobRecord, str] | None:
        """Bind ``name`` to ``mine`` (see ``create_for_key``), waiting up to ``patience``
        seconds for a live maker's record: None once it is bound; the job it names and its
        fingerprint when that job has a record."""
        from redis.exceptions import WatchError

        deadline = time.monotonic() + patience
        with self.client.pipeline() as pipe:
            while True:
                try:
                    pipe.watch(name)
                    raw = pipe.get(name)
                    if raw is not None and raw.decode() != mine:
                        job_id, fingerprint, maker = _binding(raw)
                        record = self.read(job_id)
                        if record is not None:
                            pipe.unwatch()
                            return record, fingerprint
                        if maker and time.monotonic() < deadline and not dead_reservations([maker]):
                            pipe.unwatch()
                            time.sleep(0.1)  # its maker is storing the job
                            continue
                    pipe.multi()
                    pipe.set(name, mine, ex=KEY_TTL)
                    pipe.execute()
                    return None
                except WatchError:
                    continue

    def prune_keys(self, max_age: float) -> None:
        """Idempotency keys expire by themselves here."""

    # -- workers -------------------------------------------------------------------------------
    def write_heartbeat(self, worker: str, info: dict) -> None:
        body = json.dumps({**info, "worker": worker, "at": time.time()})
        self.client.set(f"{self.p}worker:{worker}", body, ex=HEARTBEAT_TTL)

    def live_workers(self, max_age: float) -> list[dict]:
        now, alive = time.time(), []
        for key in self.client.scan_iter(match=f"{self.p}worker:*", count=100):
            raw = self.client.get(key)
            if raw is not None:
                info = json.loads(raw)
                if now - float(info.get("at", 0)) <= max_age:
                    alive.append(info)
        return alive

    def writable(self) -> bool:
        try:
            self.client.ping()
        except Exception:
            return False
        return self.blobs.writable()

    # -- files ---------------------------------------------------------------------------------
    def fetch(self, key: str) -> Path:
        """A local copy of ``key`` (downloaded once; job files never change once shared)."""
        path = self.local(key)
        if not path.exists():
            path.parent.mkdir(parents=True, exist_ok=True)
            self.blobs.get_file(key, path)
        return path

    def share(self, key: str) -> None:
        self.blobs.put_file(key, self.local(key))

    def array(self, key: str, blocks=None):
        if blocks is None:
            return np.load(self.fetch(key), mmap_mode="r")
        return RangeArray(self.blobs, key, blocks)

    def delete_work(self, job_id: str) -> None:
        self.blobs.delete_prefix(self.key(job_id, "work/"))
        shutil.rmtree(self.work_dir(job_id), ignore_errors=True)

    def drop_local(self, job_id: str) -> None:
        shutil.rmtree(self.local(self.key(job_id, "")), ignore_errors=True)

    def drop_ended_copies(self) -> list[str]:
        """Drop the local copies of every job that has ended or is gone; their ids.

        A local copy is read only by the tasks of its job on this machine, and only while the
        job runs: every task checks the record before it reads a file, so none reads an ended
        job's. The worker calls this on each heartbeat, so what it fetched or wrote for a job
        that another worker finished (the planner's input and plan, a tile's answers) goes
        within one interval of the job's end (the task that ends a job drops its own at once).
        """
        try:
            held = [e.name for e in os.scandir(self.root / "jobs") if valid_job_id(e.name)]
        except FileNotFoundError:
            return []
        running = {r.id for r in self.read_many(held) if not r.finished}
        ended = [job_id for job_id in held if job_id not in running]
        for job_id in ended:
            self.drop_local(job_id)
        return ended

    def has(self, key: str) -> bool:
        return self.blobs.size(key) is not None

    def size(self, key: str) -> int | None:
        """The bytes of the file ``key`` in the store, or None when it is not there."""
        return self.blobs.size(key)

    def download(self, key: str) -> BlobFile:
        """What the API sends for a file: the store's blob (its size, tag and date now, its
        bytes, or a range of them, streamed from the store when read)."""
        info = self.blobs.stat(key)
        if info is None:
            raise BlobNotFound(key)
        return BlobFile(self.blobs, key, info)

    def presigned_url(self, key: str, filename: str) -> str | None:
        return self.blobs.presigned_url(key, filename=filename)
