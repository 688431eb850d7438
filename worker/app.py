"""The Celery application, configured for long torch jobs.

- ``acks_late`` + ``reject_on_worker_lost``: a job whose worker process dies is redelivered
  (``MSLNET_MAX_ATTEMPTS`` bounds how often) instead of being lost.
- prefetch 1: a worker holds one job per process, never a backlog another worker could run.
- Redis' ``visibility_timeout`` above the hard time limit, so running jobs are not redelivered.
- ``worker_max_tasks_per_child`` / ``worker_max_memory_per_child`` bound memory growth.
- No result backend: our job record (``worker.jobs``) is the truth about a job.
- ``worker_proc_alive_timeout`` of ``POOL_START_TIMEOUT``: a pool process warms up (compiles
  the kernels, ``worker.warmup``) before it reports up; Celery's default 4 s would kill it.
- Redis' ``priority_steps`` (``PRIORITY_STEPS``): each queue is one Redis list per step, and a
  worker takes from the highest (on Redis 0) first. What finishes a job (a tiled job's
  assembly, a callback) is sent at ``FINISH_PRIORITY``, what starts work (a new job, a tile)
  at ``WORK_PRIORITY``: a job whose last tile is done is assembled next, not after every tile
  and job queued since (with two tiled jobs on one worker, the first one's results waited for
  all of the second's tiles). The filesystem broker has no priorities: there its assembly waits
  its turn. One queue, so kombu's ``queue_order_strategy`` (between queues) does not apply.
"""

from __future__ import annotations

from celery import Celery

from worker.settings import Settings

DETECT_TASK = "mslnet.detect"
TILE_TASK = "mslnet.tile"  # one tile of a job split into tiles (``worker.tiled``)
CALLBACK_TASK = "mslnet.callback"
#: Redis' priority lists of a queue (kombu's default steps, named so that ``worker.client``
#: counts every list); a message's priority goes to the step at or below it, and 0 goes first
PRIORITY_STEPS = (0, 3, 6, 9)
#: the priorities of what finishes a job, and of what starts work (``worker.app``'s docstring)
FINISH_PRIORITY, WORK_PRIORITY = 0, 6
#: seconds a callback attempt may run past ``MSLNET_CALLBACK_TIMEOUT`` before it is stopped
#: (then as much again before its hard limit kills it)
CALLBACK_MARGIN = 5.0
#: the longest countdown of a callback's retry (doubling from 1 s)
CALLBACK_BACKOFF_MAX = 300.0


def callback_hold(settings: Settings) -> float:
    """The longest a live worker holds a callback's message it has taken: its countdown (a
    retry's, up to ``CALLBACK_BACKOFF_MAX``), then one attempt up to its hard time limit. A
    message unacknowledged longer is a dead worker's (``worker.client.QueueClient.held_jobs``)."""
    retries = settings.callback_retries
    backoff = min(2.0 ** (retries - 1), CALLBACK_BACKOFF_MAX) if retries else 0.0
    return backoff + settings.callback_timeout + 2 * CALLBACK_MARGIN


#: seconds a new pool process may take to load the model and warm up before Celery kills it
#: (a cold compilation takes about 18 s on two idle cores; several processes compile at once).
POOL_START_TIMEOUT = 600.0


def filesystem_transport_options(settings: Settings) -> dict:
    folder = settings.data_dir / "queue"
    (folder / "processed").mkdir(parents=True, exist_ok=True)
    return {
        "data_folder_in": str(folder),
        "data_folder_out": str(folder),
        "processed_folder": str(folder / "processed"),
        "control_folder": str(folder / "control"),  # else kombu writes ./control in the cwd
        "store_processed": False,
    }


def create_celery(settings: Settings) -> Celery:
    """A Celery app for ``settings``; the worker registers tasks on it (``worker.tasks``)."""
    broker = settings.require_broker()
    app = Celery("mslnet", broker=broker, set_as_current=False)
    if broker.startswith("filesystem"):
        transport_options = filesystem_transport_options(settings)
    else:
        transport_options = {
            "visibility_timeout": settings.visibility_timeout,
            "socket_connect_timeout": settings.publish_timeout,
            "socket_timeout": max(settings.publish_timeout, 10.0),
            "retry_on_timeout": True,
            "priority_steps": list(PRIORITY_STEPS),
        }
    app.conf.update(
        task_default_queue=settings.queue,
        task_acks_late=True,
        task_reject_on_worker_lost=True,
        task_acks_on_failure_or_timeout=True,
        task_ignore_result=True,
        task_track_started=False,
        task_soft_time_limit=settings.task_soft_time_limit,
        task_time_limit=settings.task_time_limit,
        task_serializer="json",
        accept_content=["json"],
        worker_prefetch_multiplier=1,
        worker_concurrency=settings.worker_concurrency,
        worker_max_tasks_per_child=settings.max_tasks_per_child or None,
        worker_max_memory_per_child=(settings.max_memory_per_child_mb * 1024) or None,
        worker_proc_alive_timeout=POOL_START_TIMEOUT,
        worker_hijack_root_logger=False,
        worker_send_task_events=False,
        worker_cancel_long_running_tasks_on_connection_loss=False,
        broker_transport_options=transport_options,
        broker_connection_retry_on_startup=True,
        broker_connection_timeout=settings.publish_timeout,
        broker_pool_limit=4,
        result_backend=None,
        enable_utc=True,
    )
    return app
