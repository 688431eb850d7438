"""Where job records and files live: ``LocalStorage`` (a directory every process sees, the
default) behind the ``Storage`` interface, and ``open_storage`` to pick one from the settings
(``worker.shared_storage`` is the other: Redis and an object store).

Layout of ``LocalStorage`` under ``MSLNET_DATA_DIR`` (a local directory, or a volume shared by
every API and worker machine)::

    jobs/<id>/job.json        the job record (JSON, replaced atomically on every update)
    jobs/<id>/job.lock        lock file serialising read-modify-write of the record
    jobs/<id>/cancel          present once a cancel was requested (the worker checks it)
    jobs/<id>/input[.<ext>]   the uploaded cloud, as uploaded (with the client's extension if known)
    jobs/<id>/result.<fmt>    results: result.ply, result.json, result.npz (+ result.las/laz)
    jobs/<id>/curves.<fmt>    traced curves (jobs run with curves): json, obj, dxf, geojson
    jobs/<id>/view.ply        what the dashboard draws of a job of more than view_points points
    jobs/<id>/.<name>.*.part  a file being written (whole or not at all); one a killed writer left
                              goes once the job has ended (``drop_local``) or expired
    jobs/<id>/work/           a tiled job's cloud in tile order, its plan and each tile's answers
    index.db                  the job index (owner, state, times) for listing, counting and
                              admission without reading every record (``worker.index``)
    uploads/<random>.part     uploads being streamed in (moved into the job directory once valid)
    idempotency/<sha256>      the job id an ``Idempotency-Key`` created
    trash/<id>-<random>       a deleted job's folder, moved out of jobs/ until it is deleted
    workers/<name>.json       worker heartbeats (``/readyz`` looks for a fresh one; the sweep
                              deletes those an hour old: ``HEARTBEAT_TTL``)
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import re
import shutil
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from mslcore.config import OUTPUT_FORMATS
from worker.index import JobIndex
from worker.jobs import JobRecord, index_row, valid_job_id

#: what a writer killed mid-write leaves in a job's folder (``mslcore.io.write_atomically``)
PARTIAL_WRITES = ".*.part"
#: seconds a worker's heartbeat is kept after its last beat: a worker's beats go under a name of
#: its pid (``mslnet-<pid>@<host>``), so each start (a restart after a kill, ``mslnet serve``'s
#: included) writes a new one, and a stopped or killed worker's would stay for ever
HEARTBEAT_TTL = 3600
#: seconds a job's index row may name no record before it is taken for a killed process' and
#: dropped: ``LocalStorage.create`` indexes a job just before it writes its record, so a listing
#: or the sweep reading in between dropped the row of a job being made (2 of 200 uploads, with
#: one client polling ``GET /v1/jobs``): unlisted, uncounted, never swept
UNRECORDED_ROW_AGE = 60.0


class Storage:
    """What the API and the workers need of job storage: ``LocalStorage`` (one directory every
    process sees) or ``worker.shared_storage.SharedStorage`` (Redis and an object store).

    Records: ``create``, ``read``, ``update`` (atomic read-modify-write), ``read_many``, ``scan``,
    ``delete``, ``delete_files``, ``discard`` (what a worker wrote for a job deleted under it),
    cancel flags, idempotency keys (``create_for_key``), worker heartbeats, and an
    ``index`` (``worker.index.JobIndex``'s questions). Files: every file of a job has a key,
    ``jobs/<id>/<name>``; a process writes it at ``local(key)`` then ``share``s it, and reads
    ``fetch(key)``, a local path (mslcore reads and writes paths), or ``size(key)`` and
    ``download(key)`` (what the API sends); ``drop_local`` forgets a
    job's local copies, ``drop_ended_copies`` those of every job that has ended.
    """

    root: Path  # this process' own files: uploads being received, local copies
    uploads_dir: Path

    @staticmethod
    def key(job_id: str, name: str) -> str:
        if not valid_job_id(job_id):
            raise ValueError(f"not a job id: {job_id!r}")
        return f"jobs/{job_id}/{name}"

    def input_key(self, record: JobRecord) -> str:
        return self.key(record.id, record.input_file)

    def result_key(self, job_id: str, fmt: str) -> str:
        if fmt not in OUTPUT_FORMATS:
            raise ValueError(f"not a result format: {fmt!r}")
        return self.key(job_id, f"result.{fmt}")

    def curves_key(self, job_id: str, fmt: str) -> str:
        """``jobs/<id>/curves.<fmt>``: the traced curves of a job run with ``curves``."""
        from mslcore.curves_io import CURVE_FORMATS

        if fmt not in CURVE_FORMATS:
            raise ValueError(f"not a curves format: {fmt!r}")
        return self.key(job_id, f"curves.{fmt}")

    def view_key(self, job_id: str) -> str:
        """``jobs/<id>/view.ply``: the points the dashboard draws of a job of more than
        ``Settings.view_points`` points (smaller jobs' views are their PLY results)."""
        return self.key(job_id, "view.ply")

    def local(self, key: str) -> Path:
        """Where this process writes (or finds) the file ``key``."""
        return self.root / key

    def work_dir(self, job_id: str) -> Path:
        """The local folder of a tiled job's work files (``worker.tiled``)."""
        return self.local(self.key(job_id, "work"))

    def new_upload_path(self) -> Path:
        return self.uploads_dir / f"{uuid.uuid4().hex}.part"

    def presigned_url(self, key: str, filename: str) -> str | None:
        """A URL the client may download file ``key`` from directly (None: only through the API)."""
        return None

    def drop_trash(self) -> None:
        """Delete what a process killed mid-``delete`` left (the sweep calls it); nothing here."""

    def prune_heartbeats(self, before: float) -> None:
        """Forget the heartbeats of workers last heard of before ``before`` (the sweep calls
        it, ``HEARTBEAT_TTL`` ago); nothing here: a store whose heartbeats expire by themselves."""

    def drop_unrecorded(self, before: float) -> None:
        """Delete the files of jobs whose making began before ``before`` and that were never
        recorded (the sweep calls it, an hour ago); nothing here: ``LocalStorage.create``
        moves the upload into place (a rename on one disk) just before it records the job."""


class LocalStorage(Storage):
    """Job records and files in a directory (see the module docstring for the layout)."""

    def __init__(self, root: Path | str) -> None:
        self.root = Path(root)
        self.jobs_dir = self.root / "jobs"
        self.uploads_dir = self.root / "uploads"
        self.idempotency_dir = self.root / "idempotency"
        self.workers_dir = self.root / "workers"
        self.trash_dir = self.root / "trash"
        folders = (self.jobs_dir, self.uploads_dir, self.idempotency_dir, self.workers_dir)
        for folder in (*folders, self.trash_dir):
            folder.mkdir(parents=True, exist_ok=True)
        self.index = JobIndex(self.root / "index.db")
        if self.index.created:
            self.index.rebuild(index_row(r) for r in self.scan())
        elif self.index.upgraded:  # an earlier version's index: mark the callbacks still due
            for row in map(index_row, self.scan()):
                if row.callback_due:
                    self.index.put(row)

    # -- files: the local path is the shared file itself (a volume every process sees), so
    # sharing is nothing; ``SharedStorage`` copies files to and from object storage instead ----
    def job_dir(self, job_id: str) -> Path:
        if not valid_job_id(job_id):
            raise ValueError(f"not a job id: {job_id!r}")
        return self.jobs_dir / job_id

    def fetch(self, key: str) -> Path:
        """A local path to read the shared file ``key`` from."""
        return self.local(key)

    def share(self, key: str) -> None:
        """Make the file written at ``local(key)`` visible to every process (here it is)."""

    def drop_local(self, job_id: str) -> None:
        """Forget this process' copies of an ended job's files: here they are the files, kept;
        only what a writer killed mid-write left beside them goes (``write_atomically``'s
        ``.<name>.<random>.part``: no write of an ended job is still to finish)."""
        for path in self.job_dir(job_id).glob(PARTIAL_WRITES):
            path.unlink(missing_ok=True)

    def drop_ended_copies(self) -> list[str]:
        """Forget the copies of every job that has ended or is gone (here: none to forget)."""
        return []

    def has(self, key: str) -> bool:
        return self.local(key).is_file()

    def size(self, key: str) -> int | None:
        """The bytes of the file ``key``, or None when it is not there."""
        try:
            return self.local(key).stat().st_size
        except FileNotFoundError:
            return None

    def download(self, key: str) -> Path:
        """What the API sends for a file: the local file here."""
        return self.local(key)

    def array(self, key: str, blocks=None):
        """The shared ``.npy`` file ``key`` as a read-only array (memory-mapped here; read in
        blocks, ``blocks`` (m + 1,) row offsets, from object storage)."""
        return np.load(self.fetch(key), mmap_mode="r")

    def delete_work(self, job_id: str) -> None:
        shutil.rmtree(self.work_dir(job_id), ignore_errors=True)

    def discard(self, job_id: str) -> None:
        """Remove the files a worker wrote for a job deleted under it (its folder, recreated
        by the write); nothing while the job has a record."""
        if self.read(job_id) is None:
            shutil.rmtree(self.job_dir(job_id), ignore_errors=True)

    # -- records -------------------------------------------------------------------------------
    def _write(self, record: JobRecord) -> None:
        folder = self.job_dir(record.id)
        tmp = folder / f".job.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp"
        tmp.write_text(record.model_dump_json())
        os.replace(tmp, folder / "job.json")

    @contextlib.contextmanager
    def _locked(self, job_id: str) -> Iterator[None]:
        with open(self.job_dir(job_id) / "job.lock", "a+") as handle:
            fcntl.flock(handle, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(handle, fcntl.LOCK_UN)

    def create(self, record: JobRecord, input_file: Path, reservation: str | None = None) -> None:
        """Store a new job with its input (moved into place); its row, on ``reservation`` if
        given, is indexed first so the index never misses a job."""
        folder = self.job_dir(record.id)
        self.index.put(index_row(record), reservation=reservation)
        try:
            folder.mkdir(parents=True)
            os.replace(input_file, self.local(self.input_key(record)))
            self._write(record)
        except BaseException:
            shutil.rmtree(folder, ignore_errors=True)
            self.index.remove(record.id)
            raise

    def read(self, job_id: str) -> JobRecord | None:
        if not valid_job_id(job_id):
            return None
        try:
            return JobRecord.model_validate_json((self.jobs_dir / job_id / "job.json").read_bytes())
        except (FileNotFoundError, NotADirectoryError):
            return None

    def update(
        self, job_id: str, change: Callable[[JobRecord], JobRecord | None]
    ) -> JobRecord | None:
        """Read, change and write a record under its lock; ``change`` returns None to leave it.

        Returns the record as it is afterwards, or None when the job does not exist.
        """
        try:
            with self._locked(job_id):
                record = self.read(job_id)
                if record is None:
                    return None
                changed = change(record.model_copy(deep=True))
                if changed is None:
                    return record
                self._write(changed)
                if index_row(changed) != index_row(record):
                    self.index.put(index_row(changed))
                return changed
        except FileNotFoundError:  # the job directory was deleted
            return None

    def read_many(self, job_ids: list[str]) -> list[JobRecord]:
        """The records of ``job_ids`` in that order; ids whose record is gone leave the index
        (those of jobs made ``UNRECORDED_ROW_AGE`` ago or more: a younger one is being made)."""
        records = []
        for job_id in job_ids:
            record = self.read(job_id)
            if record is None:
                self.index.remove(job_id, created_before=time.time() - UNRECORDED_ROW_AGE)
            else:
                records.append(record)
        return records

    def scan(self) -> Iterator[JobRecord]:
        """Every record, read from the job folders (rebuilding the index; never on a request)."""
        for entry in os.scandir(self.jobs_dir):
            record = self.read(entry.name)
            if record is not None:
                yield record

    def delete(self, job_id: str) -> bool:
        """Remove a job and its files. The folder is renamed away under the record's lock first,
        so a worker still writing to it fails instead of bringing the job back."""
        folder = self.job_dir(job_id)
        trash = self.trash_dir / f"{job_id}-{uuid.uuid4().hex[:8]}"
        try:
            with self._locked(job_id):
                os.rename(folder, trash)
        except FileNotFoundError:
            self.index.remove(job_id)
            return False
        self.index.remove(job_id)
        shutil.rmtree(trash, ignore_errors=True)
        return True

    def drop_trash(self) -> None:
        """Delete the job folders a ``delete`` moved to ``trash/`` and was killed before it
        deleted them: no record names them, so nothing else ever would."""
        for entry in os.scandir(self.trash_dir):
            shutil.rmtree(entry.path, ignore_errors=True)

    def delete_files(self, job_id: str) -> None:
        """Remove a job's input and results, keeping its record."""
        folder = self.job_dir(job_id)
        for path in folder.glob("input*"):
            path.unlink(missing_ok=True)
        for path in folder.glob("result.*"):
            path.unlink(missing_ok=True)
        for path in folder.glob("curves.*"):
            path.unlink(missing_ok=True)
        (folder / "view.ply").unlink(missing_ok=True)
        for path in folder.glob(PARTIAL_WRITES):
            path.unlink(missing_ok=True)
        shutil.rmtree(folder / "work", ignore_errors=True)

    # -- cancellation --------------------------------------------------------------------------
    def request_cancel(self, job_id: str) -> None:
        (self.job_dir(job_id) / "cancel").touch()

    def cancel_requested(self, job_id: str) -> bool:
        """True once a cancel was asked for, or once the job was deleted."""
        folder = self.job_dir(job_id)
        return (folder / "cancel").exists() or not (folder / "job.json").exists()

    # -- idempotency ---------------------------------------------------------------------------
    def _idempotency_path(self, key: str) -> Path:
        return self.idempotency_dir / hashlib.sha256(key.encode()).hexdigest()

    def job_for_key(self, key: str) -> tuple[JobRecord, str] | None:
        """The job ``key`` made and the fingerprint of the request that made it, if any."""
        try:
            job_id, _, fingerprint = self._idempotency_path(key).read_text().partition("\n")
        except FileNotFoundError:
            return None
        record = self.read(job_id.strip())
        return None if record is None else (record, fingerprint.strip())

    def create_for_key(
        self,
        key: str,
        record: JobRecord,
        input_file: Path,
        fingerprint: str,
        reservation: str | None = None,
    ) -> tuple[JobRecord, str] | None:
        """``create`` the job of an Idempotency-Key: None once ``record`` is created and ``key``
        names it; (the job, its request's fingerprint) when ``key`` names a job that has a record
        already, and nothing is created.

        The key is bound to the job first, the job recorded second, both under an exclusive
        lock on the key's binding file, which the kernel drops with the process that holds it:
        a request that finds the key bound to a job with no record holds the lock, so that
        job's maker was killed before it recorded it (or the job was deleted since), and takes
        the key over; one still recording makes it wait. (Recorded first, the job of a process
        killed before it bound the key was run, and the client's retry made a second one.)"""
        path = self._idempotency_path(key)
        while True:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX)
                if not _still_at(fd, path):
                    continue  # pruned (``prune_keys``) before this lock: open the path again
                job_id, _, bound = _read_all(fd).decode().partition("\n")
                existing = self.read(job_id.strip()) if job_id.strip() else None
                if existing is not None:
                    return existing, bound.strip()
                os.ftruncate(fd, 0)
                os.pwrite(fd, f"{record.id}\n{fingerprint}".encode(), 0)
                self.create(record, input_file, reservation)
                return None
            finally:
                os.close(fd)  # and its lock

    def prune_keys(self, max_age: float) -> None:
        now = time.time()
        for entry in os.scandir(self.idempotency_dir):
            with contextlib.suppress(FileNotFoundError):
                if now - entry.stat().st_mtime > max_age:
                    os.unlink(entry.path)

    # -- workers -------------------------------------------------------------------------------
    def write_heartbeat(self, worker: str, info: dict) -> None:
        safe = re.sub(r"[^A-Za-z0-9_.@-]", "_", worker)
        tmp = self.workers_dir / f".{safe}.tmp"
        tmp.write_text(json.dumps({**info, "worker": worker, "at": time.time()}))
        os.replace(tmp, self.workers_dir / f"{safe}.json")

    def live_workers(self, max_age: float) -> list[dict]:
        now = time.time()
        alive = []
        for entry in os.scandir(self.workers_dir):
            if not entry.name.endswith(".json"):
                continue
            with contextlib.suppress(FileNotFoundError, ValueError):
                info = json.loads(Path(entry.path).read_text())
                if now - float(info.get("at", 0)) <= max_age:
                    alive.append(info)
        return alive

    def prune_heartbeats(self, before: float) -> None:
        """Delete the heartbeat files last written before ``before``: those of workers stopped
        or killed (one a worker start: ``HEARTBEAT_TTL``), which ``live_workers`` reads on every
        ``/readyz``."""
        for entry in os.scandir(self.workers_dir):
            with contextlib.suppress(FileNotFoundError):
                if entry.stat().st_mtime < before:
                    os.unlink(entry.path)

    def writable(self) -> bool:
        probe = self.root / f".probe.{os.getpid()}"
        try:
            probe.write_text("ok")
            probe.unlink()
            return True
        except OSError:
            return False


def _still_at(fd: int, path: Path) -> bool:
    """Whether the open file ``fd`` is still the file at ``path``."""
    try:
        here, there = os.fstat(fd), os.stat(path)
    except FileNotFoundError:
        return False
    return (here.st_dev, here.st_ino) == (there.st_dev, there.st_ino)


def _read_all(fd: int) -> bytes:
    """The rest of the open file ``fd`` (from where it stands: its start, newly opened)."""
    chunks = []
    while chunk := os.read(fd, 1 << 16):
        chunks.append(chunk)
    return b"".join(chunks)


def open_storage(settings) -> Storage:
    """The job storage ``settings`` name: ``MSLNET_STORAGE_URL=s3://bucket/prefix`` gives
    ``SharedStorage`` (records in the broker's Redis, files in the object store, local copies
    under ``MSLNET_DATA_DIR``); unset, ``LocalStorage`` in ``MSLNET_DATA_DIR``."""
    url = settings.storage_url
    if not url or not url.startswith("s3://"):
        return LocalStorage(url or settings.data_dir)
    from worker.blobs import open_blobs
    from worker.shared_storage import SharedStorage

    broker = settings.broker_url or ""
    if not broker.startswith(("redis://", "rediss://")):
        raise RuntimeError(
            "MSLNET_STORAGE_URL=s3://... keeps job records in Redis: set MSLNET_BROKER_URL to a "
            "redis:// URL that every API and worker machine reaches"
        )
    return SharedStorage(broker, open_blobs(url), settings.data_dir, namespace=url)
