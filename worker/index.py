"""The job index: which jobs exist, whose, in which state; and the queue's admission slots.

The job records (``jobs/<id>/job.json``) stay the truth about each job. The index is a copy of
the few fields that listing, counting, sweeping and admission ask about (owner, state, creation,
finish and expiry times), in one SQLite file beside the records (``MSLNET_DATA_DIR/index.db``),
so none of them reads every record: a page of 50 jobs reads 50 records whatever the history.

Consistency with the records, when any process may be killed between two writes:

- a job's row is written *before* its record is created and removed *after* its folder is gone,
  so the index never misses a job; a row whose record is gone is dropped when it is next met;
- a state change writes the record, then the row, both under the record's lock; a row left behind
  by a kill is corrected by the next sweep (``JobIndex.unfinished`` lists the rows it re-reads);
- a missing index file (a new or an older data directory) is rebuilt from the records once; one
  of an earlier version without the ``callback_due`` column gets it (``upgraded``: the storage
  then marks the records whose callback is due, once).

``callback_due`` marks the finished jobs whose callback is still to deliver, so the sweep re-queues
a callback the broker lost by reading those rows alone (``JobIndex.callbacks_due``), not every
finished job's record.

Admission (``MSLNET_MAX_QUEUED``): ``reserve`` counts queued jobs plus unexpired reservations and
adds one in a single write transaction, so concurrent uploads cannot all pass a nearly full queue;
a reservation becomes the job's queued row when the job is created, or is released on failure;
one left by a killed process goes at the next ``reserve`` on its host (its token names its host
and process: ``dead_reservations``), and on any host after ``RESERVATION_TTL``.

SQLite needs working POSIX locks: a local disk, or a shared volume whose locks work across
machines (NFSv4, most cloud file systems). WAL journaling lets readers run beside a writer.
"""

from __future__ import annotations

import os
import socket
import sqlite3
import threading
import time
import uuid
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import NamedTuple

from worker.processes import pid_alive
from worker.states import EXPIRABLE_STATES, LIVE_STATES, JobState, sql_list

#: seconds an admission slot is held for a job that was never created (a killed API process)
RESERVATION_TTL = 3600.0


def reservation_token() -> str:
    """A new reservation's token: ``<host>:<pid>:<random>``, this process' (``dead_reservations``)."""
    return f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex}"


def dead_reservations(tokens: Iterable[str]) -> list[str]:
    """Those of ``tokens`` taken by a process of this host that is gone (an API killed with
    uploads in flight: they will never finish, and their slots held the queue full for
    ``RESERVATION_TTL``)."""
    host, gone = socket.gethostname(), []
    for token in tokens:
        owner, _, pid = token.rpartition(":")[0].rpartition(":")
        if owner == host and pid.isdigit() and not pid_alive(int(pid)):
            gone.append(token)
    return gone


# The (..., created_at, id) indexes serve a listing's page from the index alone, in its order and
# from its cursor on (``JobIndex.page``); the (owner|state, created_at) ones of earlier versions
# are their prefixes, dropped.
_SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    id TEXT PRIMARY KEY, owner TEXT, state TEXT NOT NULL, created_at REAL NOT NULL,
    finished_at REAL, expires_at REAL, callback_due INTEGER NOT NULL DEFAULT 0
);
DROP INDEX IF EXISTS jobs_by_owner;
DROP INDEX IF EXISTS jobs_by_state;
CREATE INDEX IF NOT EXISTS jobs_by_creation ON jobs (created_at, id);
CREATE INDEX IF NOT EXISTS jobs_by_owner_creation ON jobs (owner, created_at, id);
CREATE INDEX IF NOT EXISTS jobs_by_state_creation ON jobs (state, created_at, id);
CREATE INDEX IF NOT EXISTS jobs_by_finish ON jobs (finished_at);
CREATE INDEX IF NOT EXISTS jobs_by_callback ON jobs (id) WHERE callback_due;
CREATE TABLE IF NOT EXISTS reservations (token TEXT PRIMARY KEY, at REAL NOT NULL);
"""
_INSERT = (
    "INSERT OR REPLACE INTO jobs (id, owner, state, created_at, finished_at, expires_at,"
    " callback_due) VALUES (?, ?, ?, ?, ?, ?, ?)"
)


class IndexRow(NamedTuple):
    id: str
    owner: str | None
    state: str
    created_at: float
    finished_at: float | None
    expires_at: float | None
    #: a finished job whose callback is still to deliver (``worker.states.callback_due``)
    callback_due: bool = False


class PageKey(NamedTuple):
    """A job's place in the order of every job listing, ``(created_at, id)`` descending: newest
    first, ties by id (both indexes keep it: ``JobIndex.page``, ``RedisIndex.page``)."""

    created_at: float
    id: str


class Page(NamedTuple):
    """One page of a job listing (``page``)."""

    ids: list[str]
    #: the key of the page's last job when more jobs follow it, else None
    next: PageKey | None
    #: how many jobs match in all
    total: int


def _row(values: tuple) -> IndexRow:
    """An ``IndexRow`` from a ``SELECT *`` of ``jobs`` (SQLite gives the flag as 0 or 1)."""
    return IndexRow(*values[:6], bool(values[6]))


class JobIndex:
    """The index of one data directory. Safe to share between threads; reopened after a fork."""

    def __init__(self, path: Path | str) -> None:
        self.path = Path(path)
        #: True when the file is new: the caller rebuilds it from the records
        self.created = not self.path.exists()
        self._lock = threading.Lock()
        self._connection: sqlite3.Connection | None = None
        self._pid = -1
        #: True when this opening added ``callback_due`` to an earlier version's rows (all 0):
        #: the caller marks the due ones (``put``)
        self.upgraded = self._add_callback_column()
        with self._lock:
            self._db().executescript(_SCHEMA)  # its own transaction

    def _add_callback_column(self) -> bool:
        """Add ``callback_due`` to a ``jobs`` table without it; in one write transaction, so of
        processes opening the same old file at once exactly one adds it (and says so)."""
        with self._write() as db:
            columns = [c[1] for c in db.execute("PRAGMA table_info(jobs)")]
            if not columns or "callback_due" in columns:
                return False
            db.execute("ALTER TABLE jobs ADD COLUMN callback_due INTEGER NOT NULL DEFAULT 0")
            return True

    def _db(self) -> sqlite3.Connection:
        if self._connection is None or self._pid != os.getpid():
            connection = sqlite3.connect(
                self.path, timeout=30.0, isolation_level=None, check_same_thread=False
            )
            connection.execute("PRAGMA journal_mode=WAL")
            connection.execute("PRAGMA synchronous=NORMAL")
            self._connection, self._pid = connection, os.getpid()
        return self._connection

    @contextmanager
    def _write(self) -> Iterator[sqlite3.Connection]:
        """One write transaction, taken at once (``BEGIN IMMEDIATE``) so reads inside it hold."""
        with self._lock:
            db = self._db()
            db.execute("BEGIN IMMEDIATE")
            try:
                yield db
            except BaseException:
                db.execute("ROLLBACK")
                raise
            db.execute("COMMIT")

    def _read(self, sql: str, args: tuple = ()) -> list[tuple]:
        with self._lock:
            return self._db().execute(sql, args).fetchall()

    # -- rows ----------------------------------------------------------------------------------
    def put(self, row: IndexRow, *, reservation: str | None = None) -> None:
        """Insert or replace a job's row; a job created on a reservation takes its place."""
        with self._write() as db:
            db.execute(_INSERT, tuple(row))
            if reservation is not None:
                db.execute("DELETE FROM reservations WHERE token = ?", (reservation,))

    def remove(self, job_id: str, *, created_before: float | None = None) -> None:
        """Drop a job's row; with ``created_before``, only the row of a job created before then."""
        with self._write() as db:
            if created_before is None:
                db.execute("DELETE FROM jobs WHERE id = ?", (job_id,))
            else:
                db.execute(
                    "DELETE FROM jobs WHERE id = ? AND created_at < ?", (job_id, created_before)
                )

    def rebuild(self, rows: Iterable[IndexRow]) -> None:
        """Replace every job row by ``rows`` (the records' own fields)."""
        with self._write() as db:
            db.execute("DELETE FROM jobs")
            db.executemany(_INSERT, map(tuple, rows))

    # -- questions -----------------------------------------------------------------------------
    def page(
        self,
        *,
        owner: str | None,
        every_owner: bool,
        state: str | None,
        limit: int,
        after: PageKey | None = None,
    ) -> Page:
        """One page of jobs in ``PageKey`` order after the key ``after`` (keyset pagination: a page
        costs its rows whatever the history, and jobs created or deleted meanwhile shift no
        other job between pages), the key of its last job when more follow, the total."""
        where, args = [], []
        if not every_owner:
            where.append("owner IS ?")
            args.append(owner)
        if state is not None:
            where.append("state = ?")
            args.append(state)
        clause = f" WHERE {' AND '.join(where)}" if where else ""
        total = self._read(f"SELECT count(*) FROM jobs{clause}", tuple(args))[0][0]
        if after is not None:
            where.append("(created_at, id) < (?, ?)")
            args += [after.created_at, after.id]
        clause = f" WHERE {' AND '.join(where)}" if where else ""
        rows = self._read(
            f"SELECT created_at, id FROM jobs{clause} ORDER BY created_at DESC, id DESC LIMIT ?",
            (*args, limit + 1),
        )
        keys = [PageKey(*row) for row in rows]
        return Page(
            [k.id for k in keys[:limit]], keys[limit - 1] if len(keys) > limit else None, int(total)
        )

    def counts(self) -> dict[str, int]:
        return dict(self._read("SELECT state, count(*) FROM jobs GROUP BY state"))

    def unfinished(self) -> list[IndexRow]:
        """Rows of queued and running jobs, oldest first (the sweep re-reads their records)."""
        rows = self._read(
            f"SELECT * FROM jobs WHERE state IN {sql_list(LIVE_STATES)} ORDER BY created_at"
        )
        return [_row(row) for row in rows]

    def due(self, now: float, purge_after: float) -> tuple[list[str], list[str]]:
        """(finished jobs past their expiry, expired jobs past ``purge_after`` more seconds)."""
        expire = self._read(
            f"SELECT id FROM jobs WHERE state IN {sql_list(EXPIRABLE_STATES)} AND expires_at < ?",
            (now,),
        )
        purge = self._read(
            "SELECT id FROM jobs WHERE state = ? AND expires_at < ?",
            (JobState.EXPIRED, now - purge_after),
        )
        return [i for (i,) in expire], [i for (i,) in purge]

    def callbacks_due(self) -> list[str]:
        """Ids of the finished jobs whose callback is still to deliver (the sweep checks that
        the broker holds each one's message)."""
        return [i for (i,) in self._read("SELECT id FROM jobs WHERE callback_due")]

    def finished_since(self, since: float) -> list[str]:
        rows = self._read(
            "SELECT id FROM jobs WHERE finished_at >= ? AND state != ?", (since, JobState.EXPIRED)
        )
        return [i for (i,) in rows]

    # -- admission -----------------------------------------------------------------------------
    def reserve(self, limit: int, now: float | None = None) -> str | None:
        """Take one of ``limit`` queue slots (queued jobs + reservations); None when all are taken."""
        now = time.time() if now is None else now
        with self._write() as db:
            db.execute("DELETE FROM reservations WHERE at < ?", (now - RESERVATION_TTL,))
            held = [token for (token,) in db.execute("SELECT token FROM reservations")]
            db.executemany(
                "DELETE FROM reservations WHERE token = ?",
                [(token,) for token in dead_reservations(held)],
            )
            (queued,) = db.execute(
                "SELECT count(*) FROM jobs WHERE state = ?", (JobState.QUEUED,)
            ).fetchone()
            (held,) = db.execute("SELECT count(*) FROM reservations").fetchone()
            if queued + held >= limit:
                return None
            token = reservation_token()
            db.execute("INSERT INTO reservations VALUES (?, ?)", (token, now))
            return token

    def release(self, token: str) -> None:
        with self._write() as db:
            db.execute("DELETE FROM reservations WHERE token = ?", (token,))
