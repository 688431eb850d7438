"""The job record (our source of truth about a job), its parameters and tiles, and the job as
clients see it. Where records live: ``worker.storage``; how their state changes:
``worker.lifecycle``.

Celery messages carry job ids only; clouds and results never pass through the broker.
"""

from __future__ import annotations

import re
import uuid
from datetime import datetime, timezone
from typing import Literal

from pydantic import BaseModel, Field, create_model

from mslcore.config import OPTIONS, OUTPUT_FORMATS, Option
from mslcore.errors import Code
from worker.index import IndexRow
from worker.states import EXPIRABLE_STATES, TERMINAL_STATES, JobState, TileState, callback_due

_JOB_ID = re.compile(r"^[0-9a-f]{32}$")


class FailureCode(Code):
    """Why a job failed when its input was not the reason (an input's reason is the
    ``mslcore.errors.ErrorCode`` of its ``InputError``)."""

    INTERNAL = "internal", "an unexpected exception (a bug, or a resource run out of)"
    TIMEOUT = "timeout", "the job (or one of its tiles) ran past its hard time limit"
    WORKER_LOST = "worker_lost", "the worker stopped more often than MSLNET_MAX_ATTEMPTS allows"


class JobError(BaseModel):
    """Why a job failed: ``code`` is an ``ErrorCode`` or a ``FailureCode`` (its string in JSON)."""

    code: str
    message: str


OutputFormat = Literal[OUTPUT_FORMATS]


def _job_parameter(declared: Option) -> tuple:
    """The job parameter of a ``DetectConfig`` field with ``api=True``: unset (None) leaves the
    model's or the server's default; set, it takes the values the field allows."""
    kind = Literal[declared.choices] if declared.choices is not None else declared.kind
    description = f"{declared.help} (default: {declared.default_text})"
    bounds = {"ge": declared.ge, "gt": declared.gt, "le": declared.le}
    if declared.kind is float:  # NaN is refused as "not finite", not as "should be <= 1"
        bounds["allow_inf_nan"] = False
    return kind | None, Field(None, description=description, **bounds)


#: the detection's job parameters, generated from ``DetectConfig``'s options (``api=True``)
DetectionParameters = create_model(
    "DetectionParameters",
    __module__=__name__,
    **{name: _job_parameter(o) for name, o in OPTIONS.items() if o.api},
)


class JobParameters(DetectionParameters):
    """What the client asked a job to do; None means the model's (or ``DetectConfig``'s) default.

    The detection's parameters are ``DetectConfig``'s fields marked ``api=True`` (declared once
    there, with their descriptions and bounds, shown by ``/docs``); the worker hands each on to
    the detection by its name (``worker.runner.JobRunner.config_for``). The fields declared
    here (``OUTPUT_OPTIONS``) say what to write; the API's form (``service.schemas``) extends
    the model with the job's own.
    """

    output_format: OutputFormat = Field(
        "ply",
        description="the default format of the result "
        "(ply, json and npz are always produced; las/laz need LAS input)",
    )
    curves: bool = Field(
        False,
        description="also trace the sharp points into curves (lines, arcs, circles, polylines),"
        " downloadable from /v1/jobs/{id}/curves as json, obj, dxf or geojson",
    )


#: the JobParameters that choose outputs, not detection settings
OUTPUT_OPTIONS = ("output_format", "curves")


class TileRun(BaseModel):
    """One tile of a tiled job: who ran it (the Celery worker's ``name@host`` and the pid of its
    pool process), how often it was started, its last heartbeat."""

    state: TileState = TileState.QUEUED
    worker: str | None = None
    pid: int | None = None
    attempts: int = 0
    queued_at: float | None = None
    heartbeat_at: float | None = None


class TileProgress(BaseModel):
    """The tiles of a job split into tile tasks (``worker.tiled``)."""

    total: int
    done: int = 0
    failed: int = 0
    runs: list[TileRun] = Field(default_factory=list)


class JobRecord(BaseModel):
    """One job. Times are seconds since the epoch (the API renders them as ISO 8601)."""

    id: str
    name: str | None = None
    owner: str | None = None  # the tenant (a hash of the creating API key; None: open API)
    state: JobState = JobState.QUEUED
    stage: str | None = None
    progress: float = 0.0
    n_points: int | None = None
    n_sharp: int | None = None
    n_outliers: int | None = None
    n_copies: int | None = None
    noise_factor: int | None = None  # how many times coarser the network saw it for its noise
    timings: dict[str, float] = Field(default_factory=dict)
    error: JobError | None = None
    created_at: float
    started_at: float | None = None
    #: when the task running the job now took it: its planner (or whole run) at ``started_at``,
    #: else its assembler, taken once its tiles were done; what the time limits measure
    run_started_at: float | None = None
    finished_at: float | None = None
    expires_at: float | None = None
    parameters: JobParameters = Field(default_factory=JobParameters)
    input_format: str
    #: the upload's coordinates are read as float64 (``io.CloudInfo``): more memory a point
    input_float64: bool = False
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
    tiles: TileProgress | None = None

    @property
    def finished(self) -> bool:
        return self.state in TERMINAL_STATES


def new_job_id() -> str:
    return uuid.uuid4().hex


def valid_job_id(job_id: str) -> bool:
    return bool(_JOB_ID.match(job_id))


def index_row(record: JobRecord) -> IndexRow:
    """The fields of ``record`` the job index keeps. A callback is due while the job is finished
    and not yet expired (an expired job's callback would announce files already gone)."""
    return IndexRow(
        record.id,
        record.owner,
        record.state,
        record.created_at,
        record.finished_at,
        record.expires_at,
        callback_due=bool(record.callback_url)
        and record.state in EXPIRABLE_STATES
        and callback_due(record.callback_state),
    )


def _public_tiles(tiles: TileProgress | None) -> dict | None:
    """A tiled job's tiles as clients see them: counts, and who ran each tile."""
    if tiles is None:
        return None
    by_worker: dict[str, int] = {}
    for run in tiles.runs:
        if run.state == TileState.DONE and run.worker:
            by_worker[run.worker] = by_worker.get(run.worker, 0) + 1
    return {
        "total": tiles.total,
        "done": tiles.done,
        "failed": tiles.failed,
        "by_worker": by_worker,
        "runs": [
            {"tile": t, "state": r.state, "worker": r.worker} for t, r in enumerate(tiles.runs)
        ],
    }


def iso_time(seconds: float | None) -> str | None:
    if seconds is None:
        return None
    return datetime.fromtimestamp(seconds, tz=timezone.utc).isoformat(timespec="milliseconds")


def public_record(record: JobRecord) -> dict:
    """The job as clients see it (``GET /v1/jobs/{id}`` and callbacks)."""
    base = f"/v1/jobs/{record.id}"
    links = {"self": base}
    if record.state == JobState.SUCCEEDED:
        links["result"] = f"{base}/result"
        links.update({f"result_{fmt}": f"{base}/result?format={fmt}" for fmt in record.results})
        links["view"] = f"{base}/view"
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
        "n_outliers": record.n_outliers,
        "n_copies": record.n_copies,
        "noise_factor": record.noise_factor,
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
        "tiles": _public_tiles(record.tiles),
        "callback_state": record.callback_state,
        "links": links,
    }
