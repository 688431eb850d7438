"""Job-end callbacks: POST the job record to the client's ``callback_url``, signed, allow-listed.

- Hosts: only those in ``MSLNET_CALLBACK_ALLOWED_HOSTS`` (``host`` or ``host:port``), checked when
  the job is submitted and again before every delivery; redirects are not followed, so an
  allowed host cannot bounce the request to an internal address.
- Signature: ``X-Mslnet-Signature: sha256=<hex>``, the HMAC-SHA256 under ``MSLNET_CALLBACK_SECRET``
  of ``"<X-Mslnet-Timestamp>.<body>"``; receivers recompute it and reject stale timestamps.
- Retries: the ``mslnet.callback`` task retries a failed delivery with doubling backoff when
  trying again may help (a network error, a 5xx, ``RETRIED_STATUSES``); any other answer is
  permanent (``DeliveryError.permanent``): a redirect (never followed, and it will not change),
  a 4xx, a URL the allow-list refuses. It fails at once, with the reason.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import time
from urllib.parse import urlsplit

import httpx

from worker.jobs import JobRecord, public_record
from worker.settings import Settings

SIGNATURE_HEADER = "X-Mslnet-Signature"
TIMESTAMP_HEADER = "X-Mslnet-Timestamp"
EVENT_HEADER = "X-Mslnet-Event"
#: the 4xx answers that ask to be tried again later (like every 5xx)
RETRIED_STATUSES = frozenset({408, 425, 429})


class DeliveryError(RuntimeError):
    """A callback could not be delivered (network error or a non-2xx answer); ``permanent``
    when trying again cannot help."""

    def __init__(self, message: str, *, permanent: bool = False) -> None:
        super().__init__(message)
        self.permanent = permanent


def retried(status: int) -> bool:
    """Whether a callback answered ``status`` (not 2xx) may be delivered on another try."""
    return status >= 500 or status in RETRIED_STATUSES


def _answer_error(response: httpx.Response) -> DeliveryError:
    """Why the non-2xx ``response`` is not a delivery, in one line."""
    status = response.status_code
    if 300 <= status < 400:
        location = response.headers.get("location")
        where = f"to {_one_line(location)}" if location else "with no Location"
        reason = f"the callback host redirected ({status}) {where}; redirects are not followed"
    else:
        reason = f"the callback answered {status}"
    return DeliveryError(reason, permanent=not retried(status))


def _one_line(text: str, limit: int = 200) -> str:
    """``text`` with its control characters shown as ``?``, cut at ``limit`` characters."""
    shown = "".join(ch if ch.isprintable() else "?" for ch in text)
    return shown if len(shown) <= limit else shown[: limit - 3] + "..."


def refusal(url: str, allowed_hosts: list[str]) -> str | None:
    """Why ``url`` may not be called back (None when it may)."""
    if any(ch.isspace() or not ch.isprintable() for ch in url):
        # urlsplit drops tabs and newlines and strips leading blanks, httpx refuses them: such
        # a URL would pass here and then never be delivered
        return "callback_url must not contain spaces or control characters"
    try:
        parts = urlsplit(url)
        port = parts.port
    except ValueError:
        return f"callback_url {url!r} is not a valid URL"
    if parts.scheme not in ("http", "https") or not parts.hostname:
        return "callback_url must be an http:// or https:// URL with a host"
    if parts.username or parts.password:
        return "callback_url must not carry credentials"
    if not allowed_hosts:
        return "callbacks are disabled on this server (MSLNET_CALLBACK_ALLOWED_HOSTS is empty)"
    host = parts.hostname.lower()
    port = port or (443 if parts.scheme == "https" else 80)
    allowed = {entry.lower() for entry in allowed_hosts}
    if host in allowed or f"{host}:{port}" in allowed:
        return None
    return f"callback host {host!r} is not in the server's allow-list"


def sign(body: bytes, secret: str, timestamp: str) -> str:
    digest = hmac.new(secret.encode(), timestamp.encode() + b"." + body, hashlib.sha256)
    return "sha256=" + digest.hexdigest()


def deliver(record: JobRecord, settings: Settings) -> int:
    """POST the job record to its callback URL once; returns the HTTP status, raises DeliveryError."""
    url = record.callback_url
    if not url:
        raise DeliveryError("the job has no callback_url", permanent=True)
    reason = refusal(url, settings.callback_allowed_hosts)
    if reason:
        raise DeliveryError(reason, permanent=True)
    body = json.dumps(public_record(record), separators=(",", ":")).encode()
    timestamp = str(int(time.time()))
    headers = {
        "Content-Type": "application/json",
        "User-Agent": "mslnet-callback",
        TIMESTAMP_HEADER: timestamp,
        EVENT_HEADER: f"job.{record.state}",
    }
    if settings.callback_secret:
        headers[SIGNATURE_HEADER] = sign(body, settings.callback_secret, timestamp)
    try:
        response = httpx.post(
            url,
            content=body,
            headers=headers,
            timeout=settings.callback_timeout,
            follow_redirects=False,
        )
    except (httpx.HTTPError, httpx.InvalidURL) as exc:
        raise DeliveryError(f"{type(exc).__name__}: {exc}") from exc
    if not 200 <= response.status_code < 300:
        raise _answer_error(response)
    return response.status_code
