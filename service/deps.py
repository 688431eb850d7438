"""Overridable dependencies of the routes (``Annotated`` aliases, replaceable in tests or apps)."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from service.auth import Caller, check_admin_key, check_api_key, key_holder
from service.jobs import JobService
from service.metrics import Metrics
from worker.client import QueueClient
from worker.settings import Settings
from worker.storage import Storage


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_jobs(request: Request) -> JobService:
    return request.app.state.jobs


def get_storage(request: Request) -> Storage:
    return request.app.state.storage


def get_queue(request: Request) -> QueueClient:
    return request.app.state.queue


def get_metrics(request: Request) -> Metrics:
    return request.app.state.metrics


def require_api_key(
    request: Request, settings: Annotated[Settings, Depends(get_settings)]
) -> Caller:
    return check_api_key(request, settings.api_keys, settings.admin_keys)


def optional_api_key(
    request: Request, settings: Annotated[Settings, Depends(get_settings)]
) -> Caller | None:
    return key_holder(request, settings.api_keys, settings.admin_keys)


def require_admin_key(
    request: Request, settings: Annotated[Settings, Depends(get_settings)]
) -> Caller:
    return check_admin_key(request, settings.api_keys, settings.admin_keys)


SettingsDep = Annotated[Settings, Depends(get_settings)]
JobsDep = Annotated[JobService, Depends(get_jobs)]
StorageDep = Annotated[Storage, Depends(get_storage)]
QueueDep = Annotated[QueueClient, Depends(get_queue)]
MetricsDep = Annotated[Metrics, Depends(get_metrics)]
ApiKey = Annotated[Caller, Depends(require_api_key)]
MaybeApiKey = Annotated[Caller | None, Depends(optional_api_key)]
AdminKey = Annotated[Caller, Depends(require_admin_key)]
