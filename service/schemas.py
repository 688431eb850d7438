"""Request and response models of the HTTP API (they document ``/docs``)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from worker.jobs import JobParameters
from worker.states import JobState, TileState


class Problem(BaseModel):
    """Every error answer: an RFC 9457 problem document, media type application/problem+json
    (``service.errors.problem``)."""

    model_config = ConfigDict(extra="allow")

    type: str = Field(
        description="the problem's URI reference, one per code: /problems/<code>",
        examples=["/problems/not_found"],
    )
    title: str = Field(description="the HTTP status's reason phrase", examples=["Not Found"])
    status: int = Field(description="the HTTP status code", examples=[404])
    detail: str = Field(
        description="one human-readable line saying what was wrong",
        examples=["no job '0123456789abcdef0123456789abcdef'"],
    )
    code: str = Field(
        description="machine-readable reason (the API's description lists every code), "
        "e.g. 'too_few_points', 'not_found'",
        examples=["not_found"],
    )
    instance: str | None = Field(
        None, description="the path of the request answered", examples=["/v1/jobs/0123"]
    )


class ErrorDetail(BaseModel):
    """Why a job failed (the job record's ``error``)."""

    code: str = Field(
        description="machine-readable reason (the API's description lists every code), "
        "e.g. 'too_few_points', 'timeout'"
    )
    message: str = Field(description="one human-readable line saying what was wrong")


class JobParametersIn(JobParameters):
    """A job's parameters as submitted (form fields or query parameters of ``POST /v1/jobs``):
    the detection's (``worker.jobs.JobParameters``, declared once there) and the job's own."""

    name: str | None = Field(None, max_length=200, description="a client label for the job")
    callback_url: str | None = Field(
        None,
        max_length=2000,
        description="POSTed the job record when the job ends "
        "(host must be allow-listed by the server)",
    )


class JobInput(BaseModel):
    filename: str
    format: str
    bytes: int


class TileRunOut(BaseModel):
    """One tile of a tiled job."""

    tile: int
    state: TileState = Field(description="; ".join(f"{s}: {s.meaning}" for s in TileState))
    worker: str | None = Field(description="the Celery worker (name@host) that ran it last")


class Tiles(BaseModel):
    """A large job's tiles, each its own task."""

    total: int
    done: int
    failed: int
    by_worker: dict[str, int] = Field(description="tiles done per Celery worker, name@host")
    runs: list[TileRunOut]


class Job(BaseModel):
    """A job record. Times are ISO 8601 UTC."""

    id: str
    name: str | None
    state: JobState
    stage: str | None = Field(
        description="the pipeline stage running now (read, simplify, graph, ...); null once the job"
        " has ended, however it ended (its state says how)"
    )
    progress: float = Field(ge=0.0, le=1.0, description="overall fraction done")
    n_points: int | None
    n_sharp: int | None
    n_outliers: int | None = Field(None, description="stray points flagged as outliers")
    n_copies: int | None = Field(
        None, description="points repeating an earlier point exactly, each answered as it"
    )
    noise_factor: int | None = Field(
        None,
        description="how many times coarser a copy the network saw, the cloud's noise spanning "
        "more than its spacing allows (1: the cloud as it lies; parameter coarsen_noisy)",
    )
    timings: dict[str, float] = Field(description="seconds per stage")
    error: ErrorDetail | None
    created_at: str | None
    started_at: str | None
    finished_at: str | None
    expires_at: str | None = Field(description="when the results are deleted")
    parameters: JobParameters
    input: JobInput
    attempts: int = Field(description="deliveries to a worker (more than 1 after a worker crash)")
    tiles: Tiles | None = Field(None, description="a large job's tiles, each its own task")
    callback_state: str | None
    links: dict[str, str]


class JobList(BaseModel):
    """One page of jobs, newest first; the next page is at ``next`` (also the ``Link`` header's
    ``rel="next"``), or ``?cursor=<next_cursor>`` with the same filters."""

    jobs: list[Job]
    total: int = Field(description="how many jobs match the filters, on every page")
    limit: int
    next_cursor: str | None = Field(description="the cursor of the next page, when there is one")
    next: str | None = Field(description="the next page's URL, when there is one")


class Health(BaseModel):
    status: str


class Readiness(BaseModel):
    """Ready (200); not ready is a 503 problem with code ``not_ready`` (and the ``checks``)."""

    status: Literal["ready"]
    #: broker, storage and workers, each ``{"ok", "detail"}``: only for key holders when keys are set
    checks: dict[str, dict] | None = None


class Limits(BaseModel):
    """The server's limits: counts as integers, durations in seconds."""

    max_upload_bytes: int
    max_points: int
    detect_max_points: int
    detect_wait: float
    result_ttl: float
    max_queued: int


class Info(BaseModel):
    version: str
    input_formats: list[str]
    output_formats: list[str]
    limits: Limits
    model: dict[str, str]
    auth_required: bool
    callbacks_enabled: bool
