"""Shared fixtures. The service stack (a real redis-server, a real worker process, the API under
uvicorn on loopback) starts once per session, only for tests that ask for it."""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest

from tests.service_fixtures import ApiServer, RedisServer, WorkerProcess, redis_settings, running
from worker.settings import Settings

TEST_API_KEY = "test-key-123"
TEST_ADMIN_KEY = "test-admin-key-456"
UPLOAD_LIMIT = 4 * 1024 * 1024
#: the stack's MSLNET_VIEW_POINTS: a job above it is drawn as a view (tests/test_dashboard.py)
VIEW_POINTS = 8_000


@pytest.fixture(scope="session")
def model_path(tmp_path_factory) -> str | None:
    """The shipped model when there is one, else a small seeded untrained checkpoint (plumbing only)."""
    from mslcore.model import DEFAULT_MODEL

    if DEFAULT_MODEL.is_file():
        return None
    import torch

    from mslcore.config import DetectConfig
    from mslcore.model import MSLNet, save_model

    torch.manual_seed(0)
    config = DetectConfig()
    net = MSLNet(config.scales, len(config.features), n_extra=config.extra_width, thin_head=True)
    path = tmp_path_factory.mktemp("model") / "untrained.pt"
    card = {"name": "untrained-test", "version": "0", "threshold": 0.5, "thin": {"threshold": 0.5}}
    save_model(path, net, config, card)
    return str(path)


@dataclass
class Stack:
    settings: Settings
    redis: RedisServer
    worker: WorkerProcess
    api: ApiServer
    client: httpx.Client

    @property
    def storage_root(self) -> Path:
        return self.settings.data_dir


@pytest.fixture(scope="session")
def stack(tmp_path_factory, model_path):
    if shutil.which("redis-server") is None:
        pytest.fail("redis-server is not on PATH: install it (apt-get install redis-server)")
    root = tmp_path_factory.mktemp("stack")
    redis, settings = redis_settings(
        root,
        api_keys=[TEST_API_KEY],
        admin_keys=[TEST_ADMIN_KEY],
        max_upload_bytes=UPLOAD_LIMIT,
        detect_max_points=20_000,
        view_points=VIEW_POINTS,
        detect_wait=60,
        heartbeat_interval=0.5,
        stale_after=60,
        publish_timeout=1.0,
        housekeeping_interval=3600,
        callback_allowed_hosts=["127.0.0.1"],
        callback_secret="test-secret",
        callback_retries=3,
        callback_timeout=2,
        model_path=model_path,
        max_attempts=2,
        task_soft_time_limit=300,
        task_time_limit=330,
        visibility_timeout=600,
    )
    worker = WorkerProcess(settings, root / "worker.log")
    api = ApiServer(settings)
    auth = {"Authorization": f"Bearer {TEST_API_KEY}"}
    with running(api, [worker], [redis], headers=auth) as client:
        yield Stack(settings, redis, worker, api, client)


@pytest.fixture()
def client(stack) -> httpx.Client:
    return stack.client
