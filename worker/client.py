"""What the API process needs from the queue: submit by task name, check the broker. No torch.

The API never imports the task code; it sends ``mslnet.detect`` with the job id by name, with a
bounded publish (``.delay()`` would block while the broker is down).

What goes back to HTTP clients (the ``BrokerUnavailable`` message, ``broker_ok``'s detail) never
names the broker's address; the exception behind it goes to this process's log.
"""

from __future__ import annotations

import base64
import contextlib
import json
import logging
import os
import threading
import time
from pathlib import Path

from worker.app import (
    CALLBACK_TASK,
    DETECT_TASK,
    FINISH_PRIORITY,
    PRIORITY_STEPS,
    TILE_TASK,
    WORK_PRIORITY,
    callback_hold,
    create_celery,
    filesystem_transport_options,
)
from worker.settings import Settings

log = logging.getLogger("mslnet.queue")
REDIS_SCHEMES = ("redis://", "rediss://", "redis+socket://", "unix://")
#: kombu's Redis transport: a queue's list per priority step (the queue's own name for step 0,
#: then the name, this separator and the step: ``worker.app.PRIORITY_STEPS``), the hash of
#: delivered, not yet acknowledged messages and the time each was delivered (its defaults)
_PRIORITY_SEPARATOR = "\x06\x16"
_UNACKED_KEY, _UNACKED_INDEX_KEY = "unacked", "unacked_index"


def _priority_list(queue: str, step: int) -> str:
    """The Redis list of ``queue`` that holds its messages of priority step ``step``."""
    return f"{queue}{_PRIORITY_SEPARATOR}{step}" if step else queue


def callback_key(job_id: str) -> str:
    """How ``held_jobs`` names the callback task of ``job_id``."""
    return f"callback:{job_id}"


def _task_key(payload) -> str | None:
    """What a kombu message payload (dict or JSON) asks for: ``<job id>`` for a detection task,
    ``<job id>:<tile>`` for a tile task, ``callback:<job id>`` for a callback (a retry's message
    too), None for anything else."""
    try:
        if isinstance(payload, (bytes, str)):
            payload = json.loads(payload)
        task = payload.get("headers", {}).get("task")
        if task not in (DETECT_TASK, TILE_TASK, CALLBACK_TASK):
            return None
        body = payload["body"]
        if payload.get("properties", {}).get("body_encoding") == "base64":
            body = base64.b64decode(body)
        args = json.loads(body)[0]
        if task == CALLBACK_TASK:
            return callback_key(str(args[0]))
        return str(args[0]) if task == DETECT_TASK else f"{args[0]}:{int(args[1])}"
    except (ValueError, KeyError, IndexError, TypeError, AttributeError):
        return None


class BrokerUnavailable(RuntimeError):
    """The broker could not be reached within ``MSLNET_PUBLISH_TIMEOUT``."""


class QueueClient:
    """Submits jobs to the worker queue and reports whether the broker answers."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self._app = None
        self._lock = threading.Lock()

    @property
    def app(self):
        with self._lock:
            if self._app is None:
                self._app = create_celery(self.settings)
            return self._app

    def _send(self, task: str, args: list, priority: int, countdown: float | None = None) -> None:
        try:
            self.app.send_task(
                task,
                args=args,
                queue=self.settings.queue,
                countdown=countdown,
                priority=priority,
                retry=True,
                retry_policy={
                    "max_retries": 2,
                    "interval_start": 0.0,
                    "interval_step": 0.3,
                    "interval_max": 0.5,
                },
            )
        except Exception as exc:  # kombu raises OperationalError, redis-py its own errors
            log.warning("sending %s %s failed: %s", task, args, exc)
            if not self.settings.broker_url:  # ``Settings.require_broker`` says what to set
                raise BrokerUnavailable(str(exc)) from exc
            raise BrokerUnavailable("the job queue is unreachable; retry in a few seconds") from exc

    def submit(self, job_id: str) -> None:
        """Queue the detection of a job whose record and input are already in storage."""
        self._send(DETECT_TASK, [job_id], WORK_PRIORITY)

    def submit_assembly(self, job_id: str) -> None:
        """Queue the assembly of a job whose tiles are all done again (the sweep's recovery),
        ahead of new work as its last tile queues it."""
        self._send(DETECT_TASK, [job_id], FINISH_PRIORITY)

    def submit_tile(self, job_id: str, tile: int) -> None:
        """Queue one tile of a job split into tiles again (the sweep's recovery)."""
        self._send(TILE_TASK, [job_id, tile], WORK_PRIORITY)

    def submit_callback(self, job_id: str, countdown: float | None = None) -> None:
        """Queue the delivery of an ended job's callback (the API's cancel, the sweep's
        recovery)."""
        self._send(CALLBACK_TASK, [job_id], FINISH_PRIORITY, countdown)

    def _redis(self, timeout: float):
        import redis

        url = self.settings.require_broker().replace("redis+socket://", "unix://")
        return redis.Redis.from_url(url, socket_connect_timeout=1.0, socket_timeout=timeout)

    def held_jobs(self) -> set[str] | None:
        """The tasks whose message the broker holds (waiting, or delivered and not yet
        acknowledged): job ids, ``<job id>:<tile>`` for tiles and ``callback_key(<job id>)``
        for callbacks; None when it cannot tell (unreachable, or an unknown transport).

        The sweep queues a ``queued`` job (or tile), or a due callback, again when its message
        is not among them. A job's or tile's message delivered over ``MSLNET_STALE_AFTER`` ago
        is not counted: a worker claims a job as it takes it, so one that the record still
        shows queued went to a worker killed before it could (while its pool warmed up), and
        the broker would give it back only after the visibility timeout (two hours). Nor is a
        callback's message delivered over ``callback_hold`` (its countdown and one attempt)
        more than that ago: its worker was killed, main process too, mid-delivery (its
        callback stayed ``pending`` for the visibility timeout). One that instead waited
        behind a job in its worker's pool finds the callback delivered by the copy queued
        again meanwhile, and skips it.
        """
        url = self.settings.broker_url
        if not url:
            return None  # no broker to ask (``broker_ok`` says so)
        try:
            if url.startswith(REDIS_SCHEMES):
                client = self._redis(5.0)
                try:
                    pipe = client.pipeline(transaction=False)
                    queue = self.settings.queue
                    for key in [_priority_list(queue, p) for p in PRIORITY_STEPS]:
                        pipe.lrange(key, 0, -1)
                    pipe.hgetall(_UNACKED_KEY)
                    pipe.zrange(_UNACKED_INDEX_KEY, 0, -1, withscores=True)
                    *waiting, delivered, taken = pipe.execute()
                finally:
                    client.close()
                payloads = [m for messages in waiting for m in messages]
                taken, long_ago = dict(taken), time.time() - self.settings.stale_after
                callbacks_ago = long_ago - callback_hold(self.settings)
                for tag, entry in delivered.items():
                    with contextlib.suppress(ValueError, IndexError):
                        payload = json.loads(entry)[0]
                        key = _task_key(payload) or ""
                        # a callback's retry waits its countdown in the worker that took it
                        since = callbacks_ago if key.startswith("callback:") else long_ago
                        if taken.get(tag, since) >= since:
                            payloads.append(payload)
            elif url.startswith("filesystem"):
                folder = filesystem_transport_options(self.settings)["data_folder_in"]
                payloads = []
                for entry in os.scandir(folder):
                    if entry.name.endswith(f".{self.settings.queue}.msg"):
                        with contextlib.suppress(OSError):
                            payloads.append(Path(entry.path).read_bytes())
            else:
                return None
        except Exception as exc:  # the sweep skips this check until the broker answers
            log.warning("could not list the broker's messages: %s", exc)
            return None
        return {key for p in payloads if (key := _task_key(p)) is not None}

    def broker_ok(self) -> tuple[bool, str]:
        """(reachable, detail) within about one second; the detail names no address. An API
        started without a broker (plain ``uvicorn service.app:create_app --factory``, where
        ``mslnet api`` refuses to start) is not ready, and says what to set."""
        try:
            url = self.settings.require_broker()
        except RuntimeError as exc:
            return False, str(exc)
        try:
            if url.startswith(REDIS_SCHEMES):
                client = self._redis(1.0)
                try:
                    client.ping()
                finally:
                    client.close()
            else:
                with self.app.connection_for_write() as connection:
                    connection.ensure_connection(max_retries=1, timeout=1.0)
        except Exception as exc:
            log.warning("the broker does not answer: %s", exc)
            return False, f"the broker does not answer ({type(exc).__name__})"
        return True, "ok"
