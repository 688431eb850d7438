"""One error shape for every answer: an RFC 9457 problem document (``application/problem+json``)
with the right status, built by ``problem`` alone.

``{"type": "/problems/<code>", "title": <the status's reason phrase>, "status": <int>,
"detail": <one line saying what was wrong>, "code": <the machine code>, "instance": <the
request's path>}``; a few answers add members of their own (``/readyz``: ``checks``). ``type``
is a URI reference resolved against the server (one per ``code``: clients tell problems apart by
it or by ``code``); it names the problem and is not a page to fetch.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from http import HTTPStatus

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse
from redis.exceptions import ConnectionError as RedisConnectionError
from redis.exceptions import TimeoutError as RedisTimeoutError
from starlette.datastructures import Headers
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

from mslcore.errors import Code, ErrorCode, InputError
from worker.jobs import FailureCode

log = logging.getLogger("mslnet.service")

PROBLEM_MEDIA_TYPE = "application/problem+json"
#: the ``type`` of a problem is this followed by its code
PROBLEM_TYPE_BASE = "/problems/"


class ApiCode(Code):
    """Why a request was refused, when neither the input (``mslcore.errors.ErrorCode``) nor a
    failed job (``worker.jobs.FailureCode``) is the reason."""

    ALREADY_FINISHED = "already_finished", "cancel asked for a job that has already ended"
    BAD_MULTIPART = (
        "bad_multipart",
        "a multipart body that cannot be parsed, is cut short or has two files",
    )
    BAD_REQUEST = (
        "bad_request",
        "a bad request refused by the HTTP framework or its parser (a broken Content-Length "
        "or chunked body)",
    )
    BUSY = "busy", "the server is inspecting as many uploads as it may at once; retry shortly"
    CALLBACK_NOT_ALLOWED = "callback_not_allowed", "a callback URL the server's policy refuses"
    CONFLICT = "conflict", "a conflict with the resource's state (the framework's 409)"
    EMPTY_BODY = "empty_body", "an upload with no bytes"
    EXPIRED = "expired", "the job's results expired and were deleted"
    FORBIDDEN = "forbidden", "a key that may not do this (an admin key is needed)"
    FORMAT_UNAVAILABLE = "format_unavailable", "a result format that this job did not write"
    HTTP_ERROR = "http_error", "another HTTP error of the framework; its status is the framework's"
    IDEMPOTENCY_KEY_REUSED = "idempotency_key_reused", "an Idempotency-Key sent for another job"
    INSPECTION_TIMEOUT = "inspection_timeout", "the upload's header took too long to check"
    INVALID_PARAMETER = "invalid_parameter", "a parameter or query value it does not take"
    JOB_CANCELLED = "job_cancelled", "the result of a job that was cancelled"
    JOB_FAILED = "job_failed", "the result of a job that failed (its record's ``error`` says why)"
    METHOD_NOT_ALLOWED = "method_not_allowed", "an HTTP method the path does not take"
    MISSING_FILE = "missing_file", "a multipart body without its ``file`` field"
    NO_CURVES = "no_curves", "curves asked for a job that traced none (``curves=false``)"
    NOT_FINISHED = "not_finished", "the result of a job that is still queued or running"
    NOT_READY = "not_ready", "``/readyz``: a check failed (the broker, the storage or the model)"
    QUEUE_UNAVAILABLE = "queue_unavailable", "the broker did not take the job; retry shortly"
    QUEUE_FULL = "queue_full", "the caller has as many unfinished jobs as it may"
    STORE_UNAVAILABLE = (
        "store_unavailable",
        "the job records' store (Redis, with an S3 store) did not answer; retry shortly",
    )
    RANGE_NOT_SATISFIABLE = "range_not_satisfiable", "a download's Range that starts past its end"
    TOO_MANY_REQUESTS = "too_many_requests", "too many requests (the HTTP framework's 429)"
    UNAUTHORIZED = "unauthorized", "no API key, or one the server does not know"
    UNAVAILABLE = "unavailable", "the service cannot answer now (the HTTP framework's 503)"
    UNSUPPORTED_MEDIA_TYPE = "unsupported_media_type", "a body of a type the endpoint does not take"
    UPLOAD_ABORTED = "upload_aborted", "the client closed the connection before its upload ended"
    UPLOAD_TIMEOUT = "upload_timeout", "the upload arrived slower than the server waits for"


#: every error code the API answers with: the input's, the failed jobs' and the HTTP layer's
CODES = frozenset({*ErrorCode, *FailureCode, *ApiCode})

_SERVER_FAILURES = frozenset(FailureCode)

#: the HTTP status of each code, declared once (``HTTP_ERROR`` answers the framework's status)
STATUS: dict[str, int | None] = {
    # files that cannot be parsed
    ErrorCode.UNREADABLE: 400,
    ErrorCode.TRUNCATED: 400,
    ErrorCode.EMPTY: 400,
    ErrorCode.BAD_SHAPE: 400,
    ErrorCode.NOT_FOUND: 404,
    ErrorCode.TOO_LARGE: 413,
    ErrorCode.UNKNOWN_FORMAT: 415,
    # files that can be read but not processed
    ErrorCode.BAD_INPUT: 422,
    ErrorCode.BAD_NORMALS: 422,
    ErrorCode.BAD_OPTION: 422,
    ErrorCode.DEGENERATE: 422,
    ErrorCode.MISSING_NORMALS: 422,
    ErrorCode.NO_FACES: 422,
    ErrorCode.NO_NORMALS: 422,
    ErrorCode.NO_THIN_BAND: 422,
    ErrorCode.NON_FINITE: 422,
    ErrorCode.TOO_FEW_POINTS: 422,
    ErrorCode.TOO_MANY_POINTS: 422,
    ErrorCode.UNSUPPORTED_OUTPUT: 422,
    # the server's failures
    FailureCode.INTERNAL: 500,
    FailureCode.TIMEOUT: 500,
    FailureCode.WORKER_LOST: 500,
    # the HTTP layer's
    ApiCode.BAD_MULTIPART: 400,
    ApiCode.BAD_REQUEST: 400,
    ApiCode.EMPTY_BODY: 400,
    ApiCode.MISSING_FILE: 400,
    ApiCode.UPLOAD_ABORTED: 400,
    ApiCode.UNAUTHORIZED: 401,
    ApiCode.FORBIDDEN: 403,
    ApiCode.FORMAT_UNAVAILABLE: 404,
    ApiCode.NO_CURVES: 404,
    ApiCode.METHOD_NOT_ALLOWED: 405,
    ApiCode.UPLOAD_TIMEOUT: 408,
    ApiCode.ALREADY_FINISHED: 409,
    ApiCode.CONFLICT: 409,
    ApiCode.JOB_CANCELLED: 409,
    ApiCode.JOB_FAILED: 409,
    ApiCode.NOT_FINISHED: 409,
    ApiCode.EXPIRED: 410,
    ApiCode.RANGE_NOT_SATISFIABLE: 416,
    ApiCode.UNSUPPORTED_MEDIA_TYPE: 415,
    ApiCode.CALLBACK_NOT_ALLOWED: 422,
    ApiCode.IDEMPOTENCY_KEY_REUSED: 422,
    ApiCode.INSPECTION_TIMEOUT: 422,
    ApiCode.INVALID_PARAMETER: 422,
    ApiCode.QUEUE_FULL: 429,
    ApiCode.TOO_MANY_REQUESTS: 429,
    ApiCode.BUSY: 503,
    ApiCode.NOT_READY: 503,
    ApiCode.QUEUE_UNAVAILABLE: 503,
    ApiCode.STORE_UNAVAILABLE: 503,
    ApiCode.UNAVAILABLE: 503,
    ApiCode.HTTP_ERROR: None,
}

#: the code of each status the HTTP framework raises by itself (a route not found, ...)
_FRAMEWORK_CODES = {
    STATUS[code]: code
    for code in (
        ApiCode.BAD_REQUEST,
        ApiCode.UNAUTHORIZED,
        ErrorCode.NOT_FOUND,
        ApiCode.METHOD_NOT_ALLOWED,
        ApiCode.CONFLICT,
        ErrorCode.TOO_LARGE,
        ApiCode.UNSUPPORTED_MEDIA_TYPE,
        ApiCode.TOO_MANY_REQUESTS,
        ApiCode.UNAVAILABLE,
    )
}


def code_table() -> str:
    """Every code with its status and meaning, as a Markdown table (the OpenAPI description
    and README's "Error codes" show it; a test keeps README's copy equal to it)."""
    rows = sorted(CODES, key=lambda code: (STATUS[code] or 999, code))
    lines = ["| code | status | meaning |", "| --- | --- | --- |"]
    for code in rows:
        status = STATUS[code] or "the framework's"
        lines.append(f"| `{code}` | {status} | {code.meaning.replace('``', '`')} |")
    return "\n".join(lines) + "\n"


class ApiError(Exception):
    """An error answer: its machine ``code``, one-line ``message`` (the problem's ``detail``),
    headers (Retry-After, WWW-Authenticate, ...) and the code's status (``STATUS``), or
    ``status`` where the answer is not about the request itself (a failed job's reason)."""

    def __init__(
        self, code: str, message: str, *, status: int | None = None, headers: dict | None = None
    ) -> None:
        super().__init__(message)
        self.code, self.message, self.headers = code, message, headers or {}
        self.status = STATUS[code] if status is None else status


def from_input_error(error: InputError) -> ApiError:
    """The answer to an upload whose file cannot be processed."""
    return ApiError(error.code, str(error))


def failed_job_error(code: str, message: str) -> ApiError:
    """The answer that carries a failed job's reason (``POST /v1/detect``): 500 when the
    server failed it, else 422 (the file was accepted, then found unusable: a parse error
    found past the header is no longer the request's fault at the HTTP level)."""
    return ApiError(code, message, status=STATUS[code] if code in _SERVER_FAILURES else 422)


def problem(
    status: int,
    code: str,
    detail: str,
    *,
    instance: str | None = None,
    headers: dict | None = None,
    **extensions,
) -> JSONResponse:
    """The problem document answering ``status``: every error answer of the API is one."""
    try:
        title = HTTPStatus(status).phrase
    except ValueError:
        title = "Error"
    body = {
        "type": f"{PROBLEM_TYPE_BASE}{code}",
        "title": title,
        "status": int(status),
        "detail": detail,
        "code": code,
    }
    if instance is not None:
        body["instance"] = instance
    return JSONResponse(
        {**body, **extensions},
        status_code=status,
        headers=headers,
        media_type=PROBLEM_MEDIA_TYPE,
    )


class RangeProblems:
    """ASGI wrapper of an app that answers with Starlette's ``FileResponse`` (a job's file, the
    dashboard's and the docs' static files): a Range it cannot serve is answered as a problem
    document, as every error is (Starlette's is text/plain: 400 with its reason, 416 with no
    body). Every other answer passes through as it is.

    A Range of a unit other than ``bytes`` is dropped before the app sees it: RFC 9110 (14.2)
    says a server MUST ignore a range unit it does not understand, and answer the whole file;
    Starlette's answered 400 ("Only support bytes range")."""

    def __init__(self, app) -> None:
        self.app = app

    async def __call__(self, scope, receive, send) -> None:
        unit = Headers(scope=scope).get("range", "bytes=").partition("=")[0]
        if unit.strip().lower() != "bytes":
            scope = {**scope, "headers": [(k, v) for k, v in scope["headers"] if k != b"range"]}
        refused = None

        async def sending(message) -> None:
            nonlocal refused
            if message["type"] == "http.response.start" and message["status"] in (400, 416):
                refused = message  # a Range refused: its body (the reason) comes next
                return
            if refused is None:
                await send(message)
            elif message["type"] == "http.response.body" and not message.get("more_body"):
                await _range_problem(scope, refused, message.get("body", b""))(scope, receive, send)

        await self.app(scope, receive, sending)


class ProblemFileResponse(FileResponse):
    """Starlette's ``FileResponse``, a Range it cannot serve answered as a problem document
    (``RangeProblems``)."""

    async def __call__(self, scope, receive, send) -> None:
        await RangeProblems(super().__call__)(scope, receive, send)


def _range_problem(scope, refused: dict, reason: bytes) -> JSONResponse:
    """The problem document of a Range that ``FileResponse`` refused with ``refused`` (its
    response start) and ``reason`` (its text/plain body, empty for 416)."""
    headers = {
        k.decode(): v.decode() for k, v in refused.get("headers", ()) if k == b"content-range"
    }
    if refused["status"] == 416:
        size = headers.get("content-range", "").rpartition("/")[2]
        code, detail = (
            ApiCode.RANGE_NOT_SATISFIABLE,
            f"the Range starts past the file's end ({size} bytes); ask within it, or drop Range",
        )
    else:
        code, detail = (
            ApiCode.BAD_REQUEST,
            f"{reason.decode(errors='replace') or 'a malformed Range header'}: send "
            "Range: bytes=START-END (or START-), or none",
        )
    return problem(refused["status"], code, detail, instance=scope.get("path"), headers=headers)


def allowed_methods(request: Request) -> list[str]:
    """Every method the request's path takes, for a 405's ``Allow`` (RFC 9110, 15.5.6: the
    target resource's methods). Starlette's names the methods of the first route of that path
    alone, so ``/v1/jobs`` answered ``Allow: POST`` (it takes GET too) and a job's path
    ``Allow: GET`` (it takes DELETE): a client reading it never found the others. HEAD goes
    with GET (the app answers HEAD as GET, ``service.app.HeadAsGet``). A mounted app (the
    static files: Starlette's ``StaticFiles``, whose 405 names none) takes GET."""
    # matched as the app's router matched it: inside a mount, ``root_path`` is the mount's
    top = {
        **request.scope,
        "root_path": request.scope.get("app_root_path", request.scope.get("root_path", "")),
    }
    methods: set[str] = set()
    for route in _routes(request.app.router.routes):
        if route.matches(top)[0] is not Match.NONE:
            methods |= getattr(route, "methods", None) or {"GET"}
    if "GET" in methods:
        methods.add("HEAD")
    return sorted(methods)


def _routes(routes) -> Iterator:
    """Every route of ``routes``, an included router's own ones too (FastAPI from 0.16x holds an
    included router as one entry, its ``original_router``; earlier ones copy its routes in)."""
    for route in routes:
        included = getattr(route, "original_router", None)
        yield from _routes(included.routes) if included is not None else (route,)


def install_error_handlers(app: FastAPI) -> None:
    def answer(request: Request, status: int, code: str, detail: str, headers=None):
        return problem(status, code, detail, instance=request.url.path, headers=headers)

    @app.exception_handler(ApiError)
    async def _api_error(request: Request, exc: ApiError):
        return answer(request, exc.status, exc.code, exc.message, exc.headers)

    @app.exception_handler(InputError)
    async def _input_error(request: Request, exc: InputError):
        api = from_input_error(exc)
        return answer(request, api.status, api.code, api.message)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError):
        parts = []
        for item in exc.errors()[:5]:
            where = ".".join(str(p) for p in item.get("loc", ()) if p not in ("body", "query"))
            parts.append(f"{where}: {item.get('msg')}" if where else str(item.get("msg")))
        return answer(
            request, 422, ApiCode.INVALID_PARAMETER, "; ".join(parts) or "invalid request"
        )

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException):
        code = _FRAMEWORK_CODES.get(exc.status_code, ApiCode.HTTP_ERROR)
        message = exc.detail if isinstance(exc.detail, str) else code
        headers = getattr(exc, "headers", None)
        if exc.status_code == 404 and message == "Not Found":
            message = f"no such resource: {request.url.path}"
        if exc.status_code == 405:
            allow = allowed_methods(request)
            headers = {**(headers or {}), "Allow": ", ".join(allow)}
            message = f"{request.method} is not taken at {request.url.path}; it takes " + (
                ", ".join(allow)
            )
        return answer(request, exc.status_code, code, message, headers)

    @app.exception_handler(RedisConnectionError)
    @app.exception_handler(RedisTimeoutError)
    async def _store_down(request: Request, exc: Exception):
        # with an S3 store the records live in Redis: down or restarting is no server bug
        log.warning("the job store did not answer on %s: %s", request.url.path, exc)
        return answer(
            request,
            503,
            ApiCode.STORE_UNAVAILABLE,
            "the job store did not answer; retry shortly",
            {"Retry-After": "5"},
        )

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception):
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return answer(request, 500, FailureCode.INTERNAL, f"internal error ({type(exc).__name__})")


def problem_openapi(schema: dict) -> dict:
    """``schema`` (the app's OpenAPI) with its error responses under ``application/problem+json``:
    FastAPI puts a response's model under the route's media type whatever is sent."""
    ref = {"$ref": "#/components/schemas/Problem"}
    for operations in schema.get("paths", {}).values():
        for operation in operations.values():
            for status, response in operation.get("responses", {}).items():
                content = response.get("content", {})
                if status[:1] in "45" and any(c.get("schema") == ref for c in content.values()):
                    response["content"] = {PROBLEM_MEDIA_TYPE: {"schema": ref}}
    return schema
