"""``/docs``: Swagger UI from this server's own files, no CDN.

The dashboard keeps its API key in this origin's storage, so no script from another host may run
here. FastAPI's default ``/docs`` loads Swagger UI from a CDN; this page is FastAPI's own
``get_swagger_ui_html`` pointed at the Swagger UI 5 files the ``fastapi-offline`` package ships
(served from the installed package at ``/static/swagger-ui``), under a policy of its own that
allows its inline start-up script by hash. ``/redoc`` is off (one documentation page is enough).
"""

from __future__ import annotations

from importlib import resources

from fastapi import FastAPI
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles

from service.errors import RangeProblems
from service.security import content_security_policy, script_hashes

SWAGGER = "/static/swagger-ui"


def swagger_page(app: FastAPI) -> tuple[str, str]:
    """(the docs page's HTML, its Content-Security-Policy)."""
    page = get_swagger_ui_html(
        openapi_url=app.openapi_url,
        title=f"{app.title} - API",
        swagger_js_url=f"{SWAGGER}/swagger-ui-bundle.js",
        swagger_css_url=f"{SWAGGER}/swagger-ui.css",
        swagger_favicon_url=f"{SWAGGER}/favicon.png",
        # no badge fetched from the public validator (validator.swagger.io)
        swagger_ui_parameters={"validatorUrl": None},
    )
    html = page.body.decode()
    return html, content_security_policy(scripts=script_hashes(html))


def install_docs(app: FastAPI) -> None:
    """Serve ``/docs`` and its Swagger UI files (the app must be created with
    ``docs_url=None, redoc_url=None``, and this called before ``/static`` is mounted)."""
    html, csp = swagger_page(app)
    files = StaticFiles(directory=str(resources.files("fastapi_offline") / "static"))
    app.mount(SWAGGER, RangeProblems(files), name="swagger-ui")

    @app.get("/docs", include_in_schema=False)
    def docs() -> HTMLResponse:
        return HTMLResponse(html, headers={"Content-Security-Policy": csp})
