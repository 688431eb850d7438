"""Jobs too large for one task: planned once, one Celery task per tile, assembled at the end.

A job of more than ``MSLNET_TILE_POINTS`` points runs in three steps, any of them on any worker:

1. **plan** (``mslnet.detect``): read the cloud, plan its distinct points
   (``mslcore.pipeline.plan_cloud``: the k-d tiles and the cloud's frozen scale, the outlier
   test's levels included), write them in tile order and the plan to the job's ``work/``
   folder, record ``tiles`` and queue one ``mslnet.tile`` task per tile;
2. **tiles** (``mslnet.tile``, job id and tile number): score one tile
   (``mslcore.pipeline.score_tile``: its outliers flagged, the rest described) from ``work/``
   (its core is one contiguous block of ``points.npy``, memory-mapped, and its halo a few
   slices of its neighbours'), write its answers to ``work/tile-<t>.npz`` and mark it done;
   the task that marks the last one queues ``mslnet.detect`` again;
3. **assemble** (``mslnet.detect`` again): scatter the tiles' answers and outlier flags into
   input order, drop specks over the whole cloud's sharp graph, write the results.

The state lives in the job record (``tiles``), changed only by ``worker.lifecycle`` under the
record's lock, never in a Celery chord (one failed member would break a chord's callback). Tile
tasks are idempotent: a tile already done is skipped, a redelivered one (its worker killed) is
run again, and any worker's answers for a tile are the same, so the assembled labels equal
``mslnet detect --tile-points MSLNET_TILE_POINTS`` on the same file whoever ran which tile.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import socket
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from worker import lifecycle
from worker.jobs import FailureCode, JobError, JobRecord, TileProgress, TileRun
from worker.processes import pid_alive
from worker.progress import tile_progress
from worker.states import JobState, TileState
from worker.storage import Storage

log = logging.getLogger("mslnet.worker")
#: an assembly's fraction done once it has read the cloud, then once it has read every tile's
#: answers (the rest: its specks over the whole cloud, and its copies' answers)
ASSEMBLY_PARTS = (0.3, 0.7)


# -- the work folder ------------------------------------------------------------------------------
def write_plan(folder: Path, points: np.ndarray, normals: np.ndarray | None, plan) -> list[str]:
    """The planned points in tile order (``points.npy``, ``normals.npy``) and the plan
    (``plan.npz``), written in blocks so no second copy of the cloud is held; returns the
    files' names."""
    from mslcore.io.arrays import write_npy

    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    order = plan.tiles.order  # the input row of each planned row
    arrays = [("points", points)] + ([] if normals is None else [("normals", normals)])
    for name, values in arrays:
        dtype = values.dtype if values.dtype == np.float32 else np.float64  # tiles widen rows
        with open(folder / f"{name}.npy", "wb") as stream:
            write_npy(stream, (len(order), 3), dtype, lambda a, b, v=values: v[order[a:b]])
    scale = plan.scale
    tmp = folder / ".plan.tmp.npz"  # the plan appears whole or not at all
    np.savez(
        tmp,
        order=order,
        starts=plan.tiles.starts,
        lower=plan.tiles.lower,
        upper=plan.tiles.upper,
        unit=scale.unit,
        roughness=np.nan if scale.roughness is None else scale.roughness,
        origin=scale.origin,
        halo=plan.halo,
        has_normals=normals is not None,
        outlier_levels=np.full(2, np.nan) if scale.outliers is None else np.array(scale.outliers),
    )
    os.replace(tmp, folder / "plan.npz")
    return [f"{name}.npy" for name, _ in arrays] + ["plan.npz"]


def read_plan(storage, job_id: str):
    """(points, normals or None, the plan in the tile-ordered rows, each row's input index) of
    a planned job, from its shared work files (the arrays read block by block, on demand)."""
    from mslcore.features import CloudScale
    from mslcore.outliers import OutlierLevels
    from mslcore.pipeline import CloudPlan
    from mslcore.tiles import TilePlan

    with np.load(storage.fetch(storage.key(job_id, "work/plan.npz"))) as saved:
        _check_plan(saved)
        order = saved["order"]
        tiles = TilePlan(np.arange(len(order)), saved["starts"], saved["lower"], saved["upper"])
        roughness, levels = float(saved["roughness"]), saved["outlier_levels"]
        scale = CloudScale(
            float(saved["unit"]),
            None if np.isnan(roughness) else roughness,
            saved["origin"],
            None if np.isnan(levels).any() else OutlierLevels(*map(float, levels)),
        )
        plan = CloudPlan(tiles, scale, float(saved["halo"]))
        has_normals = bool(saved["has_normals"])
    points = storage.array(storage.key(job_id, "work/points.npy"), tiles.starts)
    normals = None
    if has_normals:
        normals = storage.array(storage.key(job_id, "work/normals.npy"), tiles.starts)
    return points, normals, plan, order


def _check_plan(saved) -> None:
    """Refuse a plan written by an mslnet from before tiles tested their own outliers."""
    if "outlier_levels" not in saved.files:
        raise RuntimeError("this job was planned by an older mslnet: submit it again")


def write_tile(folder: Path, t: int, tile) -> None:
    """One tile's answers, atomically (a half-written file never reads as done)."""
    tmp = folder / f".tile-{t}.{os.getpid()}.npz"
    arrays = {f"probability_{band}": p for band, p in tile.probability.items()}
    np.savez(
        tmp,
        point=tile.point,
        normals=tile.normals,
        edges=tile.edges,
        timings=json.dumps(tile.timings),
        halo=tile.halo,
        outliers=tile.outliers,
        **arrays,
    )
    os.replace(tmp, folder / f"tile-{t}.npz")


def read_tile(path: Path):
    from mslcore.pipeline import TileScores

    with np.load(path) as saved:
        probability = {
            key.removeprefix("probability_"): saved[key]
            for key in saved.files
            if key.startswith("probability_")
        }
        return TileScores(
            saved["point"],
            probability,
            saved["normals"],
            saved["edges"],
            json.loads(str(saved["timings"])),
            float(saved["halo"]),
            saved["outliers"],
        )


# -- the three steps ------------------------------------------------------------------------------
class TiledJobs:
    """The steps of tiled jobs, for a ``JobRunner`` (its storage, settings, config and queue)."""

    def __init__(self, runner, enqueue: Callable[[str, list], None] | None) -> None:
        self.runner, self.enqueue = runner, enqueue
        self.storage: Storage = runner.storage
        self.settings = runner.settings

    def _scoring(self, record: JobRecord):
        from mslcore.pipeline import runtime, scoring_for

        return scoring_for(*runtime(self.runner.config_for(record)))

    def plan(self, record: JobRecord, cloud, me: str, progress, read_s: float):
        """Step 1: plan the cloud, write ``work/``, queue its tiles; None once queued. A cloud
        too noisy for its density (``mslcore.noise``) is not tiled: its ``NoiseScale`` is
        returned, for the caller to detect it that much coarser (``detect(noise=...)``)."""
        from mslcore.noise import TooNoisy, noise_scale
        from mslcore.pipeline import distinct_points, plan_cloud, prepare, seen_for

        config, model, *_ = self._scoring(record)
        # the input checks detect makes, and the normals it uses (none where "auto" finds
        # some of zero length)
        normals = prepare(cloud.points, cloud.normals, config, model)[1]
        progress("planning", 0.0)
        start = time.perf_counter()
        folder = self.storage.work_dir(record.id)
        with distinct_points(cloud.points, normals, config, in_place=True) as found:
            points, normals, _ = found
            try:
                plan = plan_cloud(points, config=config)
            except TooNoisy as noisy:  # of the distinct points, as ``detect`` measures it
                noise = noise_scale(points, roughness=noisy.roughness, seed=config.seed)
                if noise is not None:
                    return noise
                plan = plan_cloud(points, config=seen_for(config, noise))  # rough, not noisy
            planned = time.perf_counter()
            # the job still runs on this worker (else ``JobTakenOver``): a planner silent past
            # ``MSLNET_STALE_AFTER`` (frozen) whose job another planned since would otherwise
            # rewrite the work files under that one's tiles
            progress("planning", 1.0)
            normals = normals if config.normals in ("input", "auto") else None
            for name in write_plan(folder, points, normals, plan):
                self.storage.share(self.storage.key(record.id, f"work/{name}"))
        timings = {
            "read": round(read_s, 4),
            "plan": round(planned - start, 4),
            "share": round(time.perf_counter() - planned, 4),
        }
        total = plan.tiles.n_tiles
        tiles = TileProgress(total=total, runs=[TileRun() for _ in range(total)])
        updated = self.storage.update(
            record.id,
            lambda r: lifecycle.tiles_planned(
                r,
                tiles,
                worker=me,
                now=time.time(),
                progress=tile_progress(0, total, record.parameters.curves),
                timings=timings,
            ),
        )
        if updated is None or updated.stage != "tiles":
            return None  # deleted, cancelled or taken over meanwhile: the runner tidies
        log.info("job %s: %d points in %d tiles", record.id, len(cloud.points), total)
        for t in range(total):
            self._enqueue("tile", [record.id, t])
        return None

    def _enqueue(self, kind: str, args: list) -> None:
        if self.enqueue is None:
            raise RuntimeError("no queue to send tile tasks to")
        try:
            self.enqueue(kind, args)
        except Exception:  # the sweep queues what is missing once the broker is back
            log.exception("could not queue the %s task %s", kind, args)

    def run_tile(self, job_id: str, t: int, node: str) -> None:
        """Step 2: tile ``t`` of ``job_id``, if it is still to be done (idempotent); then, as
        after every task, ``JobRunner.tidy`` (a job that ended leaves no files)."""
        try:
            self._run_tile(job_id, t, node)
        finally:
            self.runner.tidy(job_id)

    def _run_tile(self, job_id: str, t: int, node: str) -> None:
        pid = os.getpid()
        ended_here = []  # whether this start ended the job (cancelled, or out of attempts)

        def change(record: JobRecord) -> JobRecord | None:
            changed = lifecycle.start_tile(
                record,
                t,
                worker=node,
                pid=pid,
                now=time.time(),
                settings=self.settings,
                cancel_asked=self.storage.cancel_requested(job_id),
                owner_gone=self._owner_gone(record, t),
            )
            ended_here.append(changed is not None and changed.finished)
            return changed

        updated = self.storage.update(job_id, change)
        if updated is not None and updated.finished:
            if ended_here[-1]:
                self.runner.notify_ended(updated)
            return
        if updated is None or updated.tiles is None or not 0 <= t < updated.tiles.total:
            return  # not a tiled job, or no such tile: a stray message
        if updated.tiles.runs[t].pid != pid:
            return  # done already, or running elsewhere
        stop = threading.Event()
        beat = threading.Thread(target=self._beat, args=(job_id, t, pid, stop), daemon=True)
        beat.start()
        try:
            self._score(updated, t, node, pid)
        except Exception as error:
            self._tile_failed(job_id, t, error)
        finally:
            stop.set()

    def _score(self, record: JobRecord, t: int, node: str, pid: int) -> None:
        from mslcore.pipeline import score_tile

        def report(_fraction: float) -> None:
            if self.storage.cancel_requested(record.id):
                raise _Cancelled()

        points, normals, plan, order = read_plan(self.storage, record.id)
        tile = score_tile(
            points, normals, plan, t, self._scoring(record), keys=order, report=report
        )
        folder = self.storage.work_dir(record.id)
        folder.mkdir(parents=True, exist_ok=True)
        write_tile(folder, t, tile)
        self.storage.share(self.storage.key(record.id, f"work/tile-{t}.npz"))
        total = record.tiles.total
        updated = self.storage.update(
            record.id,
            lambda r: lifecycle.tile_done(
                r,
                t,
                worker=node,
                pid=pid,
                now=time.time(),
                progress=tile_progress(
                    r.tiles.done + 1 if r.tiles else 0, total, r.parameters.curves
                ),
            ),
        )
        if updated is not None and updated.stage == "assembling" and updated.worker is None:
            self._enqueue("detect", [record.id])  # a duplicate is harmless: one assembles

    def _tile_failed(self, job_id: str, t: int, error: BaseException) -> None:
        from mslcore.errors import InputError

        if isinstance(error, _Cancelled):
            state, job_error = JobState.CANCELLED, None
        elif isinstance(error, self.runner.timeout_errors):
            limit = self.settings.task_soft_time_limit
            message = f"tile {t} ran past the time limit of {limit:g} s"
            state, job_error = JobState.FAILED, JobError(code=FailureCode.TIMEOUT, message=message)
        elif isinstance(error, InputError):
            state, job_error = (
                JobState.FAILED,
                JobError(code=error.code, message=f"tile {t}: {error}"),
            )
        else:
            log.exception("tile %d of job %s failed", t, job_id)
            text = f"tile {t}: {type(error).__name__}: {error}".replace(
                str(self.storage.root), "<data>"
            )
            state, job_error = (
                JobState.FAILED,
                JobError(code=FailureCode.INTERNAL, message=text[:500]),
            )
        ended_here = []  # whether this failure ended the job (not a cancel or failure before it)

        def change(record: JobRecord) -> JobRecord | None:
            changed = lifecycle.stop(
                record, state, now=time.time(), settings=self.settings, tile=t, error=job_error
            )
            ended_here.append(changed is not None)
            return changed

        updated = self.storage.update(job_id, change)
        if updated is not None and ended_here[-1]:
            self.runner.notify_ended(updated)

    def _owner_gone(self, record: JobRecord, t: int) -> bool:
        """Whether tile ``t``'s running process is gone: on this host, its pid is dead; on
        another, its heartbeat is three intervals old (the sweep catches slower deaths)."""
        tiles = record.tiles
        if tiles is None or not 0 <= t < tiles.total:
            return False
        run = tiles.runs[t]
        if run.state != TileState.RUNNING:
            return False
        host = (run.worker or "").rpartition("@")[2]
        if host == socket.gethostname() and run.pid is not None:
            return run.pid == os.getpid() or not pid_alive(run.pid)
        stale = 3 * self.settings.heartbeat_interval
        return time.time() - (run.heartbeat_at or 0.0) > stale

    def _beat(self, job_id: str, t: int, pid: int, stop: threading.Event) -> None:
        while not stop.wait(self.settings.heartbeat_interval):
            try:
                self.storage.update(
                    job_id, lambda r: lifecycle.beat_tile(r, t, pid=pid, now=time.time())
                )
            except Exception:  # storage hiccups must not kill the tile
                log.exception("heartbeat of tile %d of job %s failed", t, job_id)

    def assemble(self, record: JobRecord, me: str, progress):
        """Step 3: every tile's answers in input order, less specks; returns (cloud, detection,
        seconds spent reading)."""
        from mslcore import io
        from mslcore.pipeline import ScoreAssembly, distinct_points, finish_detection

        progress("assembling", 0.0)
        scoring = self._scoring(record)
        start = time.perf_counter()
        cloud = io.read_cloud(self.storage.fetch(self.storage.input_key(record)))
        read_s = time.perf_counter() - start
        progress("assembling", ASSEMBLY_PARTS[0])
        with np.load(self.storage.fetch(self.storage.key(record.id, "work/plan.npz"))) as saved:
            _check_plan(saved)
            unit, planned = float(saved["unit"]), len(saved["order"])
            tested = not np.isnan(saved["outlier_levels"]).any()
        assembly = ScoreAssembly(planned, scoring.bands, tested=tested)
        total = record.tiles.total
        for t in range(total):
            assembly.add(
                read_tile(self.storage.fetch(self.storage.key(record.id, f"work/tile-{t}.npz")))
            )
            read, tiles = ASSEMBLY_PARTS
            progress("assembling", read + (tiles - read) * (t + 1) / total)
        scores = assembly.result(unit=unit)
        with distinct_points(cloud.points, None, scoring.config, in_place=True) as found:
            points, _, copies = found  # as planned
            detection = finish_detection(points, scores, scoring)
        progress("assembling", 1.0)
        if copies is not None:
            detection = detection.for_copies(cloud.points, copies.firsts, copies.of)
        planner = {f"planner_{stage}": s for stage, s in record.timings.items()}
        detection.timings = {**planner, **assembly.timings, **detection.timings}
        return cloud, detection, read_s


def drop_work(storage: Storage, job_id: str) -> None:
    """Delete an ended tiled job's work files (``JobRunner.tidy`` after a task, the API's
    sweep when it ends one), best effort: the job has ended whatever the store says, and
    what stays is deleted when it expires."""
    try:
        storage.delete_work(job_id)
    except Exception as exc:
        log.warning("could not delete the work files of job %s: %s", job_id, exc)


class _Cancelled(Exception):
    """Raised from a tile's progress report once its job's cancel was asked for."""
