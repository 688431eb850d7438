"""The FastAPI application: ``create_app(settings)``; ``uvicorn service.app:create_app --factory``."""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import time
from importlib import resources
from pathlib import Path

import anyio
from fastapi import FastAPI
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool

import mslcore
from service import housekeeping
from service.docs import install_docs
from service.errors import (
    ProblemFileResponse,
    RangeProblems,
    code_table,
    install_error_handlers,
    problem_openapi,
)
from service.jobs import JobService
from service.metrics import Metrics
from service.routes import router, v1
from service.security import SecurityHeaders, content_security_policy, script_hashes
from worker.client import QueueClient
from worker.settings import Settings, get_settings
from worker.storage import open_storage

log = logging.getLogger("mslnet.service")
STATIC_DIR = Path(__file__).with_name("static")
#: the response headers a page of another origin (``MSLNET_CORS_ORIGINS``) may read past the
#: ones every browser shows (Content-Type, Content-Length, Last-Modified, ...): without
#: Content-Disposition it cannot name a download as the server does, and without Content-Range
#: and Accept-Ranges it cannot resume one
EXPOSED_HEADERS = [
    "Location",
    "Retry-After",
    "X-Mslnet-Job",
    "ETag",
    "Link",
    "Content-Disposition",
    "Content-Range",
    "Accept-Ranges",
]

DESCRIPTION = """Sharp-feature detection on point clouds (MSL-Net) as a job service.

Submit a cloud with `POST /v1/jobs`, poll `GET /v1/jobs/{id}`, download `GET /v1/jobs/{id}/result`.
Small clouds: `POST /v1/detect` answers the result directly. Errors are always RFC 9457 problem
documents (`application/problem+json`: `type`, `title`, `status`, `detail`, `instance` and our
`code`). `GET /v1/jobs/{id}` answers an `ETag` (send `If-None-Match` to get 304 while the job is
unchanged); `GET /v1/jobs` pages with `limit` and `cursor` (`next_cursor`, `Link: rel="next"`).
When the server has API keys configured, send `Authorization: Bearer <key>` (or `X-API-Key`);
without keys the API is open.

## Error codes

Every error answer's `code` (also a failed job's `error.code`), with the status it answers:

""" + code_table()


def model_card(settings: Settings) -> dict[str, str]:
    """The model's name and version from its card (JSON next to the checkpoint), torch-free."""
    candidates = []
    if settings.model_path:
        candidates.append(Path(settings.model_path).with_suffix(".json"))
    with contextlib.suppress(Exception):
        candidates += sorted(Path(str(resources.files("mslcore") / "weights")).glob("*.json"))
    for path in candidates:
        with contextlib.suppress(OSError, ValueError):
            card = json.loads(path.read_text())
            if isinstance(card, dict) and "name" in card:
                return {"name": str(card["name"]), "version": str(card.get("version", "0"))}
    return {"name": "unknown", "version": "unknown"}


class RequestMetrics:
    """ASGI middleware counting requests per route template, status and latency."""

    def __init__(self, app, metrics: Metrics) -> None:
        self.app, self.metrics = app, metrics

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        start, status = time.perf_counter(), [500]

        async def send_status(message):
            if message["type"] == "http.response.start":
                status[0] = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_status)
        finally:
            route = scope.get("route")
            template = getattr(route, "path", None) or "unmatched"
            self.metrics.observe_request(
                scope["method"], template, status[0], time.perf_counter() - start
            )


class HeadAsGet:
    """ASGI middleware: HEAD of a path is answered as GET would answer it, without the body
    (RFC 9110, 9.3.2). FastAPI's routes take only the methods they declare, so HEAD was 405
    everywhere: ``curl -I``, a download manager's look at a result's size, a monitor's probe.

    The app runs the GET; its body is dropped, and once the status, the headers and the first
    body message are through, the app's ``receive`` says the client is gone, so a download
    stops there (Starlette's responses stop on a disconnect) instead of reading a file or an
    object store's stream to its end for nothing. A path that takes no GET stays 405.
    """

    def __init__(self, app) -> None:
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or scope["method"] != "HEAD":
            return await self.app(scope, receive, send)
        answered = anyio.Event()
        asked = False

        async def send_head(message):
            if message["type"] == "http.response.start":
                await send(message)
            elif message["type"] == "http.response.body" and not answered.is_set():
                answered.set()
                await send({"type": "http.response.body", "body": b"", "more_body": False})

        async def receive_head():
            nonlocal asked
            if not asked:  # the request's (empty) body
                asked = True
                return await receive()
            await answered.wait()
            return {"type": "http.disconnect"}

        await self.app({**scope, "method": "GET"}, receive_head, send_head)


class App(FastAPI):
    """FastAPI with the security headers outside every other layer, so that even the 500s that
    Starlette's outermost ServerErrorMiddleware writes carry them, and HEAD answered as GET
    (``HeadAsGet``); its OpenAPI documents the error answers as the problem documents they are."""

    def build_middleware_stack(self):
        return SecurityHeaders(HeadAsGet(super().build_middleware_stack()), dashboard_policy())

    def openapi(self) -> dict:
        return problem_openapi(super().openapi())


def dashboard_policy() -> str:
    """The Content-Security-Policy of every response but ``/docs``: the dashboard's page may run
    its inline import map (allowed by its hash) and this origin's files, nothing else."""
    page = STATIC_DIR / "index.html"
    return content_security_policy(
        scripts=script_hashes(page.read_text()) if page.is_file() else []
    )


async def _housekeeping_loop(app: FastAPI) -> None:
    settings = app.state.settings
    while True:
        try:
            await run_in_threadpool(
                housekeeping.sweep, settings, app.state.storage, app.state.queue
            )
        except Exception:
            log.exception("housekeeping failed")
        await asyncio.sleep(settings.housekeeping_interval)


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or get_settings()
    settings.allow_points()
    storage = open_storage(settings)
    queue = QueueClient(settings)
    metrics = Metrics(storage)

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        task = asyncio.create_task(_housekeeping_loop(app))
        try:
            yield
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task

    app = App(
        title="mslnet",
        version=mslcore.__version__,
        description=DESCRIPTION,
        lifespan=lifespan,
        docs_url=None,  # install_docs: Swagger UI from our own files
        redoc_url=None,
    )
    app.state.settings, app.state.storage, app.state.queue = settings, storage, queue
    app.state.jobs, app.state.metrics = JobService(settings, storage, queue), metrics
    app.state.model_card = model_card(settings)
    install_error_handlers(app)
    app.include_router(router)
    app.include_router(v1)
    if settings.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.cors_origins,
            allow_methods=["*"],
            allow_headers=["*"],
            expose_headers=EXPOSED_HEADERS,
        )
    app.add_middleware(RequestMetrics, metrics=metrics)
    install_docs(app)

    @app.get("/", include_in_schema=False)
    def index():
        page = STATIC_DIR / "index.html"
        if page.is_file():
            return ProblemFileResponse(page)
        return JSONResponse(
            {
                "service": "mslnet",
                "version": mslcore.__version__,
                "docs": "/docs",
                "jobs": "/v1/jobs",
                "info": "/v1/info",
            }
        )

    if STATIC_DIR.is_dir():
        from fastapi.staticfiles import StaticFiles

        app.mount("/static", RangeProblems(StaticFiles(directory=STATIC_DIR)), name="static")
    return app
