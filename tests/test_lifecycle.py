"""The job lifecycle's transitions and the job index, on real files (no broker needed)."""

from __future__ import annotations

import os
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from service import housekeeping
from tests.service_fixtures import REPO, wait_until
from worker import lifecycle
from worker.jobs import JobRecord, TileProgress, TileRun, index_row, new_job_id
from worker.settings import Settings
from worker.states import TERMINAL_STATES, JobState, TileState
from worker.storage import LocalStorage

SETTINGS = Settings(stale_after=10, task_soft_time_limit=100, task_time_limit=110, max_attempts=2)


def running(**fields) -> JobRecord:
    now = time.time()
    base = dict(
        id="a" * 32,
        state="running",
        worker="host:1",
        created_at=now - 50,
        started_at=now - 40,
        heartbeat_at=now - 30,
        attempts=1,
        input_format="ply",
        input_filename="a.ply",
    )
    return JobRecord(**{**base, **fields})


def store(storage: LocalStorage, record: JobRecord) -> None:
    upload = storage.new_upload_path()
    upload.write_bytes(b"ply\n")
    storage.create(record, upload)


def test_a_silent_job_is_queued_again_then_given_up_and_a_finished_one_is_left_alone():
    now = time.time()
    again = lifecycle.recover(running(), now=now, settings=SETTINGS)
    assert again.state == "queued" and again.attempts == 1
    lost = lifecycle.recover(running(attempts=2), now=now, settings=SETTINGS)
    assert lost.state == "failed" and lost.error.code == "worker_lost"
    # still beating past the soft limit: the hard limit killed it; running it again would too
    killed = running(started_at=now - 200, heartbeat_at=now - 95)
    assert lifecycle.recover(killed, now=now, settings=SETTINGS).error.code == "timeout"
    # the worker finished it just before the sweep took the lock: the finish stands
    done = lifecycle.end(running(), "succeeded", worker="host:1", now=now, settings=SETTINGS)
    assert done.state == "succeeded"
    assert lifecycle.recover(done, now=now + 100, settings=SETTINGS) is None
    assert lifecycle.recover(running(heartbeat_at=now - 1), now=now, settings=SETTINGS) is None


def test_only_the_jobs_own_worker_moves_it_and_a_second_delivery_does_not_take_it_over():
    now = time.time()
    record = running()
    assert lifecycle.end(record, "failed", worker="other:2", now=now, settings=SETTINGS) is None
    assert lifecycle.beat(record, worker="other:2", now=now) is None
    # a delivery that saw the job queued must not take it from the worker that claimed it since
    assert (
        lifecycle.start(record, worker="b:3", now=now, settings=SETTINGS, cancel_asked=False)
        is None
    )
    taken = lifecycle.start(
        record, worker="b:3", now=now, settings=SETTINGS, cancel_asked=False, replaces="host:1"
    )
    assert taken.worker == "b:3" and taken.attempts == 2
    cancelled = lifecycle.cancel(running(state="queued"), now=now, settings=SETTINGS)
    assert cancelled.state == "cancelled"
    assert lifecycle.cancel(cancelled, now=now, settings=SETTINGS) is None


def test_the_sweep_leaves_a_job_that_finished_while_it_looked(tmp_path):
    storage = LocalStorage(tmp_path)
    record = running(heartbeat_at=time.time() - 60)
    store(storage, record)
    storage.update(
        record.id,
        lambda r: lifecycle.end(
            r, "succeeded", worker="host:1", now=time.time(), settings=SETTINGS
        ),
    )
    # the index row still says running, as after a kill between the record and its row
    storage.index.put(index_row(record))
    counts = housekeeping.sweep(SETTINGS, storage, None)
    assert counts["lost"] == 0 and storage.read(record.id).state == "succeeded"
    assert storage.index.unfinished() == []  # and the row was put right


def test_the_sweep_failing_an_assembling_job_whose_worker_is_gone_drops_its_work_files(tmp_path):
    storage = LocalStorage(tmp_path)
    tiles = TileProgress(total=1, done=1, runs=[TileRun(state=TileState.DONE)])
    record = running(attempts=2, stage="assembling", tiles=tiles)  # its last attempt
    store(storage, record)
    work = storage.work_dir(record.id)
    work.mkdir()
    (work / "tile-0.npz").write_bytes(b"a tile's answers")
    counts = housekeeping.sweep(SETTINGS, storage, None)
    assert counts["lost"] == 1 and storage.read(record.id).error.code == "worker_lost"
    assert not work.exists()  # not kept until the job expires


def test_a_delete_killed_midway_leaves_nothing_once_the_sweep_has_run(tmp_path):
    """A DELETE moves the job's folder away under its lock, then deletes it; an API killed -9
    in between (seen: a 100k-point job, 5.8 MB) left it for good, named by no record."""
    storage = LocalStorage(tmp_path)
    record = running(state="succeeded", finished_at=time.time(), expires_at=time.time() + 60)
    store(storage, record)
    work = storage.work_dir(record.id)
    work.mkdir()
    for t in range(5_000):  # enough files that the kill lands while they are deleted
        (work / f"tile-{t}.npz").write_bytes(b"a tile's answers")
    script = f"from worker.storage import LocalStorage; LocalStorage({str(tmp_path)!r}).delete({record.id!r})"
    process = subprocess.Popen([sys.executable, "-c", script], cwd=REPO)
    try:
        wait_until(lambda: not storage.job_dir(record.id).exists(), 30, interval=0.0005)
    finally:
        process.kill()
        process.wait()

    def left() -> list[Path]:
        return [path for path in tmp_path.rglob("*") if record.id in str(path)]

    assert left() and storage.read(record.id) is None  # killed mid-way, the record gone
    housekeeping.sweep(SETTINGS, storage, None)
    assert left() == []


def test_the_heartbeat_of_a_worker_gone_for_an_hour_goes_with_the_sweep(tmp_path):
    """A worker beats under a name of its pid, so each start writes a new file in ``workers/``
    (``mslnet serve`` killed and started again on one data directory: two files, one of them
    dead), and nothing deleted a stopped or killed worker's: one more file at each restart, for
    good, each read by every ``/readyz``. Here a process beats as a worker does and is killed -9,
    then two hours pass (its file's time set back), and one live worker beats beside it."""
    storage = LocalStorage(tmp_path)
    script = (
        "import os, signal, sys; from worker.storage import LocalStorage; "
        "LocalStorage(sys.argv[1]).write_heartbeat(f'mslnet-{os.getpid()}@host', {'ready': True}); "
        "os.kill(os.getpid(), signal.SIGKILL)"
    )
    killed = subprocess.run([sys.executable, "-c", script, str(tmp_path)], cwd=REPO)
    assert killed.returncode == -9
    (dead,) = storage.workers_dir.iterdir()
    two_hours_ago = time.time() - 7200
    os.utime(dead, (two_hours_ago, two_hours_ago))
    storage.write_heartbeat("mslnet-1@host", {"ready": True})
    housekeeping.sweep(SETTINGS, storage, None)
    assert [p.name for p in storage.workers_dir.iterdir()] == ["mslnet-1@host.json"]
    assert [w["worker"] for w in storage.live_workers(60)] == ["mslnet-1@host"]


LISTER = """
import sys
from worker.storage import LocalStorage
storage = LocalStorage(sys.argv[1])
print("listing", flush=True)
while True:
    page = storage.index.page(owner=None, every_owner=True, state=None, limit=5)
    storage.read_many(page.ids)
"""


def test_a_job_listed_while_it_is_made_keeps_its_index_row(tmp_path):
    """``create`` indexes a job just before it writes its record; a listing (``GET /v1/jobs``:
    ``read_many``) reading in between took the row for a killed process' and dropped it: the
    job was then unlisted, uncounted by the queue cap and unseen by the sweep (2 of 200 uploads
    over HTTP with one client polling the list; here 148 of 1,000 made beside a process that
    lists without pause). Only a row whose job is ``UNRECORDED_ROW_AGE`` old goes now."""
    storage = LocalStorage(tmp_path)
    lister = subprocess.Popen(
        [sys.executable, "-c", LISTER, str(tmp_path)], cwd=REPO, stdout=subprocess.PIPE
    )
    try:
        assert lister.stdout.readline() == b"listing\n"
        ids = []
        for _ in range(300):
            record = running(id=new_job_id(), state="queued", created_at=time.time())
            store(storage, record)
            ids.append(record.id)
    finally:
        lister.kill()
        lister.wait()
    listed = storage.index.page(owner=None, every_owner=True, state=None, limit=500)
    assert sorted(listed.ids) == sorted(ids) and listed.total == 300
    assert [row.id for row in storage.index.unfinished()] == ids  # the sweep sees each one
    # a row left by a process killed before it wrote the record goes, once it is that old
    (storage.job_dir(ids[0]) / "job.json").unlink()
    storage.read_many([ids[0]])
    assert storage.index.page(owner=None, every_owner=True, state=None, limit=500).total == 300
    housekeeping.sweep(SETTINGS, storage, None, now=time.time() + 61)
    assert storage.index.page(owner=None, every_owner=True, state=None, limit=500).total == 299


def test_the_index_pages_by_owner_and_state_and_rebuilds_from_the_records(tmp_path):
    storage = LocalStorage(tmp_path)
    now = time.time()
    for i in range(30):
        store(
            storage,
            running(
                id=f"{i:032x}",
                owner="alice" if i % 3 else "bob",
                state="queued" if i % 2 else "running",
                created_at=now + i,
            ),
        )
    page = storage.index.page(owner="alice", every_owner=False, state="queued", limit=5)
    alice_queued = [f"{i:032x}" for i in range(29, -1, -1) if i % 3 and i % 2]
    assert page.total == len(alice_queued) and page.ids == alice_queued[:5]
    after = storage.index.page(
        owner="alice", every_owner=False, state="queued", limit=5, after=page.next
    )
    assert after.ids == alice_queued[5:10] and after.total == page.total
    assert storage.index.page(owner=None, every_owner=True, state=None, limit=100).total == 30
    storage.delete(f"{29:032x}")
    assert storage.index.counts() == {"queued": 14, "running": 15}
    (tmp_path / "index.db").unlink()
    for extra in ("index.db-wal", "index.db-shm"):
        (tmp_path / extra).unlink(missing_ok=True)
    assert LocalStorage(tmp_path).index.counts() == {"queued": 14, "running": 15}


def test_admission_is_atomic_across_threads_and_expires_abandoned_slots(tmp_path):
    storage = LocalStorage(tmp_path)
    store(storage, running(state="queued"))
    tokens, barrier = [], threading.Barrier(16)

    def take():
        barrier.wait()
        tokens.append(storage.index.reserve(4))

    threads = [threading.Thread(target=take) for _ in range(16)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert sum(t is not None for t in tokens) == 3  # 4 slots, one queued job holds one
    assert storage.index.reserve(4) is None
    later = time.time() + 2 * 3600
    assert storage.index.reserve(4, now=later) is not None  # slots of a killed upload expire


def test_cancel_and_finish_race_whichever_comes_first_stands_and_states_are_the_registrys():
    now = time.time()
    done = lifecycle.end(running(), "succeeded", worker="host:1", now=now, settings=SETTINGS)
    assert lifecycle.cancel(done, now=now, settings=SETTINGS) is None  # finished first
    cancelled = lifecycle.cancel(running(state="queued"), now=now, settings=SETTINGS)
    assert (
        lifecycle.end(cancelled, "succeeded", worker="host:1", now=now, settings=SETTINGS) is None
    )
    assert cancelled.state is JobState.CANCELLED and done.state is JobState.SUCCEEDED
    with pytest.raises(ValueError):
        lifecycle.end(running(), "succeded", worker="host:1", now=now, settings=SETTINGS)
    assert JobState.SUCCEEDED in TERMINAL_STATES and JobState.RUNNING not in TERMINAL_STATES


#: ``index.db`` as an earlier version wrote it: no ``callback_due`` column
_EARLIER_INDEX = """
CREATE TABLE jobs (
    id TEXT PRIMARY KEY, owner TEXT, state TEXT NOT NULL, created_at REAL NOT NULL,
    finished_at REAL, expires_at REAL
);
CREATE INDEX jobs_by_creation ON jobs (created_at, id);
CREATE TABLE reservations (token TEXT PRIMARY KEY, at REAL NOT NULL);
"""


def test_the_index_keeps_the_due_callbacks_and_upgrades_an_earlier_versions_file(tmp_path):
    storage = LocalStorage(tmp_path)
    ids = [f"{i:032x}" for i in range(3)]
    for job_id, url in zip(ids, ["http://h/a", "http://h/b", None], strict=True):
        store(storage, running(id=job_id, callback_url=url))
        storage.update(
            job_id,
            lambda r: lifecycle.end(
                r, "succeeded", worker="host:1", now=time.time(), settings=SETTINGS
            ),
        )
    assert sorted(storage.index.callbacks_due()) == ids[:2]  # the third has no callback
    storage.update(ids[1], lambda r: r.model_copy(update={"callback_state": "delivered"}))
    assert storage.index.callbacks_due() == [ids[0]]
    rows = [tuple(index_row(r))[:6] for r in storage.read_many(ids)]

    for name in ("index.db", "index.db-wal", "index.db-shm"):
        (tmp_path / name).unlink(missing_ok=True)
    with sqlite3.connect(tmp_path / "index.db") as old:
        old.executescript(_EARLIER_INDEX)
        old.executemany("INSERT INTO jobs VALUES (?, ?, ?, ?, ?, ?)", rows)
    upgraded = LocalStorage(tmp_path)
    assert upgraded.index.callbacks_due() == [ids[0]]
    assert upgraded.index.counts() == {"succeeded": 3}
    assert LocalStorage(tmp_path).index.callbacks_due() == [ids[0]]  # upgraded once, kept
    upgraded.update(
        ids[0], lambda r: r.model_copy(update={"callback_state": "failed after 6 attempts"})
    )
    assert upgraded.index.callbacks_due() == []


def test_a_job_awaiting_its_assembly_is_cancelled_at_once_and_its_assembly_then_does_nothing():
    """Its tiles all done and no worker on its assembly yet: the cancel only flagged it, and the
    job ran until a worker took the assembly. One a worker assembles is still stopped by it."""
    now = time.time()
    tiles = TileProgress(total=2, done=2, runs=[TileRun(state=TileState.DONE)] * 2)
    waiting = running(stage="assembling", worker=None, tiles=tiles)
    cancelled = lifecycle.cancel(waiting.model_copy(deep=True), now=now, settings=SETTINGS)
    assert cancelled.state == "cancelled" and cancelled.finished_at == now
    assert lifecycle.assemble(cancelled, worker="host:2", now=now) is None
    assert lifecycle.tile_done(cancelled, 1, worker="host:2", pid=2, now=now, progress=1) is None
    assembling = lifecycle.assemble(waiting, worker="host:2", now=now)
    flagged = lifecycle.cancel(assembling, now=now, settings=SETTINGS)
    assert flagged.state == "running" and flagged.cancel_requested


def test_an_assembly_run_again_keeps_the_progress_its_tiles_made():
    """Its assembler killed, a tiled job is run again (redelivered, or queued again by the
    sweep) from its assembly: its progress stays where its tiles took it, not back to 0."""
    now = time.time()
    tiles = TileProgress(total=2, done=2, runs=[TileRun(state=TileState.DONE)] * 2)
    assembling = running(stage="assembling", progress=0.95, tiles=tiles)
    again = lifecycle.recover(assembling.model_copy(deep=True), now=now, settings=SETTINGS)
    assert again.state == "queued" and again.progress == 0.95
    taken = lifecycle.start(
        assembling, worker="b:3", now=now, settings=SETTINGS, cancel_asked=False, replaces="host:1"
    )
    assert taken.worker == "b:3" and taken.progress == 0.95
    # a job run whole starts from 0 again
    whole = lifecycle.recover(
        running(stage="descriptors", progress=0.5), now=now, settings=SETTINGS
    )
    assert whole.progress == 0.0


def test_an_ended_job_has_no_stage_however_it_ended():
    """A cancelled tiled job kept ``stage: "tiles"`` (a failed one the stage it failed in),
    where a succeeded one has none: ``stage`` is the one running now, and its state says how
    it ended (``mslnet submit``'s bar and the dashboard show the state when there is none)."""
    now = time.time()
    tiles = TileProgress(total=2, runs=[TileRun(state="running"), TileRun()])
    in_tiles = dict(stage="tiles", tiles=tiles, progress=0.3)
    ended = [
        lifecycle.cancel(running(**in_tiles), now=now, settings=SETTINGS),
        lifecycle.cancel(running(state="queued", stage="read"), now=now, settings=SETTINGS),
        lifecycle.stop(running(**in_tiles), "cancelled", now=now, settings=SETTINGS, tile=0),
        lifecycle.stop(
            running(**in_tiles), "failed", now=now, settings=SETTINGS, tile=0, error=None
        ),
        lifecycle.end(
            running(stage="descriptors"), "failed", worker="host:1", now=now, settings=SETTINGS
        ),
        lifecycle.end(
            running(stage="write"), "succeeded", worker="host:1", now=now, settings=SETTINGS
        ),
        lifecycle.timed_out(running(**in_tiles), now=now, settings=SETTINGS, tile=1),
        lifecycle.recover(running(stage="graph", attempts=2), now=now, settings=SETTINGS),
    ]
    assert [r.state for r in ended] == [
        "cancelled",
        "cancelled",
        "cancelled",
        "failed",
        "failed",
        "succeeded",
        "failed",
        "failed",
    ]
    assert [r.stage for r in ended] == [None] * len(ended)
    assert [r.progress for r in ended[:3]] == [0.3, 0.0, 0.3]  # where it stopped
