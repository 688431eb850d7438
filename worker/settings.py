"""Deployment settings: one pydantic-settings class, read once (``get_settings``), passed down.

Every variable is read from the environment with the prefix ``MSLNET_`` (or from a ``.env`` file in
the working directory). Lists are comma-separated. Durations are seconds.

| Variable | Default | Meaning |
|---|---|---|
| `MSLNET_DATA_DIR` | `$XDG_DATA_HOME/mslnet` (`~/.local/share/mslnet`) | Storage root: job records, inputs, results, worker heartbeats. Shared by API and workers (a shared volume across machines). |
| `MSLNET_STORAGE_URL` | *(unset)* | Where job files and records live: unset, in `MSLNET_DATA_DIR` (a volume every API and worker process sees); `s3://bucket/prefix`, files in that S3-compatible store (`AWS_ENDPOINT_URL`, `AWS_ACCESS_KEY_ID`, `AWS_SECRET_ACCESS_KEY`, `AWS_REGION`) and records in the broker's Redis (which must then persist), so machines share nothing else; `MSLNET_DATA_DIR` then holds each process' local copies. |
| `MSLNET_BROKER_URL` | *(unset)* | Celery broker, e.g. `redis://redis:6379/0`. Unset: `mslnet serve` starts its own `redis-server` (or falls back to kombu's filesystem transport); `mslnet worker` and the API then require it. |
| `MSLNET_QUEUE` | `mslnet` | Name of the Celery queue the jobs go through. |
| `MSLNET_API_KEYS` | *(empty)* | Accepted API keys (`Authorization: Bearer <key>` or `X-API-Key`). Empty = the API is open to anyone who can reach it. |
| `MSLNET_ADMIN_KEYS` | *(empty)* | Operator keys: they see, download, cancel and delete every tenant's jobs. Each key of `MSLNET_API_KEYS` is a tenant: its jobs (and its `Idempotency-Key`s) are its own, and other keys get 404 for them and never see them listed. With keys set, only admin keys read `/metrics`. |
| `MSLNET_MAX_UPLOAD_BYTES` | `536870912` (512 MiB) | Largest accepted upload; larger bodies are cut off with 413. |
| `MSLNET_MAX_POINTS` | `20000000` | Largest accepted point count (422 above it). Above 100,000,000 it raises the readers' own limit too (memory: about 38 MB per million points past one tile with float32 coordinates, as PLY and LAS/LAZ are held, 50 with float64 ones, as E57 and text; 5.1 GB at 100M). |
| `MSLNET_MAX_QUEUED` | `1000` | Jobs allowed in `queued` at once; more answer 429 with `Retry-After`. |
| `MSLNET_DETECT_MAX_POINTS` | `200000` | Largest cloud `POST /v1/detect` accepts (bigger clouds: use `/v1/jobs`). |
| `MSLNET_DETECT_WAIT` | `30` | How long `POST /v1/detect` waits for the result before answering 202 with the job. |
| `MSLNET_RESULT_TTL` | `86400` | Seconds a finished job and its files are kept; then files are deleted and the job reads `expired` (410) for one more TTL, then it is gone (404). |
| `MSLNET_CORS_ORIGINS` | *(empty)* | Origins allowed by CORS (e.g. `http://localhost:3000`); `*` allows all; empty = no CORS headers. Their pages may read `Location`, `Retry-After`, `ETag`, `Link`, `X-Mslnet-Job`, `Content-Disposition`, `Content-Range` and `Accept-Ranges`. |
| `MSLNET_CALLBACK_ALLOWED_HOSTS` | *(empty)* | Host names (or `host:port`) a job's `callback_url` may point to. Empty = callbacks refused (422). |
| `MSLNET_CALLBACK_SECRET` | *(empty)* | HMAC-SHA256 key for the `X-Mslnet-Signature` header of callbacks (`sha256=<hex>` of `"<timestamp>.<body>"`). |
| `MSLNET_CALLBACK_RETRIES` | `5` | Delivery attempts of a callback after the first, after a network error, a 5xx, 408, 425 or 429; backoff doubles from 1 s. Any other answer fails the callback at once: a redirect (never followed; `callback_state` says where it pointed), another 4xx. |
| `MSLNET_CALLBACK_TIMEOUT` | `10` | Seconds a callback may wait for each read; an attempt not answered in full within this plus 5 s is stopped and counts as failed. |
| `MSLNET_TASK_SOFT_TIME_LIMIT` | `3300` | Seconds after which a job is stopped and marked failed (`timeout`); 0 = none. |
| `MSLNET_TASK_TIME_LIMIT` | `3600` | Hard limit: the worker process running the job is killed and the job marked failed (`timeout`). |
| `MSLNET_VISIBILITY_TIMEOUT` | `7200` | Redis redelivers an unacknowledged job after this long; kept above the hard limit. |
| `MSLNET_MAX_ATTEMPTS` | `2` | Runs of one job (after a worker crash) before it is marked failed (`worker_lost`). |
| `MSLNET_STALE_AFTER` | `120` | A `running` job whose worker has not updated it for this long is queued again (while attempts remain, else failed `worker_lost`); a `queued` job this old whose message the broker lost is queued again, and so is the callback of a job that ended this long ago whose message the broker lost. |
| `MSLNET_HEARTBEAT_INTERVAL` | `5` | Seconds between worker heartbeats (job records and `workers/`). |
| `MSLNET_WORKER_CONCURRENCY` | `1` | Jobs one `mslnet worker` runs at once (prefork processes). |
| `MSLNET_TORCH_THREADS` | `0` | torch threads per job; 0 = CPU cores ÷ concurrency. |
| `MSLNET_MAX_TASKS_PER_CHILD` | `50` | A worker process is replaced after this many jobs (bounds memory growth). |
| `MSLNET_MAX_MEMORY_PER_CHILD_MB` | `0` | Replace a worker process after a job once its resident memory exceeds this (0 = off). |
| `MSLNET_DEVICE` | `cpu` | torch device of the detection (`cpu` or `cuda`). |
| `MSLNET_MODEL_PATH` | *(unset)* | A model checkpoint to use instead of the shipped one. One that cannot be loaded (missing, not a checkpoint), like an `MSLNET_DEVICE` that cannot be used, stops `mslnet worker` and `mslnet serve` before they start, one line naming it, exit 2. |
| `MSLNET_TILE_POINTS` | `1000000` | A job of more points is split into tiles of at most this many, each its own task that any worker may take, then assembled (labels equal `mslnet detect --tile-points` of the same size); smaller jobs are one task. With many workers, a lower value spreads mid-size scans over more of them. |
| `MSLNET_VIEW_POINTS` | `1000000` | The most points the dashboard draws of one job: a larger job also writes a view (`GET /v1/jobs/{id}/view`) of every sharp point, up to half of it, and an even sample of the rest, so the browser loads tens of MB, not the whole result. |
| `MSLNET_PUBLISH_TIMEOUT` | `3` | Seconds the API tries to reach the broker before answering 503 with `Retry-After`. |
| `MSLNET_HOUSEKEEPING_INTERVAL` | `30` | Seconds between the API's sweeps (expiry, jobs whose worker or message is gone). |
| `MSLNET_UPLOAD_IDLE_TIMEOUT` | `30` | An upload that sends no byte for this long is answered 408 (`upload_timeout`) and its partial file deleted. |
| `MSLNET_UPLOAD_TIMEOUT` | `900` | The most one upload may take from its first body read to its last (408 past it); 900 s lets 512 MiB through at 0.6 MB/s. |
"""

from __future__ import annotations

import math
import os
from functools import lru_cache
from pathlib import Path
from typing import Annotated

from pydantic import Field, ValidationError, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from mslcore.config import DetectConfig


def default_data_dir() -> Path:
    base = os.environ.get("XDG_DATA_HOME") or os.path.join(
        os.path.expanduser("~"), ".local", "share"
    )
    return Path(base) / "mslnet"


CommaList = Annotated[list[str], NoDecode]


class Settings(BaseSettings):
    """Deployment settings of the API and the workers (see the module docstring for the table)."""

    model_config = SettingsConfigDict(env_prefix="MSLNET_", env_file=".env", extra="ignore")

    data_dir: Path = Field(default_factory=default_data_dir)
    storage_url: str | None = None
    broker_url: str | None = None
    queue: str = "mslnet"

    api_keys: CommaList = Field(default_factory=list)
    admin_keys: CommaList = Field(default_factory=list)
    max_upload_bytes: int = 512 * 1024 * 1024
    max_points: int = 20_000_000
    max_queued: int = 1000
    detect_max_points: int = 200_000
    detect_wait: float = 30.0
    result_ttl: float = 86_400.0
    cors_origins: CommaList = Field(default_factory=list)

    callback_allowed_hosts: CommaList = Field(default_factory=list)
    callback_secret: str = ""
    callback_retries: int = 5
    callback_timeout: float = 10.0

    task_soft_time_limit: float = 3300.0
    task_time_limit: float = 3600.0
    visibility_timeout: float = 7200.0
    max_attempts: int = 2
    stale_after: float = 120.0
    heartbeat_interval: float = 5.0
    worker_concurrency: int = 1
    torch_threads: int = 0
    max_tasks_per_child: int = 50
    max_memory_per_child_mb: int = 0
    device: str = "cpu"
    model_path: str | None = None

    tile_points: int = DetectConfig.tile_points  # one default for the CLI and the service
    view_points: int = 1_000_000
    publish_timeout: float = 3.0
    housekeeping_interval: float = 30.0

    upload_idle_timeout: float = 30.0
    upload_timeout: float = 900.0

    @field_validator(
        "api_keys", "admin_keys", "cors_origins", "callback_allowed_hosts", mode="before"
    )
    @classmethod
    def _split_commas(cls, value):
        if isinstance(value, str):
            return [item.strip() for item in value.split(",") if item.strip()]
        return value

    @field_validator(
        "max_upload_bytes",
        "max_points",
        "detect_max_points",
        "result_ttl",
        "callback_timeout",
        "max_attempts",
        "stale_after",
        "heartbeat_interval",
        "worker_concurrency",
        "max_tasks_per_child",
        "publish_timeout",
        "housekeeping_interval",
        "upload_idle_timeout",
        "upload_timeout",
    )
    @classmethod
    def _above_zero(cls, value, info):
        # 0, negative or NaN: every upload refused (408, 413, 422) or a sweep without a pause
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{info.field_name} must be a number above 0, got {value}")
        return value

    @field_validator(
        "max_queued",
        "detect_wait",
        "callback_retries",
        "task_soft_time_limit",
        "task_time_limit",
        "torch_threads",
        "max_memory_per_child_mb",
    )
    @classmethod
    def _zero_or_more(cls, value, info):
        if not (math.isfinite(value) and value >= 0):
            raise ValueError(f"{info.field_name} must be a number >= 0, got {value}")
        return value

    @field_validator("tile_points", "view_points")
    @classmethod
    def _at_least_a_thousand(cls, value, info):
        if value < 1_000:
            raise ValueError(f"{info.field_name} must be >= 1000, got {value}")
        return value

    @field_validator("visibility_timeout")
    @classmethod
    def _above_hard_limit(cls, value, info):
        hard = info.data.get("task_time_limit", 0.0)
        if value <= hard:
            raise ValueError(
                f"visibility_timeout ({value}) must exceed task_time_limit ({hard}), "
                "or Redis redelivers jobs that are still running"
            )
        return value

    def allow_points(self) -> None:
        """Let this process' readers take clouds of up to ``max_points`` where that is above
        mslcore's own limit (``mslcore.io.MAX_POINTS``); below it, the API refuses larger
        uploads itself (``too_many_points``), before any reader runs."""
        from mslcore import io

        io.set_max_points(max(self.max_points, io.MAX_POINTS))

    def require_broker(self) -> str:
        """The broker URL, or a one-line error saying how to configure it."""
        if not self.broker_url:
            raise RuntimeError(
                "MSLNET_BROKER_URL is not set: point it at Redis (redis://host:6379/0), "
                "or use `mslnet serve`, which starts its own broker"
            )
        return self.broker_url


class SettingsError(ValueError):
    """A setting of the environment (or ``.env``) that cannot be taken: one line naming the
    variable, for the command that starts the API or a worker to print before it starts."""


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """The process' settings, read from the environment once; ``SettingsError`` when one is
    not valid (pydantic's own report is several lines, with a link)."""
    try:
        return Settings()
    except ValidationError as exc:
        first = exc.errors()[0]
        name = "MSLNET_" + str(first["loc"][0] if first["loc"] else "").upper()
        reason = str(first["msg"]).removeprefix("Value error, ")
        raise SettingsError(f"{name}={first.get('input')!r} is not valid: {reason}") from None
