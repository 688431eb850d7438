"""The job record (our source of truth about a job) and the storage it lives in.

Storage layout under ``MSLNET_DATA_DIR`` (a local directory, or a volume shared by every API and
worker machine)::

    jobs/<id>/job.json        the job record (JSON, replaced atomically on every update)
    jobs/<id>/job.lock        lock file serialising read-modify-write of the record
    jobs/<id>/cancel          present once a cancel was requested (the worker checks it)
    jobs/<id>/input[.<ext>]   the uploaded cloud, as uploaded (with the client's extension if known)
    jobs/<id>/result.<fmt>    results: result.ply, result.json, result.npz (+ result.las/laz)
    jobs/<id>/curves.<fmt>    traced curves (jobs run with curves): json, obj, dxf, geojson
    uploads/<random>.part     uploads being streamed in (moved into the job directory once valid)
    idempotency/<sha256>      the job id an ``Idempotency-Key`` created
    workers/<host>.json       worker heartbeats (``/readyz`` looks for a fresh one)

Celery messages carry job ids only; clouds and results never pass through the broker.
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
from datetime import datetime, timezone
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, Field

State = Literal["queued", "running", "succeeded", "failed", "cancelled", "expired"]
STATES: tuple[str, ...] = ("queued", "running", "succeeded", "failed", "cancelled", "expired")
TERMINAL_STATES = frozenset({"succeeded", "failed", "cancelled", "expired"})
RESULT_FORMATS = ("ply", "json", "npz", "las", "laz")
_JOB_ID = re.compile(r"^[0-9a-f]{32}$")


class JobError(BaseModel):
    code: str
    message: str


class JobParameters(BaseModel):
    """What the client asked for; ``None`` means the model's / DetectConfig's default."""

    threshold: float | None = None
    min_feature_points: int | None = None
    band: str | None = None
    normals: str | None = None
    target_points: int | None = None
    output_format: str = "ply"
    curves: bool = False  # also trace the sharp points into curves (``curves_path``)


class JobRecord(BaseModel):
    """One job. Times are seconds since the epoch (the API renders them as ISO 8601)."""

    id: str
    name: str | None = None
    owner: str | None = None  # the tenant (a hash of the creating API key; None: open API)
    state: State = "queued"
    stage: str | None = None
    progress: float = 0.0
    n_points: int | None = None
    n_sharp: int | None = None
    timings: dict[str, float] = Field(default_factory=dict)
    error: JobError | None = None
    created_at: float
    started_at: float | None = None
    finished_at: float | None = None
    expires_at: float | None = None
    parameters: JobParameters = Field(default_factory=JobParameters)
    input_format: str
    input_filename: str
    input_file: str = "input"
    input_bytes: int = 0
    results: list[str] = Field(default_factory=list)
    callback_url: str | None = None
    callback_state: str | None = None
    attempts: int = 0
    worker: str | None = None
    heartbeat_at: float | None = None
    cancel_requested: bool = False

    @property
    def finished(self) -> bool:
        return self.state in TERMINAL_STATES


def new_job_id() -> str:
    return uuid.uuid4().hex


def valid_job_id(job_id: str) -> bool:
    return bool(_JOB_ID.match(job_id))


class Storage:
    """The small interface the API and the workers share. ``LocalStorage`` is the only one so far.

    Files are handed out as local paths (mslcore reads and writes paths); an object-store
    implementation would stage them in a local cache.
    """

    def create(self, record: JobRecord, input_file: Path) -> None:
        raise NotImplementedError

    def read(self, job_id: str) -> JobRecord | None:
        raise NotImplementedError

    def update(
        self, job_id: str, change: Callable[[JobRecord], JobRecord | None]
    ) -> JobRecord | None:
        raise NotImplementedError

    def list(self) -> list[JobRecord]:
        raise NotImplementedError

    def delete(self, job_id: str) -> bool:
        raise NotImplementedError


class LocalStorage(Storage):
    """Job records and files in a directory (see the module docstring for the layout)."""

    def __init__(self, root: Path | str) -> None:
        self.root = Path(root)
        self.jobs_dir = self.root / "jobs"
        self.uploads_dir = self.root / "uploads"
        self.idempotency_dir = self.root / "idempotency"
        self.workers_dir = self.root / "workers"
        for folder in (self.jobs_dir, self.uploads_dir, self.idempotency_dir, self.workers_dir):
            folder.mkdir(parents=True, exist_ok=True)

    # -- paths ---------------------------------------------------------------------------------
    def job_dir(self, job_id: str) -> Path:
        if not valid_job_id(job_id):
            raise ValueError(f"not a job id: {job_id!r}")
        return self.jobs_dir / job_id

    def input_path(self, record: JobRecord) -> Path:
        return self.job_dir(record.id) / record.input_file

    def result_path(self, job_id: str, fmt: str) -> Path:
        if fmt not in RESULT_FORMATS:
            raise ValueError(f"not a result format: {fmt!r}")
        return self.job_dir(job_id) / f"result.{fmt}"

    def curves_path(self, job_id: str, fmt: str) -> Path:
        """``jobs/<id>/curves.<fmt>``: the traced curves of a job run with ``curves``."""
        from mslcore.curves_io import CURVE_FORMATS

        if fmt not in CURVE_FORMATS:
            raise ValueError(f"not a curves format: {fmt!r}")
        return self.job_dir(job_id) / f"curves.{fmt}"

    def new_upload_path(self) -> Path:
        return self.uploads_dir / f"{uuid.uuid4().hex}.part"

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

    def create(self, record: JobRecord, input_file: Path) -> None:
        folder = self.job_dir(record.id)
        folder.mkdir(parents=True)
        os.replace(input_file, self.input_path(record))
        self._write(record)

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
                return changed
        except FileNotFoundError:  # the job directory was deleted
            return None

    def list(self) -> list[JobRecord]:
        records = []
        for entry in os.scandir(self.jobs_dir):
            record = self.read(entry.name)
            if record is not None:
                records.append(record)
        records.sort(key=lambda r: r.created_at, reverse=True)
        return records

    def delete(self, job_id: str) -> bool:
        """Remove a job and its files. The folder is renamed away under the record's lock first,
        so a worker still writing to it fails instead of bringing the job back."""
        folder = self.job_dir(job_id)
        trash = self.jobs_dir / f".deleted-{job_id}-{uuid.uuid4().hex[:8]}"
        try:
            with self._locked(job_id):
                os.rename(folder, trash)
        except FileNotFoundError:
            return False
        shutil.rmtree(trash, ignore_errors=True)
        return True

    def delete_files(self, job_id: str) -> None:
        """Remove a job's input and results, keeping its record."""
        folder = self.job_dir(job_id)
        for path in folder.glob("input*"):
            path.unlink(missing_ok=True)
        for path in folder.glob("result.*"):
            path.unlink(missing_ok=True)
        for path in folder.glob("curves.*"):
            path.unlink(missing_ok=True)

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

    def job_for_key(self, key: str) -> JobRecord | None:
        try:
            job_id = self._idempotency_path(key).read_text().strip()
        except FileNotFoundError:
            return None
        return self.read(job_id)

    def claim_key(self, key: str, job_id: str) -> str:
        """Bind ``key`` to ``job_id`` unless it is bound already; returns the job id it is bound to."""
        path = self._idempotency_path(key)
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        except FileExistsError:
            existing = path.read_text().strip()
            if self.read(existing) is not None:
                return existing
            path.write_text(job_id)  # the job it named is gone: rebind
            return job_id
        with os.fdopen(fd, "w") as handle:
            handle.write(job_id)
        return job_id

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

    def writable(self) -> bool:
        probe = self.root / f".probe.{os.getpid()}"
        try:
            probe.write_text("ok")
            probe.unlink()
            return True
        except OSError:
            return False


def iso_time(seconds: float | None) -> str | None:
    if seconds is None:
        return None
    return datetime.fromtimestamp(seconds, tz=timezone.utc).isoformat(timespec="milliseconds")


def public_record(record: JobRecord) -> dict:
    """The job as clients see it (``GET /v1/jobs/{id}`` and callbacks): DESIGN.md section 5."""
    base = f"/v1/jobs/{record.id}"
    links = {"self": base}
    if record.state == "succeeded":
        links["result"] = f"{base}/result"
        links.update({f"result_{fmt}": f"{base}/result?format={fmt}" for fmt in record.results})
        if record.parameters.curves:
            links["curves"] = f"{base}/curves"
    if not record.finished:
        links["cancel"] = f"{base}/cancel"
    return {
        "id": record.id,
        "name": record.name,
        "state": record.state,
        "stage": record.stage,
        "progress": record.progress,
        "n_points": record.n_points,
        "n_sharp": record.n_sharp,
        "timings": record.timings,
        "error": record.error.model_dump() if record.error else None,
        "created_at": iso_time(record.created_at),
        "started_at": iso_time(record.started_at),
        "finished_at": iso_time(record.finished_at),
        "expires_at": iso_time(record.expires_at),
        "parameters": record.parameters.model_dump(),
        "input": {
            "filename": record.input_filename,
            "format": record.input_format,
            "bytes": record.input_bytes,
        },
        "attempts": record.attempts,
        "callback_state": record.callback_state,
        "links": links,
    }
