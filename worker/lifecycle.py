"""Every change of a job's state, in one place.

Each transition is a function of the record *as read under its lock* (``Storage.update`` calls it
there) and returns the changed record, or None to leave it as it is. So every transition re-checks
the state it starts from: a job that just finished cannot be marked lost, a cancelled one cannot
be started, a job another worker took cannot be finished by the first.

::

    queued ──start──▶ running ──end──▶ succeeded | failed | cancelled ──expire──▶ expired
      │                  │
      └─cancel─▶ cancelled   └─recover (worker silent)─▶ queued again | failed (worker_lost, timeout)

A running job is cancelled by its worker (``end(..., JobState.CANCELLED)``) once it sees the request.

A job split into tiles (``worker.tiled``) runs in stages: its planner (``start``) sets
``tiles`` and the stage ``tiles``; each tile moves queued → running → done on its own
(``start_tile``, ``tile_done``; ``recover_tiles`` queues a silent one again); the last tile done
sets the stage ``assembling`` with no worker, for the next ``mslnet.detect`` delivery to take
(``assemble``). While its tiles run, a job's liveness is its tiles', not its own. When the job
ends, each tile not done ends too (``_settle_tiles``): ``failed`` for the one that ended it,
``cancelled`` or ``abandoned`` for the others; no later tile task moves them, since each
transition of a tile starts from a running job.
"""

from __future__ import annotations

from worker.jobs import FailureCode, JobError, JobRecord
from worker.settings import Settings
from worker.states import UNFINISHED_TILE_STATES, CallbackState, JobState, TileState


def _ended(
    record: JobRecord,
    state: JobState,
    now: float,
    settings: Settings,
    error: JobError | None = None,
) -> JobRecord:
    record.state, record.error = JobState(state), error
    record.finished_at, record.expires_at = now, now + settings.result_ttl
    record.stage = None  # the stage running now: none, whichever way it ended (its state says)
    _settle_tiles(record)
    if state == JobState.SUCCEEDED:
        record.progress = 1.0
    if record.callback_url:
        record.callback_state = CallbackState.PENDING
    return record


def _settle_tiles(record: JobRecord) -> None:
    """An ended job's tiles that are still queued or running: ``cancelled`` with the job, else
    ``abandoned`` (a tile that failed is marked so before, by ``_tile_failed``)."""
    if record.tiles is None:
        return
    left = TileState.CANCELLED if record.state == JobState.CANCELLED else TileState.ABANDONED
    for run in record.tiles.runs:
        if run.state in UNFINISHED_TILE_STATES:
            run.state = left


def _tile_failed(record: JobRecord, t: int | None) -> None:
    """Tile ``t`` (when known and not done) is the one that failed its job."""
    tiles = record.tiles
    if tiles is None or t is None or not 0 <= t < tiles.total:
        return
    if tiles.runs[t].state != TileState.DONE:
        tiles.runs[t].state = TileState.FAILED
        tiles.failed += 1


def _given_up(record: JobRecord, what: str, now: float, settings: Settings) -> JobRecord:
    """→ failed ``worker_lost``: ``what`` says whose worker stopped how often."""
    error = JobError(code=FailureCode.WORKER_LOST, message=f"{what}; giving up")
    return _ended(record, JobState.FAILED, now, settings, error)


def start(
    record: JobRecord,
    *,
    worker: str,
    now: float,
    settings: Settings,
    cancel_asked: bool,
    replaces: str | None = None,
) -> JobRecord | None:
    """queued → running on ``worker``, one attempt more; or running on ``replaces`` (a worker
    found gone) → running on ``worker``. Running on anyone else, or in its tiles stage (its
    planner's task is done and its tiles carry it, whether or not the planner's process lives):
    left alone (a second delivery).

    Past ``MSLNET_MAX_ATTEMPTS`` the job fails ``worker_lost`` instead; a job whose cancel was asked
    for ends ``cancelled`` without running.
    """
    if record.finished or (record.state == JobState.RUNNING and record.worker != replaces):
        return None
    if record.state == JobState.RUNNING and record.stage == "tiles" and record.tiles is not None:
        return None
    record.attempts += 1
    if record.attempts > settings.max_attempts:
        what = f"the worker running this job stopped {record.attempts - 1} times"
        return _given_up(record, f"{what} (last on {record.worker})", now, settings)
    if cancel_asked:
        return _ended(record, JobState.CANCELLED, now, settings)
    record.state, record.worker = JobState.RUNNING, worker
    record.started_at = record.run_started_at = record.heartbeat_at = now
    record.stage, record.progress, record.error = None, _restart_progress(record), None
    return record


def _restart_progress(record: JobRecord) -> float:
    """The progress of a job run again: 0, but a tiled job whose tiles are all done (its
    assembly run again) keeps what its tiles made, so that its progress never goes back from
    what they reached to 0 (its tiles are not run again, and its assembly starts from it)."""
    tiles = record.tiles
    return record.progress if tiles is not None and tiles.done == tiles.total else 0.0


def end(
    record: JobRecord,
    state: JobState,
    *,
    worker: str,
    now: float,
    settings: Settings,
    error: JobError | None = None,
    **fields,
) -> JobRecord | None:
    """running on ``worker`` → ``state`` (succeeded, failed or cancelled), with result ``fields``."""
    if record.state != JobState.RUNNING or record.worker != worker:
        return None
    for key, value in fields.items():
        setattr(record, key, value)
    return _ended(record, state, now, settings, error)


def beat(record: JobRecord, *, worker: str, now: float, **fields) -> JobRecord | None:
    """A heartbeat (and progress ``fields``) of the job's own worker; nothing for anyone else."""
    if record.state != JobState.RUNNING or record.worker != worker:
        return None
    for key, value in fields.items():
        setattr(record, key, value)
    record.heartbeat_at = now
    return record


def cancel(record: JobRecord, *, now: float, settings: Settings) -> JobRecord | None:
    """Ask a job to stop: a queued one, one whose tiles run, or one that waits for a worker to
    assemble it (``awaits_assembly``) is cancelled at once (running tiles stop at their next
    progress report and their answers are dropped; the assembly's task, when it comes, finds
    the job ended); another running one by its worker."""
    if record.finished:
        return None
    record.cancel_requested = True
    if (
        record.state == JobState.QUEUED
        or (record.tiles is not None and record.stage == "tiles")
        or awaits_assembly(record)
    ):
        return _ended(record, JobState.CANCELLED, now, settings)
    return record


def stop(
    record: JobRecord,
    state: JobState,
    *,
    now: float,
    settings: Settings,
    tile: int,
    error: JobError | None = None,
) -> JobRecord | None:
    """running (any worker: a tile of it) → ``state``: ``tile`` failed (with ``error``) or saw
    the cancel."""
    if record.state != JobState.RUNNING:
        return None
    if error is not None:
        _tile_failed(record, tile)
    return _ended(record, state, now, settings, error)


# -- tiled jobs -------------------------------------------------------------------------------
def tiles_planned(
    record: JobRecord, tiles, *, worker: str, now: float, progress: float, timings: dict
) -> JobRecord | None:
    """running on its planner → stage ``tiles`` with ``tiles`` (a ``TileProgress``) queued;
    ``timings``: the planner's seconds per stage (the finished job reports them too)."""
    if record.state != JobState.RUNNING or record.worker != worker:
        return None
    for run in tiles.runs:
        run.queued_at = now
    record.tiles, record.stage, record.progress, record.heartbeat_at = tiles, "tiles", progress, now
    record.timings = timings
    return record


def start_tile(
    record: JobRecord,
    t: int,
    *,
    worker: str,
    pid: int,
    now: float,
    settings: Settings,
    cancel_asked: bool,
    owner_gone: bool,
) -> JobRecord | None:
    """Tile ``t`` queued (or running on a worker found gone) → running on ``worker``/``pid``.

    Past ``MSLNET_MAX_ATTEMPTS`` starts of the tile the job fails ``worker_lost``.
    """
    tiles = record.tiles
    if record.state != JobState.RUNNING or record.stage != "tiles" or tiles is None:
        return None
    if not 0 <= t < tiles.total or tiles.runs[t].state == TileState.DONE:
        return None
    run = tiles.runs[t]
    if run.state == TileState.RUNNING and not owner_gone:
        return None
    if cancel_asked:
        return _ended(record, JobState.CANCELLED, now, settings)
    run.attempts += 1
    if run.attempts > settings.max_attempts:
        _tile_failed(record, t)
        what = f"the worker running tile {t} stopped {run.attempts - 1} times"
        return _given_up(record, f"{what} (last {run.worker})", now, settings)
    run.state, run.worker, run.pid, run.heartbeat_at = TileState.RUNNING, worker, pid, now
    return record


def beat_tile(record: JobRecord, t: int, *, pid: int, now: float) -> JobRecord | None:
    """A heartbeat of tile ``t``'s own process."""
    tiles = record.tiles
    if record.state != JobState.RUNNING or tiles is None or not 0 <= t < tiles.total:
        return None
    run = tiles.runs[t]
    if run.state != TileState.RUNNING or run.pid != pid:
        return None
    run.heartbeat_at = now
    return record


def tile_done(
    record: JobRecord, t: int, *, worker: str, pid: int, now: float, progress: float
) -> JobRecord | None:
    """Tile ``t`` → done (its answers are written); the last one sets the stage
    ``assembling`` with no worker. Done is done whoever ran it: a tile's answers are the same."""
    tiles = record.tiles
    if record.state != JobState.RUNNING or record.stage != "tiles" or tiles is None:
        return None
    run = tiles.runs[t]
    if run.state == TileState.DONE:
        return None
    run.state, run.worker, run.pid, run.heartbeat_at = TileState.DONE, worker, pid, now
    tiles.done += 1
    record.progress, record.heartbeat_at = progress, now
    if tiles.done == tiles.total:
        record.stage, record.worker = "assembling", None
    return record


def assemble(record: JobRecord, *, worker: str, now: float) -> JobRecord | None:
    """A job whose tiles are all done and no one assembles → assembled by ``worker``."""
    if (
        record.state != JobState.RUNNING
        or record.stage != "assembling"
        or record.worker is not None
    ):
        return None
    record.worker, record.run_started_at, record.heartbeat_at = worker, now, now
    return record


def recover_tiles(record: JobRecord, *, now: float, settings: Settings) -> JobRecord | None:
    """Each running tile whose process went silent → queued again (``queued_at`` = ``now``:
    the sweep queues its task); None when none did."""
    tiles = record.tiles
    if record.state != JobState.RUNNING or record.stage != "tiles" or tiles is None:
        return None
    silent_runs = [
        run
        for run in tiles.runs
        if run.state == TileState.RUNNING and now - (run.heartbeat_at or now) > settings.stale_after
    ]
    for run in silent_runs:
        run.state, run.queued_at = TileState.QUEUED, now
    return record if silent_runs else None


def timed_out(
    record: JobRecord, *, now: float, settings: Settings, tile: int | None = None
) -> JobRecord | None:
    """running → failed ``timeout``: the hard time limit stopped the process that ran it (the
    job's own task, or the task of its ``tile``)."""
    if record.state != JobState.RUNNING:
        return None
    _tile_failed(record, tile)
    what = "the job" if tile is None else f"tile {tile}"
    return _ended(
        record,
        JobState.FAILED,
        now,
        settings,
        JobError(
            code=FailureCode.TIMEOUT,
            message=f"{what} ran past the hard time limit of {settings.task_time_limit:g} s "
            "and was stopped; split the cloud or raise MSLNET_TASK_TIME_LIMIT",
        ),
    )


def awaits_assembly(record: JobRecord) -> bool:
    """A running job whose tiles are all done and that no worker assembles yet: its task is in
    the queue (behind other jobs, maybe), or the broker lost it; no worker of it is silent."""
    return record.state == JobState.RUNNING and record.stage == "assembling" and not record.worker


def silent(record: JobRecord, now: float, settings: Settings) -> bool:
    """A running job whose worker has not written for ``MSLNET_STALE_AFTER`` seconds (while its
    tiles run, each tile's own worker counts instead: ``recover_tiles``; once they are done and
    until a worker takes its assembly, it has none: ``awaits_assembly``)."""
    if (record.stage == "tiles" and record.tiles is not None) or awaits_assembly(record):
        return False
    last = record.heartbeat_at or record.started_at or now
    return record.state == JobState.RUNNING and now - last > settings.stale_after


def recover(record: JobRecord, *, now: float, settings: Settings) -> JobRecord | None:
    """A silent running job → queued again while attempts remain, else failed.

    It fails ``timeout`` when its worker was still beating past the soft time limit (then the
    hard limit killed it, and running it again would end the same way), else ``worker_lost``.
    That limit is each task's own, so it counts from when the task running the job took it
    (``run_started_at``): a tiled job's assembler from its assembly, not from its planner's
    start (a killed assembler of a job whose tiles took longer than the limit, as a large
    scan's may behind other jobs, failed ``timeout`` instead of being run again).
    """
    if not silent(record, now, settings):
        return None
    started = record.run_started_at or record.started_at or now
    limit = settings.task_soft_time_limit or settings.task_time_limit
    if (record.heartbeat_at or started) - started >= limit:
        return timed_out(record, now=now, settings=settings)
    if record.attempts < settings.max_attempts and not record.cancel_requested:
        record.state, record.stage, record.progress = (
            JobState.QUEUED,
            None,
            _restart_progress(record),
        )
        return record
    if record.cancel_requested:
        return _ended(record, JobState.CANCELLED, now, settings)
    what = (
        f"the worker running this job ({record.worker}) stopped answering for over "
        f"{settings.stale_after:g} s, {record.attempts} time(s)"
    )
    return _given_up(record, what, now, settings)


def expire(record: JobRecord) -> JobRecord | None:
    """finished → expired: its files are deleted; the record stays for one more TTL."""
    if not record.finished or record.state == JobState.EXPIRED:
        return None
    record.state, record.results = JobState.EXPIRED, []
    return record
