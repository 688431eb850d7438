"""The HTTP routes. Each is a few lines; the rules live in ``service.jobs``."""

from __future__ import annotations

import hashlib
import logging
from typing import Annotated, Literal
from urllib.parse import urlencode

from fastapi import APIRouter, Depends, Header, Query, Request, Response
from fastapi.responses import (
    FileResponse,
    JSONResponse,
    PlainTextResponse,
    RedirectResponse,
)
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from starlette.concurrency import run_in_threadpool

import mslcore
from mslcore import io
from mslcore.config import CURVE_MEDIA_TYPES, OUTPUT_FORMATS, OUTPUT_MEDIA_TYPES
from service.deps import (
    AdminKey,
    ApiKey,
    JobsDep,
    MaybeApiKey,
    MetricsDep,
    QueueDep,
    SettingsDep,
    StorageDep,
)
from service.downloads import download, none_match
from service.errors import ApiCode, ApiError, failed_job_error, problem
from service.jobs import query_values
from service.schemas import Health, Info, Job, JobList, JobParametersIn, Problem, Readiness
from worker.jobs import OutputFormat, public_record
from worker.states import JobState

log = logging.getLogger("mslnet.service")

CurveFormat = Literal["json", "obj", "dxf", "geojson"]
ERRORS = {s: {"model": Problem} for s in (400, 401, 404, 409, 410, 413, 415, 422, 429, 503)}
UPLOAD_BODY = {
    "requestBody": {
        "required": True,
        "description": "The point cloud: multipart/form-data with a `file` field (other fields: the "
        "parameters), or the raw file with its content type (`?filename=` gives its extension).",
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["file"],
                    "properties": {
                        "file": {"type": "string", "format": "binary"},
                        **JobParametersIn.model_json_schema()["properties"],
                    },
                }
            },
            "application/octet-stream": {"schema": {"type": "string", "format": "binary"}},
        },
    }
}


def _declared_query(dependant) -> set[str]:
    """The query parameters a route's endpoint and its dependencies declare."""
    names = {param.alias for param in dependant.query_params}
    for dependency in dependant.dependencies:
        names |= _declared_query(dependency)
    return names


def known_query(request: Request, caller: MaybeApiKey) -> None:
    """Refuse, 422 ``invalid_parameter``, a query parameter the route does not take or one
    sent twice: ``GET /v1/jobs?status=failed`` listed every job (the filter is ``state``), so a
    script deleting what it lists deleted them all. The upload routes take the job's
    parameters in the query too and check them themselves (``JobService.submit``). A caller
    without a valid key is left to the route's own answer (401 where it needs one), so it
    learns nothing from the query's check first."""
    route = request.scope.get("route")
    if getattr(route, "openapi_extra", None) is UPLOAD_BODY or not hasattr(route, "dependant"):
        return
    if caller is None:
        return
    declared = _declared_query(route.dependant)
    unknown = sorted(set(query_values(request.query_params)) - declared)
    if unknown:
        takes = f"it takes {', '.join(sorted(declared))}" if declared else "it takes none"
        raise ApiError(
            ApiCode.INVALID_PARAMETER,
            f"unknown query parameter {unknown[0]!r} for {request.url.path}; {takes}",
        )


router = APIRouter(dependencies=[Depends(known_query)])
v1 = APIRouter(prefix="/v1", responses=ERRORS, dependencies=[Depends(known_query)])


@v1.post(
    "/jobs", status_code=202, response_model=Job, openapi_extra=UPLOAD_BODY, summary="Submit a job"
)
async def create_job(
    request: Request,
    response: Response,
    jobs: JobsDep,
    api_key: ApiKey,
    idempotency_key: Annotated[str | None, Header(max_length=200)] = None,
):
    """Upload a cloud and queue its detection; parameters as form fields or query parameters
    (the multipart form's fields below: ``JobParametersIn``)."""
    record, _ = await jobs.submit(request, idempotency_key, api_key)
    response.headers["Location"] = f"/v1/jobs/{record.id}"
    return public_record(record)


@v1.get(
    "/jobs",
    response_model=JobList,
    summary="List jobs, newest first",
    responses={200: {"headers": {"Link": {"description": '<the next page>; rel="next"'}}}},
)
def list_jobs(
    response: Response,
    jobs: JobsDep,
    api_key: ApiKey,
    state: str | None = None,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
    cursor: Annotated[
        str | None,
        Query(max_length=200, description="a page's next_cursor: the page after that one"),
    ] = None,
):
    page = jobs.list(state, limit, cursor, api_key)
    following = None
    if page.next_cursor is not None:
        query = {"limit": limit, "cursor": page.next_cursor, **({"state": state} if state else {})}
        following = f"/v1/jobs?{urlencode(query)}"
        response.headers["Link"] = f'<{following}>; rel="next"'
    return {
        "jobs": [public_record(r) for r in page.records],
        "total": page.total,
        "limit": limit,
        "next_cursor": page.next_cursor,
        "next": following,
    }


#: what a result is sent as, by its format (``OUTPUT_MEDIA_TYPES``), for ``/docs``
RESULT_TYPES = {media: {} for media in OUTPUT_MEDIA_TYPES.values()}
#: the headers of an answer whose format ``Accept`` may choose (a result): a cache must not give
#: one client's PLY to another's ``Accept: application/json`` (RFC 9110, 12.5.5)
NEGOTIATED = {"Vary": "Accept"}
#: the results every job writes, whatever its upload (las/laz need a LAS/LAZ upload)
UPLOAD_RESULTS = tuple(f for f in OUTPUT_FORMATS if f not in io.LAS_FORMATS)


def entity_tag(body: bytes) -> str:
    """The strong ETag of a representation: a hash of its bytes (declared once)."""
    return f'"{hashlib.sha256(body).hexdigest()[:32]}"'


@v1.get(
    "/jobs/{job_id}",
    response_model=Job,
    summary="A job's state, progress and results",
    responses={
        200: {"headers": {"ETag": {"description": "the record's tag, for If-None-Match"}}},
        304: {"description": "the record is unchanged since the If-None-Match ETag"},
    },
)
def get_job(
    job_id: str,
    jobs: JobsDep,
    api_key: ApiKey,
    if_none_match: Annotated[str | None, Header()] = None,
):
    """Answers the ``ETag`` of the record; with ``If-None-Match`` naming it still, 304 and no
    body (poll cheaply)."""
    body = Job.model_validate(public_record(jobs.get(job_id, api_key))).model_dump_json()
    etag = entity_tag(body.encode())
    headers = {"ETag": etag, "Cache-Control": "private, no-cache"}
    if none_match(if_none_match, etag):
        return Response(status_code=304, headers=headers)
    return Response(body, media_type="application/json", headers=headers)


@v1.get(
    "/jobs/{job_id}/result",
    summary="Download a finished job's labeled cloud",
    response_class=FileResponse,
    responses={200: {"content": RESULT_TYPES}},
)
def get_result(
    job_id: str,
    jobs: JobsDep,
    api_key: ApiKey,
    format: OutputFormat | None = None,
    accept: Annotated[str | None, Header()] = None,
    redirect: Annotated[
        bool, Query(description="answer 307 to a presigned URL of the object store, if any")
    ] = False,
):
    file = jobs.result(job_id, format, accept, api_key)
    if redirect and (url := jobs.storage.presigned_url(file.key, file.filename)):
        return RedirectResponse(url, status_code=307, headers=NEGOTIATED)
    return download(jobs.storage, file, headers=NEGOTIATED)


@v1.get(
    "/jobs/{job_id}/view",
    summary="The points the dashboard draws of a finished job, as PLY",
    response_class=FileResponse,
    responses={200: {"content": {OUTPUT_MEDIA_TYPES["ply"]: {}}}},
)
def get_view(job_id: str, jobs: JobsDep, api_key: ApiKey):
    """The PLY result of a job of at most ``MSLNET_VIEW_POINTS`` points; of a larger job, that
    many of its points: every sharp one (up to half of them) and an even sample of the rest,
    each with its input row as the ``index`` property."""
    return download(jobs.storage, jobs.view(job_id, api_key))


@v1.get(
    "/jobs/{job_id}/curves",
    summary="Download the curves traced for a job run with curves=true",
    response_class=FileResponse,
    responses={200: {"content": {media: {} for media in CURVE_MEDIA_TYPES.values()}}},
)
def get_curves(job_id: str, jobs: JobsDep, api_key: ApiKey, format: CurveFormat = "json"):
    return download(jobs.storage, jobs.curves(job_id, format, api_key))


@v1.post(
    "/jobs/{job_id}/cancel",
    status_code=202,
    response_model=Job,
    summary="Cancel a queued or running job",
)
def cancel_job(job_id: str, jobs: JobsDep, api_key: ApiKey):
    return public_record(jobs.cancel(job_id, api_key))


@v1.delete("/jobs/{job_id}", status_code=204, summary="Cancel a job if needed and delete its files")
def delete_job(job_id: str, jobs: JobsDep, api_key: ApiKey):
    jobs.delete(job_id, api_key)
    return Response(status_code=204)


@v1.post(
    "/detect",
    summary="Detect on a small cloud and answer the result directly",
    openapi_extra=UPLOAD_BODY,
    responses={200: {"content": RESULT_TYPES}, 202: {"model": Job}},
)
async def detect_now(
    request: Request,
    jobs: JobsDep,
    settings: SettingsDep,
    api_key: ApiKey,
    format: OutputFormat | None = None,
    accept: Annotated[str | None, Header()] = None,
):
    """Like ``POST /v1/jobs`` for clouds up to ``MSLNET_DETECT_MAX_POINTS``; waits up to
    ``MSLNET_DETECT_WAIT`` s for the result, else answers 202 with the job (poll it)."""
    # a format the job writes only when asked (las, laz) is asked of the job, and refused
    # from the upload's header (422 unsupported_output) where it cannot be written, unless
    # Accept takes another format too (at a lower q): then a non-LAS upload gets that one
    wanted = jobs.answer_format(format, accept)
    also = format is None and jobs.answer_format(None, accept, UPLOAD_RESULTS) in UPLOAD_RESULTS
    record, _ = await jobs.submit(
        request,
        None,
        api_key,
        max_points=settings.detect_max_points,
        output_format=wanted if wanted in io.LAS_FORMATS else None,
        other_keys=("format",),
        las_optional=also,
    )
    record = await jobs.wait(record.id, settings.detect_wait, api_key)
    if not record.finished:
        return JSONResponse(
            public_record(record), status_code=202, headers={"Location": f"/v1/jobs/{record.id}"}
        )
    if record.state == JobState.FAILED and record.error is not None:
        raise failed_job_error(record.error.code, record.error.message)
    file = jobs.result(record.id, format, accept, api_key)
    return download(jobs.storage, file, headers={"X-Mslnet-Job": record.id, **NEGOTIATED})


@v1.get("/info", response_model=Info, summary="Formats, limits and model of this server")
def info(request: Request, settings: SettingsDep):
    return {
        "version": mslcore.__version__,
        "input_formats": list(io.INPUT_FORMATS),
        "output_formats": list(io.OUTPUT_FORMATS),
        "model": request.app.state.model_card,
        "limits": {
            "max_upload_bytes": settings.max_upload_bytes,
            "max_points": settings.max_points,
            "detect_max_points": settings.detect_max_points,
            "detect_wait": settings.detect_wait,
            "result_ttl": settings.result_ttl,
            "max_queued": settings.max_queued,
        },
        "auth_required": bool(settings.api_keys or settings.admin_keys),
        "callbacks_enabled": bool(settings.callback_allowed_hosts),
    }


@router.get("/healthz", response_model=Health, summary="The process is alive")
def healthz():
    return {"status": "ok"}


@router.get(
    "/readyz",
    response_model=Readiness,
    response_model_exclude_none=True,
    responses={503: {"model": Problem}},
    summary="Broker and storage reachable, a worker alive and warmed up",
)
async def readyz(
    request: Request,
    settings: SettingsDep,
    storage: StorageDep,
    queue: QueueDep,
    caller: MaybeApiKey,
):
    """Ready when the broker answers, storage is writable and a live worker has finished its
    warm-up (compiled the kernels), so a job submitted now starts without that delay. When API
    keys are set, only callers with a valid key see the checks; others get the status alone."""
    broker_ok, detail = await run_in_threadpool(queue.broker_ok)
    try:
        workers = storage.live_workers(3 * settings.heartbeat_interval + 1)
    except Exception as exc:  # their heartbeats' store down (Redis, with an S3 store)
        log.warning("could not read the workers' heartbeats: %s", exc)
        workers = None
    ready = [w for w in workers or [] if w.get("ready") is True]
    failed = [w["warm_up_failed"] for w in workers or [] if w.get("warm_up_failed")]
    warming = len(workers or []) - len(ready) - len(failed)
    counted = f"{len(ready)} ready" + (f", {warming} warming up" if warming else "")
    if failed:  # one line: the first one's reason
        its = "its" if len(failed) == 1 else "their"
        counted += f", {len(failed)} failed {its} warm-up ({str(failed[0])[:300]})"
    writable = storage.writable()
    checks = {
        "broker": {"ok": broker_ok, "detail": detail},
        "storage": {"ok": writable, "detail": "writable" if writable else "not writable"},
        "workers": {
            "ok": bool(ready),
            "detail": "unknown: their heartbeats cannot be read" if workers is None else counted,
        },
    }
    failing = [name for name, check in checks.items() if not check["ok"]]
    shown = {"checks": checks} if caller is not None else {}
    if not failing:
        return {"status": "ready", **shown}
    if caller is not None:
        message = "; ".join(f"{name}: {checks[name]['detail']}" for name in failing)
    else:
        message = "the service is not ready; retry shortly (an API key shows which check fails)"
    return problem(503, ApiCode.NOT_READY, message, instance=request.url.path, **shown)


@router.get(
    "/metrics",
    response_class=PlainTextResponse,
    responses={401: {"model": Problem}, 403: {"model": Problem}},
    summary="Prometheus metrics (an admin key when keys are set)",
)
async def metrics(metrics: MetricsDep, admin: AdminKey):
    """Counts over every tenant's jobs and requests, so when keys are set only an admin key
    (``MSLNET_ADMIN_KEYS``) reads them."""
    await run_in_threadpool(metrics.refresh)
    return Response(generate_latest(metrics.registry), media_type=CONTENT_TYPE_LATEST)
