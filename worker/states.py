"""The states of a job and of a tile task, declared once: the job record, the index's SQL, the
API's schema, the metrics and the lifecycle all read them here (a module of its own so that
``worker.index``, which ``worker.jobs`` imports, can use them too)."""

from enum import StrEnum


class JobState(StrEnum):
    """Where a job is; the string is what the API and the index store."""

    QUEUED = "queued"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    CANCELLED = "cancelled"
    EXPIRED = "expired"


class TileState(StrEnum):
    """Where one tile task of a tiled job is, with a one-line ``meaning`` (the API's schema
    shows it). Once the job has ended no tile reads queued or running: each one not done
    says why it never will be."""

    def __new__(cls, value: str, meaning: str):
        member = str.__new__(cls, value)
        member._value_, member.meaning = value, meaning
        return member

    QUEUED = "queued", "waiting for a worker"
    RUNNING = "running", "a worker scores it now"
    DONE = "done", "its answers are written"
    FAILED = "failed", "it ended the job: its data, its time limit or its worker lost too often"
    CANCELLED = "cancelled", "the job was cancelled before it was done"
    ABANDONED = "abandoned", "the job failed (another tile, or its planner) before it was done"


#: the states a job never leaves (except to expire)
TERMINAL_STATES = frozenset(
    {JobState.SUCCEEDED, JobState.FAILED, JobState.CANCELLED, JobState.EXPIRED}
)
#: the states whose results (or reasons) are kept until their expiry
EXPIRABLE_STATES = TERMINAL_STATES - {JobState.EXPIRED}
#: the states of a tile that its job has not ended yet (``lifecycle`` settles them when it does)
UNFINISHED_TILE_STATES = frozenset({TileState.QUEUED, TileState.RUNNING})
#: the states the sweep watches (a worker may have died under them)
LIVE_STATES = frozenset({JobState.QUEUED, JobState.RUNNING})


def sql_list(states) -> str:
    """``states`` as an SQL list literal in a fixed order, e.g. ``('queued', 'running')``."""
    return "(" + ", ".join(f"'{s}'" for s in sorted(states)) + ")"


class CallbackState(StrEnum):
    """How a job's callback stands: a record's ``callback_state`` is one of these words, the
    last two followed by why (``retrying (attempt 2: ...)``, ``failed after 6 attempts: ...``)."""

    PENDING = "pending"  # the job ended; its delivery is queued
    RETRYING = "retrying"  # an attempt failed; another is queued
    DELIVERED = "delivered"
    FAILED = "failed"  # no more attempts (a permanent answer, or the retries spent)


def callback_due(state: str | None) -> bool:
    """A callback still to deliver: ``pending`` or ``retrying ...``."""
    return state is not None and state.startswith((CallbackState.PENDING, CallbackState.RETRYING))
