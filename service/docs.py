"""``/docs``: Swagger UI from this server's own files (``static/vendor/swagger-ui``), no CDN.

The dashboard keeps its API key in this origin's storage, so no script from another host may run
here. FastAPI's default ``/docs`` loads Swagger UI from a CDN; this page is FastAPI's own
``get_swagger_ui_html`` pointed at the vendored copy, under a policy of its own that allows its
inline start-up script by hash. ReDoc has no local copy, so ``/redoc`` is off.
"""

from __future__ import annotations

from fastapi import FastAPI
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import HTMLResponse

from service.security import content_security_policy, script_hashes

SWAGGER = "/static/vendor/swagger-ui"


def swagger_page(app: FastAPI) -> tuple[str, str]:
    """(the docs page's HTML, its Content-Security-Policy)."""
    page = get_swagger_ui_html(
        openapi_url=app.openapi_url,
        title=f"{app.title} - API",
        swagger_js_url=f"{SWAGGER}/swagger-ui-bundle.js",
        swagger_css_url=f"{SWAGGER}/swagger-ui.css",
        swagger_favicon_url=f"{SWAGGER}/favicon-32x32.png",
        # no badge fetched from the public validator (validator.swagger.io)
        swagger_ui_parameters={"validatorUrl": None},
    )
    html = page.body.decode()
    return html, content_security_policy(scripts=script_hashes(html))


def install_docs(app: FastAPI) -> None:
    """Serve ``/docs`` (the app must be created with ``docs_url=None, redoc_url=None``)."""
    html, csp = swagger_page(app)

    @app.get("/docs", include_in_schema=False)
    def docs() -> HTMLResponse:
        return HTMLResponse(html, headers={"Content-Security-Policy": csp})
