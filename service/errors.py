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
from http import HTTPStatus

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from mslcore.errors import InputError

log = logging.getLogger("mslnet.service")

PROBLEM_MEDIA_TYPE = "application/problem+json"
#: the ``type`` of a problem is this followed by its code
PROBLEM_TYPE_BASE = "/problems/"

# InputError codes of files that cannot be parsed -> 400; the rest (readable but unusable) -> 422.
UNPARSEABLE = frozenset({"unreadable", "truncated", "empty", "bad_shape", "not_found"})
UNSUPPORTED = frozenset({"unknown_format"})


class ApiError(Exception):
    """An error answer: its status, machine ``code``, one-line ``message`` (the problem's
    ``detail``) and headers (Retry-After, WWW-Authenticate, ...)."""

    def __init__(self, status: int, code: str, message: str, headers: dict | None = None) -> None:
        super().__init__(message)
        self.status, self.code, self.message, self.headers = status, code, message, headers or {}


def from_input_error(error: InputError) -> ApiError:
    if error.code in UNSUPPORTED:
        return ApiError(415, error.code, str(error))
    if error.code in UNPARSEABLE:
        return ApiError(400, error.code, str(error))
    return ApiError(422, error.code, str(error))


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


_STATUS_CODES = {
    400: "bad_request",
    401: "unauthorized",
    404: "not_found",
    405: "method_not_allowed",
    409: "conflict",
    413: "too_large",
    415: "unsupported_media_type",
    429: "too_many_requests",
    503: "unavailable",
}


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
        return answer(request, 422, "invalid_parameter", "; ".join(parts) or "invalid request")

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException):
        code = _STATUS_CODES.get(exc.status_code, "http_error")
        message = exc.detail if isinstance(exc.detail, str) else code
        if exc.status_code == 404 and message == "Not Found":
            message = f"no such resource: {request.url.path}"
        return answer(request, exc.status_code, code, message, getattr(exc, "headers", None))

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception):
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return answer(request, 500, "internal", f"internal error ({type(exc).__name__})")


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
