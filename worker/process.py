"""Start a worker: the Celery app, its tasks, per-process set-up (torch threads, model, warm-up)
and heartbeats (each one also drops the local copies of jobs that have ended:
``Storage.drop_ended_copies``).

Each pool process loads the model and runs one warm-up detection (``worker.warmup``) before it
takes a job, so numba's first-use compilation never lands on a user's job. The worker's heartbeat
says ``ready`` once one of its pool processes has finished that; ``/readyz`` waits for it. A
warm-up that fails (the model, or anything else: the install, the device) makes no process
ready, and the heartbeat says why (``warm_up_failed``), which ``/readyz`` shows.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import socket
import threading
from pathlib import Path

from celery import signals

from worker.app import create_celery
from worker.settings import Settings
from worker.storage import open_storage
from worker.tasks import register_tasks
from worker.warmup import warm_up

log = logging.getLogger("mslnet.worker")
#: the most bytes of a failed warm-up's reason that a worker's heartbeat carries
FAILURE_BYTES = 300


def torch_threads(settings: Settings, concurrency: int) -> int:
    """Threads per job: the setting, else CPU cores shared among the concurrent jobs."""
    if settings.torch_threads > 0:
        return settings.torch_threads
    cores = (
        len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    )
    return max(1, cores // max(1, concurrency))


def _checkpoint_bytes(settings: Settings) -> bytes | None:
    """The model's checkpoint as it is now, read once by the worker's main process (torch-free)
    for every pool process it forks, then and later: a worker runs the model it started with
    (the one ``model_refusal`` checked and the API's card names), so that a file removed or
    replaced meanwhile neither fails the jobs of a pool process started after (``internal``:
    the file is gone, or half-written) nor mixes two models in one service, or in the tiles
    of one job. A new model takes a restart. None when it cannot be read: the pool processes
    then read the file, and their warm-up says why it fails."""
    from mslcore.config import DEFAULT_MODEL

    try:
        return Path(settings.model_path or DEFAULT_MODEL).read_bytes()
    except OSError as exc:
        log.error("could not read the model: %s", exc)
        return None


def run_worker(settings: Settings, concurrency: int | None = None, loglevel: str = "INFO") -> int:
    """Run a Celery worker for ``settings`` until it is stopped (SIGTERM: warm shutdown)."""
    concurrency = concurrency or settings.worker_concurrency
    threads = torch_threads(settings, concurrency)
    for name in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ.setdefault(name, str(threads))
    storage = open_storage(settings)
    app = create_celery(settings)
    register_tasks(app, settings, storage)
    node = f"mslnet-{os.getpid()}@{socket.gethostname()}"
    stop = threading.Event()
    checkpoint = _checkpoint_bytes(settings)
    # pool processes that finished their warm-up, and why the last one that failed did; shared
    # memory the forked pool inherits
    warmed = multiprocessing.Value("i", 0)
    failed = multiprocessing.Array("c", FAILURE_BYTES)

    @signals.worker_process_init.connect(weak=False)
    def _child_init(**_):
        # after fork, once per process, before the pool gives it a job: torch threads, the
        # model (cached by load_model), then one detection that compiles the kernels
        import torch

        torch.set_num_threads(threads)
        try:
            from mslcore.model import load_model, pin_checkpoint

            if checkpoint is not None:
                pin_checkpoint(settings.model_path, checkpoint)
            load_model(settings.model_path, settings.device)
            seconds = warm_up(settings.model_path, settings.device)
            log.info("pool process %d warmed up in %.1f s", os.getpid(), seconds)
        except Exception as exc:  # the worker stays up (each job reports its own failure), unready
            log.error("could not preload the model or warm up: %s", exc)
            reason = f"{type(exc).__name__}: {exc}".splitlines()[0]
            failed.value = reason.encode("utf-8", "replace")[: FAILURE_BYTES - 1]
            return
        with warmed.get_lock():
            warmed.value += 1

    def _beat():
        info = {"pid": os.getpid(), "host": socket.gethostname(), "concurrency": concurrency}
        while True:
            ready = warmed.value > 0
            why = "" if ready else failed.value.decode("utf-8", "replace")
            beat = {**info, "ready": ready, **({"warm_up_failed": why} if why else {})}
            try:
                storage.write_heartbeat(node, beat)
            except Exception as exc:  # the disk, or Redis, away: the next beat tries again
                log.warning("could not write the heartbeat: %s", exc)
            try:
                storage.drop_ended_copies()
            except Exception as exc:  # the store or Redis away: next beat
                log.warning("could not drop the local copies of ended jobs: %s", exc)
            # while the pool warms up, look again soon: readiness shows as soon as it holds
            if stop.wait(settings.heartbeat_interval if ready or why else 0.5):
                return

    @signals.worker_ready.connect(weak=False)
    def _ready(**_):
        threading.Thread(target=_beat, name="mslnet-heartbeat", daemon=True).start()

    @signals.worker_shutdown.connect(weak=False)
    def _shutdown(**_):
        stop.set()

    argv = [
        "worker",
        f"--concurrency={concurrency}",
        f"--queues={settings.queue}",
        f"--loglevel={loglevel}",
        f"--hostname={node}",
        "--without-gossip",
        "--without-mingle",
        "--pool=prefork",
    ]
    app.worker_main(argv)
    return 0
