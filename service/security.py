"""Security headers on every response the app sends.

The dashboard keeps an API key in the browser, so its origin runs only its own files: the
Content-Security-Policy allows scripts, styles, images and connections from this origin alone
(plus the inline scripts a page lists by hash, and ``data:`` images: the dashboard's empty
favicon), no plugins, no ``<base>``, no framing by any site. ``X-Content-Type-Options: nosniff``
keeps a downloaded result from being run as a script, ``Referrer-Policy: no-referrer`` keeps job
URLs out of other sites' logs, ``X-Frame-Options: DENY`` is ``frame-ancestors 'none'`` for old
browsers.

A response that sets its own ``Content-Security-Policy`` (``/docs``) keeps it; the middleware
adds only the headers a response lacks.
"""

from __future__ import annotations

import base64
import hashlib
import re

INLINE_SCRIPT = re.compile(r"<script(?![^>]*\bsrc=)[^>]*>(.*?)</script>", re.S | re.I)


def script_hashes(html: str) -> list[str]:
    """CSP sources (``'sha256-...'``) of the inline scripts of ``html``, exactly as written."""
    return [
        "'sha256-" + base64.b64encode(hashlib.sha256(body.encode()).digest()).decode() + "'"
        for body in INLINE_SCRIPT.findall(html)
    ]


def content_security_policy(
    scripts: list[str] = (), styles: list[str] = (), images: list[str] = ("data:",)
) -> str:
    """The policy: this origin only, plus the given extra sources of scripts, styles, images."""
    directives = {
        "default-src": ["'self'"],
        "script-src": ["'self'", *scripts],
        "style-src": ["'self'", *styles],
        "img-src": ["'self'", *images],
        "object-src": ["'none'"],
        "base-uri": ["'none'"],
        "form-action": ["'self'"],
        "frame-ancestors": ["'none'"],
    }
    return "; ".join(f"{name} {' '.join(sources)}" for name, sources in directives.items())


class SecurityHeaders:
    """ASGI middleware: adds ``headers`` to every HTTP response that does not set them itself."""

    def __init__(self, app, csp: str) -> None:
        self.app = app
        self.headers = [
            (b"content-security-policy", csp.encode()),
            (b"x-content-type-options", b"nosniff"),
            (b"referrer-policy", b"no-referrer"),
            (b"x-frame-options", b"DENY"),
        ]

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)

        async def send_with_headers(message):
            if message["type"] == "http.response.start":
                present = {name.lower() for name, _ in message.get("headers", ())}
                extra = [(n, v) for n, v in self.headers if n not in present]
                message = {**message, "headers": [*message.get("headers", ()), *extra]}
            await send(message)

        await self.app(scope, receive, send_with_headers)
