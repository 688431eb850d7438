"""Optional API-key auth: keys from ``MSLNET_API_KEYS``; none configured means the API is open."""

from __future__ import annotations

import hmac

from fastapi import Request

from service.errors import ApiError


def presented_key(request: Request) -> str | None:
    header = request.headers.get("authorization", "")
    if header.lower().startswith("bearer "):
        return header[7:].strip()
    return request.headers.get("x-api-key")


def check_api_key(request: Request, keys: list[str]) -> str | None:
    """The caller's key (None when auth is off); raises 401 when keys are set and it matches none."""
    if not keys:
        return None
    key = presented_key(request)
    if key and any(hmac.compare_digest(key.encode(), k.encode()) for k in keys):
        return key
    raise ApiError(
        401,
        "unauthorized",
        "a valid API key is required (Authorization: Bearer <key> or X-API-Key)"
        if not key
        else "the API key is not valid",
        headers={"WWW-Authenticate": "Bearer"},
    )
