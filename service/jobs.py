"""What the routes do with jobs: submit (stream, inspect, record, queue), read, cancel, delete.

Routes stay thin; this class holds the rules, on the settings, storage and queue it is given.
"""

from __future__ import annotations

import asyncio
import base64
import binascii
import hashlib
import json
import logging
import math
import os
import time
from pathlib import Path
from typing import NamedTuple

from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool

from mslcore import io
from mslcore.config import CURVE_MEDIA_TYPES, OUTPUT_MEDIA_TYPES
from mslcore.errors import ErrorCode, InputError
from service.auth import Caller
from service.errors import ApiCode, ApiError, from_input_error
from service.schemas import JobParametersIn
from service.uploads import UPLOAD_QUERY_KEYS, receive_upload
from worker import callbacks, lifecycle
from worker.client import BrokerUnavailable, QueueClient
from worker.index import PageKey
from worker.jobs import JobParameters, JobRecord, new_job_id, valid_job_id
from worker.settings import Settings
from worker.states import JobState
from worker.storage import Storage
from worker.tiled import drop_work

log = logging.getLogger("mslnet.service")

PARAMETER_NAMES = tuple(JobParametersIn.model_fields)
#: the code answering a result asked for a job that ended without one
_ENDED_WITHOUT_RESULT = {
    JobState.FAILED: ApiCode.JOB_FAILED,
    JobState.CANCELLED: ApiCode.JOB_CANCELLED,
}
#: uploads inspected at once, and how long one may take. An inspection reads headers and a 1 MiB
#: sample at most (``io.inspect_cloud``), so its memory is a few MiB whatever the upload.
INSPECT_CONCURRENCY = 4
INSPECT_TIMEOUT = 10.0
#: the ``Accept`` media types that choose a result's format: each format's own, and an alias
ACCEPT_FORMATS = {
    **{media: fmt for fmt, media in OUTPUT_MEDIA_TYPES.items()},
    "application/ply": "ply",
}


def query_values(query) -> dict[str, str]:
    """A request's query parameters as one value each (``request.query_params``); a key sent
    twice is refused, 422 ``invalid_parameter`` (``?state=failed&state=queued`` ran the last one
    silently): which one was meant cannot be told."""
    values = {}
    for key, value in query.multi_items():
        if key in values:
            raise ApiError(
                ApiCode.INVALID_PARAMETER,
                f"query parameter {key!r} is given more than once; send it once",
            )
        values[key] = value
    return values


def _parameters(values: dict[str, str], other_keys: tuple[str, ...] = ()) -> JobParametersIn:
    """The job's parameters from a request's form fields and query parameters; a key that is
    neither a parameter nor one of the route's ``other_keys`` is refused (a misspelt
    ``thresold=0.9`` would otherwise run the job with the default, silently)."""
    unknown = sorted(set(values) - set(PARAMETER_NAMES) - set(other_keys))
    if unknown:
        raise ApiError(
            ApiCode.INVALID_PARAMETER,
            f"unknown parameter {unknown[0]!r}; a job takes {', '.join(PARAMETER_NAMES)}",
        )
    try:
        return JobParametersIn(
            **{k: v for k, v in values.items() if k in PARAMETER_NAMES and v != ""}
        )
    except ValidationError as exc:
        parts = [f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors()[:5]]
        raise ApiError(ApiCode.INVALID_PARAMETER, "; ".join(parts)) from None


def _is_las(path: Path) -> bool:
    """Whether an upload is a LAS/LAZ, by its name or first bytes; True when neither tells:
    its inspection then refuses it with the reason."""
    try:
        return io.detect_format(path) in io.LAS_FORMATS
    except InputError:
        return True


def download_stem(*names: str | None) -> str:
    """The stem a job's downloads are named by (``<stem>.sharp.ply``): that of the first of
    ``names`` (its name, its upload's filename) with something left once what no file name
    should hold (control characters, quotes, backslashes) and its leading and trailing dots
    and blanks are dropped, else "cloud". A job named ``..`` was downloaded as
    ``...sharp.ply``, one named ``\\x00`` as ``.sharp.ply``: a hidden file."""
    for name in names:
        stem = "".join(c for c in Path(name or "").stem if c.isprintable() and c not in '"\\')
        if stem := stem.strip(". "):
            return stem
    return "cloud"


class JobFile(NamedTuple):
    """A job's file to send: its storage key, media type, download name and job."""

    key: str
    media_type: str
    filename: str
    job_id: str

    def gone(self) -> ApiError:
        """The answer when the file vanished after the checks that found it (a DELETE or the
        expiry sweep landing between the route's check and the response's first read)."""
        return _gone(self.job_id)


def _fingerprint(path: Path, params: JobParametersIn) -> str:
    """What makes two submissions the same job: the upload's bytes and the parameters."""
    digest = hashlib.sha256(params.model_dump_json().encode())
    with open(path, "rb") as handle:
        while chunk := handle.read(1 << 20):
            digest.update(chunk)
    return digest.hexdigest()


def _replay(existing: JobRecord, bound: str, fingerprint: str) -> JobRecord:
    """The job an idempotency key made, if this request is the same one again; else 422."""
    if bound and bound != fingerprint:
        raise ApiError(
            ApiCode.IDEMPOTENCY_KEY_REUSED,
            f"this Idempotency-Key made job {existing.id} from another upload or other "
            "parameters; use a new key for a new job",
        )
    return existing


def encode_cursor(key: PageKey) -> str:
    """The opaque cursor of the page after ``key``: base64url of ``[created_at, id]`` (a float's
    JSON is its exact repr, so the key comes back as it was)."""
    raw = json.dumps([key.created_at, key.id], separators=(",", ":")).encode()
    return base64.urlsafe_b64encode(raw).decode().rstrip("=")


def decode_cursor(cursor: str) -> PageKey:
    """The key a cursor of ``encode_cursor`` holds; 422 ``invalid_parameter`` for anything else."""
    try:
        raw = base64.urlsafe_b64decode(cursor + "=" * (-len(cursor) % 4))
        created_at, job_id = json.loads(raw)
    except (binascii.Error, ValueError, TypeError):
        created_at = job_id = None
    if (
        isinstance(created_at, (int, float))
        and not isinstance(created_at, bool)
        and math.isfinite(created_at)
        and isinstance(job_id, str)
        and valid_job_id(job_id)
    ):
        return PageKey(float(created_at), job_id)
    raise ApiError(
        ApiCode.INVALID_PARAMETER,
        "cursor: not a cursor of this listing; pass a page's next_cursor back unchanged",
    )


class JobPage(NamedTuple):
    """One page of a job listing: its records, the next page's cursor (or None), the total."""

    records: list[JobRecord]
    next_cursor: str | None
    total: int


def not_found(job_id: str) -> ApiError:
    return ApiError(ErrorCode.NOT_FOUND, f"no job {job_id!r}")


class JobService:
    def __init__(self, settings: Settings, storage: Storage, queue: QueueClient) -> None:
        self.settings, self.storage, self.queue = settings, storage, queue
        self._inspections = asyncio.Semaphore(INSPECT_CONCURRENCY)

    # -- submitting ----------------------------------------------------------------------------
    def _reserve(self) -> str:
        """A queue slot for one received upload (``JobIndex.reserve``: atomic across requests
        and API processes), or 429 once ``MSLNET_MAX_QUEUED`` jobs wait or are being created."""
        token = self.storage.index.reserve(self.settings.max_queued)
        if token is None:
            raise ApiError(
                ApiCode.QUEUE_FULL,
                f"{self.settings.max_queued} jobs are waiting already; retry later",
                headers={"Retry-After": "10"},
            )
        return token

    def _check_room(self) -> None:
        """429 before the body is read when the queue is full now (a slot taken and given back):
        an upload takes its slot once its body is in, so slow uploads hold none (a few hung
        ones held every slot, 429 for everyone else, for up to ``MSLNET_UPLOAD_TIMEOUT``)."""
        self.storage.index.release(self._reserve())

    @staticmethod
    def _inspect(path: Path, params: JobParametersIn, max_points: int) -> io.CloudInfo:
        """Check the upload's header (``io.inspect_cloud``: bounded reads, never a full parse)
        against the file and the job's parameters; returns what it declares.

        The full parse (NaN, degenerate clouds, a corrupt body) happens in the worker, under its
        own limits, and fails the job with the reason.
        """
        cloud = io.inspect_cloud(path)
        if cloud.n_points > max_points:
            raise InputError(
                f"the cloud holds {cloud.n_points} points; this endpoint takes at most "
                f"{max_points}",
                ErrorCode.TOO_MANY_POINTS,
            )
        if params.normals == "input" and not cloud.has_normals:
            raise InputError(
                "normals='input' needs normals in the file (nx ny nz)", ErrorCode.NO_NORMALS
            )
        if params.output_format in io.LAS_FORMATS and cloud.format not in io.LAS_FORMATS:
            raise InputError(
                f"output_format={params.output_format!r} needs a LAS/LAZ input",
                ErrorCode.UNSUPPORTED_OUTPUT,
            )
        return cloud

    async def _inspect_bounded(
        self, path: Path, params: JobParametersIn, max_points: int
    ) -> io.CloudInfo:
        """``_inspect`` in a thread, at most ``INSPECT_CONCURRENCY`` at once, answered within
        ``INSPECT_TIMEOUT`` s: 503 + Retry-After when no slot frees in time, 422 when an
        inspection runs past it (the thread keeps its slot until it ends, so the bound holds)."""
        try:
            await asyncio.wait_for(self._inspections.acquire(), INSPECT_TIMEOUT)
        except asyncio.TimeoutError:  # TimeoutError from 3.11 on
            raise ApiError(
                ApiCode.BUSY,
                f"{INSPECT_CONCURRENCY} uploads are being inspected; retry shortly",
                headers={"Retry-After": "2"},
            ) from None
        try:
            work = asyncio.ensure_future(run_in_threadpool(self._inspect, path, params, max_points))
        except BaseException:
            self._inspections.release()
            raise
        work.add_done_callback(lambda _: self._inspections.release())
        try:
            return await asyncio.wait_for(asyncio.shield(work), INSPECT_TIMEOUT)
        except asyncio.TimeoutError:  # TimeoutError from 3.11 on
            raise ApiError(
                ApiCode.INSPECTION_TIMEOUT,
                f"the upload's header could not be checked within {INSPECT_TIMEOUT:g} s",
            ) from None

    async def submit(
        self,
        request,
        idempotency_key: str | None,
        caller: Caller,
        max_points: int | None = None,
        output_format: str | None = None,
        other_keys: tuple[str, ...] = (),
        las_optional: bool = False,
    ) -> tuple[JobRecord, bool]:
        """Receive, validate, record and queue a job for ``caller``; returns (record, created).

        Idempotency keys are the caller's own (another tenant's same key is another job). A key
        sent again with the same upload and parameters returns its job; with another, 422.
        ``output_format``: the job's, where the request names none (``POST /v1/detect``'s
        ``format``), checked against the upload as that parameter is; with ``las_optional``
        (a las/laz that ``Accept`` prefers to another format it takes) left out for an upload
        that is not LAS/LAZ, so the job writes what that upload can give. ``other_keys``: the
        route's own query parameters, not the job's.
        """
        key = f"{caller.owner or ''}\n{idempotency_key}" if idempotency_key else None
        other_keys = (*UPLOAD_QUERY_KEYS, *other_keys)  # ?filename= names a raw body
        _parameters(query_values(request.query_params), other_keys)  # fail fast on bad ones
        existing = self.storage.job_for_key(key) if key else None
        if existing is None:
            await run_in_threadpool(self._check_room)
        return await self._submit(
            request, key, existing, caller, max_points, output_format, other_keys, las_optional
        )

    async def _submit(
        self, request, key, existing, caller, max_points, output_format, other_keys, las_optional
    ):
        part = self.storage.new_upload_path()
        upload = await receive_upload(request, part, self.settings.max_upload_bytes)
        path = part.with_name(part.stem + upload.suffix)
        os.replace(part, path)
        try:
            query = query_values(request.query_params)
            if both := sorted(set(query) & set(upload.fields)):
                raise ApiError(
                    ApiCode.INVALID_PARAMETER,
                    f"{both[0]!r} is given both as a query parameter and a form field; send it "
                    "once",
                )
            values = {**query, **upload.fields}
            if las_optional and not _is_las(path):
                output_format = None
            if output_format and not values.get("output_format"):
                values["output_format"] = output_format
            params = _parameters(values, other_keys)
            fingerprint = await run_in_threadpool(_fingerprint, path, params) if key else ""
            if existing is not None:
                return _replay(*existing, fingerprint), False
            if params.callback_url and (
                why := callbacks.refusal(params.callback_url, self.settings.callback_allowed_hosts)
            ):
                raise ApiError(ApiCode.CALLBACK_NOT_ALLOWED, why)
            client_name = Path(upload.filename).name[:200]
            try:
                cloud = await self._inspect_bounded(
                    path, params, max_points or self.settings.max_points
                )
            except InputError as exc:
                if exc.code == ErrorCode.UNKNOWN_FORMAT:  # how an upload gets its name here
                    exc = InputError(
                        f"{exc} (a multipart file by its filename, a raw body by ?filename=)",
                        exc.code,
                    )
                if exc.code == ErrorCode.TOO_MANY_POINTS and max_points:  # POST /v1/detect
                    exc = InputError(
                        f"{exc}; submit it as a job: POST /v1/jobs takes up to "
                        f"{self.settings.max_points} points",
                        exc.code,
                    )
                raise from_input_error(exc.renamed(path.name, client_name)) from None
            record = JobRecord(
                id=new_job_id(),
                name=params.name,
                owner=caller.owner,
                created_at=time.time(),
                n_points=cloud.n_points,
                input_float64=cloud.float64,
                parameters=JobParameters(**params.model_dump(exclude={"name", "callback_url"})),
                input_format=cloud.format,
                input_filename=client_name,
                input_file="input" + upload.suffix,
                input_bytes=upload.size,
                callback_url=params.callback_url,
            )
            slot = await run_in_threadpool(self._reserve)
            try:
                if key:  # bound before it is recorded: ``Storage.create_for_key``
                    made = await run_in_threadpool(
                        self.storage.create_for_key, key, record, path, fingerprint, slot
                    )
                else:
                    await run_in_threadpool(self.storage.create, record, path, slot)
                    made = None
            finally:
                self.storage.index.release(slot)  # a no-op once the job took the slot
        finally:
            path.unlink(missing_ok=True)
        if made is not None:  # a concurrent request with the key, or a killed one's, made it
            return _replay(*made, fingerprint), False
        try:
            await run_in_threadpool(self.queue.submit, record.id)
        except BrokerUnavailable as exc:
            self.storage.delete(record.id)
            raise ApiError(
                ApiCode.QUEUE_UNAVAILABLE, str(exc), headers={"Retry-After": "5"}
            ) from None
        return record, True

    # -- reading -------------------------------------------------------------------------------
    def get(self, job_id: str, caller: Caller) -> JobRecord:
        """The job, if ``caller`` may see it; another tenant's job is "not found" (404)."""
        record = self.storage.read(job_id)
        if record is None or not caller.may_see(record.owner):
            raise not_found(job_id)
        return record

    def list(self, state: str | None, limit: int, cursor: str | None, caller: Caller) -> JobPage:
        """The page of ``caller``'s jobs (every tenant's for an admin) after ``cursor``, newest
        first (keyset pagination on the index: ``worker.index.PageKey``)."""
        if state is not None and state not in tuple(JobState):
            raise ApiError(ApiCode.INVALID_PARAMETER, f"state must be one of {', '.join(JobState)}")
        after = decode_cursor(cursor) if cursor is not None else None
        page = self.storage.index.page(
            owner=caller.owner, every_owner=caller.admin, state=state, limit=limit, after=after
        )
        next_cursor = encode_cursor(page.next) if page.next is not None else None
        return JobPage(self.storage.read_many(page.ids), next_cursor, page.total)

    def result(self, job_id: str, fmt: str | None, accept: str | None, caller: Caller) -> JobFile:
        """A finished job's result, after the checks (tenant, state, format)."""
        record = self.get(job_id, caller)
        if record.state == JobState.EXPIRED:
            raise ApiError(ApiCode.EXPIRED, f"the results of job {job_id} expired and were deleted")
        if record.state != JobState.SUCCEEDED:
            raise ApiError(
                ApiCode.NOT_FINISHED
                if not record.finished
                else _ENDED_WITHOUT_RESULT[record.state],
                f"job {job_id} is {record.state}; results exist once it has succeeded",
            )
        fmt = self.answer_format(fmt, accept, record.results) or record.parameters.output_format
        if fmt not in record.results:
            # las/laz are written only when asked for: a LAS upload's job writes ply, json, npz
            hint = f" (submit with output_format={fmt} for one)" if fmt in io.LAS_FORMATS else ""
            raise ApiError(
                ApiCode.FORMAT_UNAVAILABLE,
                f"no {fmt} result for job {job_id}; available: {', '.join(record.results)}{hint}",
            )
        stem = download_stem(record.name, record.input_filename)
        key = self.storage.result_key(job_id, fmt)
        if not self.storage.has(key):
            raise _gone(job_id)
        return JobFile(key, OUTPUT_MEDIA_TYPES[fmt], f"{stem}.sharp.{fmt}", job_id)

    def view(self, job_id: str, caller: Caller) -> JobFile:
        """What the dashboard draws of a finished job: its view (``Settings.view_points``), or
        for a job no larger, its PLY result."""
        result = self.result(job_id, "ply", None, caller)  # same rules as a result
        key = self.storage.view_key(job_id)
        if not self.storage.has(key):
            return result
        name = result.filename.replace(".sharp.ply", ".view.ply")
        return JobFile(key, result.media_type, name, job_id)

    def curves(self, job_id: str, fmt: str, caller: Caller) -> JobFile:
        """The curves of a finished job run with curves."""
        name = self.result(job_id, "json", None, caller).filename  # same rules as a result
        record = self.get(job_id, caller)
        key = self.storage.curves_key(job_id, fmt)
        if not record.parameters.curves:
            raise ApiError(
                ApiCode.NO_CURVES,
                f"job {job_id} was run without curves; submit it again with curves=true",
            )
        if not self.storage.has(key):
            raise _gone(job_id)
        stem = name.removesuffix(".sharp.json")
        return JobFile(key, CURVE_MEDIA_TYPES[fmt], f"{stem}.curves.{fmt}", job_id)

    @classmethod
    def answer_format(cls, fmt: str | None, accept: str | None, available=None) -> str | None:
        """The result format a request asks for by ``format`` or ``Accept``, if any; of
        ``available`` (a job's results), Accept's best among them where it names one."""
        return fmt or cls._format_from_accept(accept, available)

    @staticmethod
    def _format_from_accept(accept: str | None, available=None) -> str | None:
        """The format of the ``Accept`` media type of highest ``q`` that names one (the first
        listed among equals); one of ``q=0`` is one the client refuses (RFC 9110, 12.5.1). The
        first listed was taken whatever its ``q``: ``application/x-ply;q=0, application/json``
        got the PLY. Where ``available`` is given, the best of those (a client that takes a
        LAZ or else a JSON was answered 404 for a job that wrote no LAZ); where it names none
        of them, its best still, which the caller refuses by name."""
        ranked = []
        for order, item in enumerate((accept or "").split(",")):
            media, *options = (part.strip().lower() for part in item.split(";"))
            quality = 1.0
            for option in options:
                name, _, value = option.partition("=")
                if name.strip() == "q":
                    try:
                        quality = float(value)
                    except ValueError:
                        quality = 0.0  # a weight that cannot be read accepts nothing
            if media in ACCEPT_FORMATS and quality > 0:
                ranked.append((-quality, order, ACCEPT_FORMATS[media]))
        ranked.sort()
        offered = [fmt for _, _, fmt in ranked if available is None or fmt in available]
        return (offered or [fmt for _, _, fmt in ranked] or [None])[0]

    async def wait(self, job_id: str, timeout: float, caller: Caller) -> JobRecord:
        """The record once the job has finished, or as it is after ``timeout`` seconds."""
        deadline = time.monotonic() + timeout
        delay = 0.05
        while True:
            record = self.get(job_id, caller)
            if record.finished or time.monotonic() >= deadline:
                return record
            await asyncio.sleep(min(delay, max(0.0, deadline - time.monotonic())))
            delay = min(delay * 1.5, 0.5)

    # -- changing ------------------------------------------------------------------------------
    def cancel(self, job_id: str, caller: Caller) -> JobRecord:
        """Cancel a job. One this ends at once (queued, its tiles running, or its assembly not
        taken yet: ``lifecycle.cancel``) has its callback
        queued here (no worker ends it, so none would queue it; the sweep queues it again if
        the broker did not take it) and its work files dropped here (a tile task may never
        come to tidy them: the broker may have lost the tiles' messages)."""
        self.get(job_id, caller)
        self.storage.request_cancel(job_id)
        ended_here = []

        def change(record: JobRecord) -> JobRecord | None:
            changed = lifecycle.cancel(record, now=time.time(), settings=self.settings)
            ended_here.append(changed is not None and changed.finished)
            return changed

        record = self.storage.update(job_id, change)
        if record is None:
            raise not_found(job_id)
        if record.finished and not record.cancel_requested:
            raise ApiError(ApiCode.ALREADY_FINISHED, f"job {job_id} has already {record.state}")
        if ended_here[-1] and record.tiles is not None:
            drop_work(self.storage, job_id)
        if ended_here[-1] and record.callback_url:
            try:
                self.queue.submit_callback(job_id)
            except BrokerUnavailable as exc:
                log.warning(
                    "could not queue the callback of cancelled job %s (the sweep will): %s",
                    job_id,
                    exc,
                )
        return record

    def delete(self, job_id: str, caller: Caller) -> None:
        record = self.get(job_id, caller)
        if not record.finished:
            self.storage.request_cancel(job_id)
        self.storage.delete(job_id)


def _gone(job_id: str) -> ApiError:
    """A succeeded job's file no longer there: expired or deleted between its record's check
    and the read (the expiry sweep, a DELETE), or removed by hand."""
    return ApiError(
        ApiCode.EXPIRED, f"the files of job {job_id} are gone (expired or deleted); submit it again"
    )
