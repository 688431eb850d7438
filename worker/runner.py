"""Run one job: claim its record, read, detect, write the results, record how it ended.

The Celery task (``worker.tasks``) is a thin wrapper around ``JobRunner.run``; everything here is
plain Python on a ``Storage`` and can run without a broker.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import socket
import threading
import time
import traceback
from collections.abc import Callable

from mslcore import io
from mslcore.config import DetectConfig
from mslcore.errors import InputError
from worker import lifecycle
from worker.jobs import FailureCode, JobError, JobRecord
from worker.processes import pid_alive
from worker.progress import JobProgress, tile_progress
from worker.settings import Settings
from worker.states import JobState
from worker.storage import Storage
from worker.tiled import TiledJobs, drop_work

log = logging.getLogger("mslnet.worker")

RESULT_FORMATS_ALWAYS = ("json", "npz", "ply")
DETECT_FIELDS = frozenset(field.name for field in dataclasses.fields(DetectConfig))
#: the share of a job's curves step that tracing takes (the rest: writing its four formats)
TRACED = 0.9


class JobCancelled(Exception):
    """Raised from the progress callback once a cancel was requested (aborts ``detect``)."""


class JobTakenOver(Exception):
    """Raised from the progress callback once the job no longer runs on this worker: the sweep
    queued it again while this worker was silent for ``MSLNET_STALE_AFTER`` (frozen, cut off
    from the storage) and another may have run it since. This run stops there, so that it
    never writes its results over those of the run that took over."""


def worker_name() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


class _Progress:
    """The progress callback: records stage and overall fraction (``worker.progress``), checks
    the cancel flag and, as it records, that the job still runs on this worker
    (``JobTakenOver``). ``tiled``: this task assembles a tiled job (``start``: the progress its
    tiles made, so that it never goes back)."""

    def __init__(
        self, runner: JobRunner, record: JobRecord, me: str, tiled: bool, start: float = 0.0
    ) -> None:
        self.runner, self.job_id, self.me = runner, record.id, me
        self.stage: str | None = None
        self.overall = JobProgress(tiled=tiled, curves=record.parameters.curves, start=start)
        self.last_write = 0.0

    def __call__(self, stage: str, fraction: float) -> None:
        storage = self.runner.storage
        if storage.cancel_requested(self.job_id):
            raise JobCancelled()
        now = time.monotonic()
        changed = stage != self.stage
        self.stage = stage
        overall = self.overall(stage, fraction)
        if not changed and fraction < 1.0 and now - self.last_write < 0.25:
            return
        self.last_write = now

        updated = storage.update(
            self.job_id,
            lambda r: lifecycle.beat(
                r, worker=self.me, now=time.time(), stage=stage, progress=overall
            ),
        )
        if updated is None or updated.state != JobState.RUNNING or updated.worker != self.me:
            raise JobTakenOver()


class JobRunner:
    """Executes jobs from ``storage`` with ``settings``; ``notify(job_id)`` queues its callback,
    ``enqueue(kind, args)`` a task ("detect" or "tile") of a job split into tiles."""

    def __init__(
        self,
        settings: Settings,
        storage: Storage,
        notify: Callable[[str], None] | None = None,
        timeout_errors: tuple[type[BaseException], ...] = (),
        enqueue: Callable[[str, list], None] | None = None,
    ) -> None:
        self.settings = settings
        self.storage = storage
        settings.allow_points()  # this process' readers take what the service accepts
        self.notify = notify
        self.timeout_errors = timeout_errors
        self.tiled = TiledJobs(self, enqueue)

    # -- claiming ------------------------------------------------------------------------------
    def _owner_alive(self, record: JobRecord) -> bool:
        if not record.worker:
            return False
        host, _, pid = record.worker.rpartition(":")
        if host == socket.gethostname():
            return pid.isdigit() and int(pid) != os.getpid() and pid_alive(int(pid))
        # another machine: alive while its heartbeat is fresh (wait a few intervals to see)
        deadline = time.monotonic() + 3 * self.settings.heartbeat_interval + 1
        while time.monotonic() < deadline:
            current = self.storage.read(record.id)
            if current is None or current.state != JobState.RUNNING:
                return False
            if time.time() - (current.heartbeat_at or 0) > 3 * self.settings.heartbeat_interval:
                return False
            time.sleep(self.settings.heartbeat_interval)
        return True

    def claim(self, job_id: str, me: str) -> JobRecord | None:
        """Move a job to ``running`` for ``me``; None when there is nothing to run."""
        record = self.storage.read(job_id)
        if record is None or record.finished:
            return None
        if record.state == JobState.RUNNING and self._owner_alive(record):
            log.warning(
                "job %s is already running on %s; skipping this delivery", job_id, record.worker
            )
            return None
        gone = record.worker if record.state == JobState.RUNNING else None
        if record.stage == "assembling" and record.worker is None:  # its tiles are all done
            updated = self.storage.update(
                job_id, lambda r: lifecycle.assemble(r, worker=me, now=time.time())
            )
            return updated if updated is not None and updated.worker == me else None

        started = []  # whether this start changed the job (not one it left alone: its tiles')

        def change(record: JobRecord) -> JobRecord | None:
            changed = lifecycle.start(
                record,
                worker=me,
                now=time.time(),
                settings=self.settings,
                cancel_asked=self.storage.cancel_requested(job_id),
                replaces=gone,
            )
            started.append(changed is not None)
            return changed

        updated = self.storage.update(job_id, change)
        if (
            updated is None
            or not started[-1]
            or updated.state != JobState.RUNNING
            or updated.worker != me
        ):
            if updated is not None and started[-1] and updated.finished:
                self.notify_ended(updated)
            return None
        return updated

    def _finish(
        self, job_id: str, me: str, state: JobState, error: JobError | None = None, **fields
    ) -> None:
        updated = self.storage.update(
            job_id,
            lambda r: lifecycle.end(
                r, state, worker=me, now=time.time(), settings=self.settings, error=error, **fields
            ),
        )
        if updated is not None and updated.state == state and updated.worker == me:
            self.notify_ended(updated)

    def timed_out(self, job_id: str, tile: int | None = None) -> None:
        """The hard time limit killed the process running ``job_id`` (or its ``tile``; called by
        Celery's main process, which outlives it): the job fails ``timeout`` at once, and its
        files are tidied as after any task."""
        updated = self.storage.update(
            job_id,
            lambda r: lifecycle.timed_out(r, now=time.time(), settings=self.settings, tile=tile),
        )
        if (
            updated is not None
            and updated.error is not None
            and updated.error.code == FailureCode.TIMEOUT
        ):
            self.notify_ended(updated)
        self.tidy(job_id)

    def notify_ended(self, record: JobRecord) -> None:
        if record.callback_url and self.notify is not None:
            try:
                self.notify(record.id)
            except Exception:  # the job's outcome stands; the API's sweep queues it again
                log.exception("could not queue the callback of job %s", record.id)

    # -- running -------------------------------------------------------------------------------
    def _heartbeat(self, job_id: str, me: str, stop: threading.Event) -> None:
        while not stop.wait(self.settings.heartbeat_interval):
            try:
                self.storage.update(job_id, lambda r: lifecycle.beat(r, worker=me, now=time.time()))
            except Exception:  # storage hiccups must not kill the job
                log.exception("heartbeat of job %s failed", job_id)

    def config_for(self, record: JobRecord) -> DetectConfig:
        """The detection settings of a job: the server's (device, model, tile size), then each
        parameter the client set that is a ``DetectConfig`` field, by its name."""
        config = DetectConfig(
            device=self.settings.device,
            model_path=self.settings.model_path,
            tile_points=self.settings.tile_points,
        )
        changes = {
            name: value
            for name, value in record.parameters.model_dump().items()
            if name in DETECT_FIELDS and value is not None
        }
        return config.with_(**changes)

    def run(self, job_id: str, me: str | None = None) -> None:
        """Run a job if it is still to be run (idempotent: repeated deliveries are harmless)."""
        me = me or worker_name()
        record = self.claim(job_id, me)
        if record is None:  # ended by this claim (cancelled, given up), or not to be run here
            self.tidy(job_id)
            return
        stop = threading.Event()
        beat = threading.Thread(target=self._heartbeat, args=(job_id, me, stop), daemon=True)
        beat.start()
        try:
            self._run(record, me)
        except JobCancelled:
            self._finish(job_id, me, JobState.CANCELLED)
        except JobTakenOver:
            log.warning(
                "job %s no longer runs on %s (queued again meanwhile); stopping", job_id, me
            )
        except InputError as error:
            error = error.renamed(record.input_file, record.input_filename)
            self._finish(job_id, me, JobState.FAILED, JobError(code=error.code, message=str(error)))
        except self.timeout_errors:
            self._finish(
                job_id,
                me,
                JobState.FAILED,
                JobError(
                    code=FailureCode.TIMEOUT,
                    message=f"the job ran past the time limit of {self.settings.task_soft_time_limit:g} s",
                ),
            )
        except Exception as error:
            log.error("job %s failed:\n%s", job_id, traceback.format_exc())
            self._finish(
                job_id,
                me,
                JobState.FAILED,
                JobError(
                    code=FailureCode.INTERNAL,
                    # the data directory is the server's business, not the client's
                    message=f"{type(error).__name__}: {error}".replace(
                        str(self.storage.root), "<data>"
                    )[:500],
                ),
            )
        finally:
            stop.set()
            self.tidy(job_id)

    def tidy(self, job_id: str) -> None:
        """After any task of a job: a job deleted meanwhile leaves no file behind (files shared
        after the DELETE would have no record to expire with); one that has ended, however and
        in whichever step, leaves no work files (a planner killed mid-plan, before the job had
        tiles, wrote some too) and no local copies on this machine. Best effort: the job's
        outcome is recorded already, and its expiry deletes what stays."""
        try:
            record = self.storage.read(job_id)
            if record is None:
                self.storage.discard(job_id)
            elif record.finished:
                drop_work(self.storage, job_id)
                self.storage.drop_local(job_id)
        except Exception as exc:
            log.warning("could not tidy the files of job %s: %s", job_id, exc)

    def _write_view(self, job_id: str, cloud: io.PointCloud, detection) -> None:
        """Write the PLY the dashboard draws of a large job: ``Settings.view_points`` of its
        points (``Detection.view_rows``), each with its input row as ``index``."""
        rows = detection.view_rows(self.settings.view_points)
        view = io.PointCloud(cloud.points[rows], None, {"index": rows}, "ply", frame=cloud.frame)
        key = self.storage.view_key(job_id)
        io.write_detection(self.storage.local(key), view, detection.take(rows), format="ply")
        self.storage.share(key)

    def _write_curves(self, job_id: str, detection, progress) -> float:
        """Trace the detection's curves and write them in every curves format, reporting
        ``progress("curves", fraction)`` on the way; the seconds."""
        from mslcore.curves import trace_curves
        from mslcore.curves_io import CURVE_FORMATS, write_curves

        start = time.perf_counter()
        progress("curves", 0.0)
        curves = trace_curves(
            detection.points, detection, progress=lambda f: progress("curves", TRACED * f)
        )
        for i, fmt in enumerate(CURVE_FORMATS, 1):
            key = self.storage.curves_key(job_id, fmt)
            write_curves(self.storage.local(key), curves, format=fmt)
            self.storage.share(key)
            progress("curves", TRACED + (1 - TRACED) * i / len(CURVE_FORMATS))
        return time.perf_counter() - start

    def _run(self, record: JobRecord, me: str) -> None:
        # torch stays out of processes that never run a job
        from mslcore.pipeline import check_memory_for, detect

        assembling = record.tiles is not None and record.tiles.done == record.tiles.total
        start = 0.0
        if assembling:  # from the tiles' progress, or past it where an earlier assembly got
            done = tile_progress(record.tiles.total, record.tiles.total, record.parameters.curves)
            start = max(done, record.progress)
        progress = _Progress(self, record, me, assembling, start)
        if record.n_points is not None:  # the count the upload declared: refused before the read
            check_memory_for(record.n_points, self.config_for(record), float64=record.input_float64)
        if assembling:
            cloud, detection, read_s = self.tiled.assemble(record, me, progress)
        else:
            progress("read", 0.0)
            start = time.perf_counter()
            cloud = io.read_cloud(self.storage.fetch(self.storage.input_key(record)))
            read_s = time.perf_counter() - start
            config, noise = self.config_for(record), None
            # tiled at full resolution; a preview is described here, as ``detect`` describes it
            if len(cloud.points) > self.settings.tile_points and config.target_points is None:
                noise = self.tiled.plan(record, cloud, me, progress, read_s)
                if noise is None:
                    return  # tile tasks take it on
            detection = detect(
                cloud.points,
                cloud.normals,
                config=config,
                progress=progress,
                in_place=True,  # the cloud is this task's own
                noise=noise,  # the planner's, for a cloud too noisy to tile as it lies
            )
        detection.origin = cloud.origin  # its curves in the file's coordinates
        progress("write", 0.0)
        start = time.perf_counter()
        formats = list(RESULT_FORMATS_ALWAYS)
        if record.parameters.output_format not in formats:
            formats.append(record.parameters.output_format)
        timings = {"read": read_s, **detection.timings}
        detection.timings = timings
        view = detection.n_points > self.settings.view_points
        for i, fmt in enumerate(formats):
            key = self.storage.result_key(record.id, fmt)
            self.storage.local(key).parent.mkdir(parents=True, exist_ok=True)
            io.write_detection(self.storage.local(key), cloud, detection, format=fmt)
            self.storage.share(key)
            progress("write", (i + 1) / (len(formats) + view))
        if view:
            self._write_view(record.id, cloud, detection)
        timings["write"] = time.perf_counter() - start
        if record.parameters.curves:
            timings["curves"] = self._write_curves(record.id, detection, progress)
        if self.storage.cancel_requested(record.id):
            raise JobCancelled()
        self._finish(
            record.id,
            me,
            JobState.SUCCEEDED,
            n_points=detection.n_points,
            n_sharp=detection.n_sharp,
            n_outliers=detection.n_outliers,
            n_copies=detection.n_copies,
            noise_factor=1 if detection.noise is None else detection.noise.factor,
            timings={k: round(v, 4) for k, v in timings.items()},
            results=formats,
        )
