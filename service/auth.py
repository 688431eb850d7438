"""Optional API-key auth and tenants.

Keys come from ``MSLNET_API_KEYS`` (tenants) and ``MSLNET_ADMIN_KEYS`` (operators); none
configured means the API is open. A job belongs to the key that created it: other tenants' keys
see it nowhere (404, as if it did not exist); admin keys see every job. Records name their
owner by a hash of the key, never the key itself.
"""

from __future__ import annotations

import hashlib
import hmac
from typing import NamedTuple

from fastapi import Request

from service.errors import ApiCode, ApiError


class Caller(NamedTuple):
    """Who calls: ``owner`` names their jobs (None on an open API), ``admin`` sees all jobs."""

    owner: str | None
    admin: bool

    def may_see(self, owner: str | None) -> bool:
        return self.admin or owner == self.owner


OPEN = Caller(None, True)  # no keys configured: one tenant, everything visible


def owner_of(key: str) -> str:
    """The tenant name of an API key: a hash, so job records never hold keys."""
    return hashlib.sha256(key.encode()).hexdigest()[:32]


def presented_key(request: Request) -> str | None:
    header = request.headers.get("authorization", "")
    if header.lower().startswith("bearer "):
        return header[7:].strip()
    return request.headers.get("x-api-key")


def _matches(key: str, keys: list[str]) -> bool:
    return any(hmac.compare_digest(key.encode(), k.encode()) for k in keys)


def key_holder(request: Request, keys: list[str], admin_keys: list[str] = ()) -> Caller | None:
    """The caller when the request holds a valid key (``OPEN`` when no keys are configured), else
    None: for answers that go to anyone but say more to key holders (``/readyz``)."""
    try:
        return check_api_key(request, keys, admin_keys)
    except ApiError:
        return None


def check_admin_key(request: Request, keys: list[str], admin_keys: list[str] = ()) -> Caller:
    """The caller if it holds an admin key (anyone when no keys are configured): 401 without a
    valid key, 403 with a tenant's."""
    caller = check_api_key(request, keys, admin_keys)
    if not caller.admin:
        raise ApiError(ApiCode.FORBIDDEN, "this needs an admin key (one of MSLNET_ADMIN_KEYS)")
    return caller


def check_api_key(request: Request, keys: list[str], admin_keys: list[str] = ()) -> Caller:
    """The caller (``OPEN`` when no keys are configured); raises 401 when keys are set and the
    presented one matches none."""
    if not keys and not admin_keys:
        return OPEN
    key = presented_key(request)
    if key and _matches(key, list(admin_keys)):
        return Caller(owner_of(key), True)
    if key and _matches(key, keys):
        return Caller(owner_of(key), False)
    raise ApiError(
        ApiCode.UNAUTHORIZED,
        "a valid API key is required (Authorization: Bearer <key> or X-API-Key)"
        if not key
        else "the API key is not valid",
        headers={"WWW-Authenticate": "Bearer"},
    )
