"""A job's progress and stage move through its last steps (assembling its tiles, writing its
results, tracing its curves) and never go back: in-process, a ``JobRunner`` on a
``LocalStorage``, every record it writes seen as it is written."""

from __future__ import annotations

from tests.service_fixtures import new_job
from worker.jobs import JobParameters
from worker.runner import JobRunner
from worker.settings import Settings
from worker.states import JobState
from worker.storage import LocalStorage

TILE = 4_000


def _watched(tmp_path, model_path) -> tuple[LocalStorage, JobRunner, list]:
    """A runner whose storage notes each record it writes: (stage, progress, state)."""
    storage = LocalStorage(tmp_path / "data")
    settings = Settings(data_dir=tmp_path / "data", model_path=model_path, tile_points=TILE)
    seen, update = [], storage.update

    def noted(job_id, change):
        record = update(job_id, change)
        if record is not None:
            seen.append((record.stage, record.progress, record.state))
        return record

    storage.update = noted
    queued = []
    runner = JobRunner(settings, storage, enqueue=lambda kind, args: queued.append((kind, args)))
    runner.queued = queued
    return storage, runner, seen


def _moves_through(seen: list, steps: tuple[str, ...]) -> None:
    progress = [p for _, p, _ in seen]
    assert progress == sorted(progress), seen  # never back
    assert seen[-1][:3] == (None, 1.0, JobState.SUCCEEDED), seen[-1]
    for step in steps:
        values = [p for stage, p, _ in seen if stage == step]
        assert len(set(values)) >= 2, (step, seen)  # it moves within the step
    # and from step to step: each one starts past where the one before it ended
    ends = [max(p for stage, p, _ in seen if stage == step) for step in steps]
    starts = [min(p for stage, p, _ in seen if stage == step) for step in steps]
    assert all(start >= end for start, end in zip(starts[1:], ends)), seen
    assert ends[-1] > 0.98, seen


def test_a_tiled_jobs_progress_moves_through_its_assembly_writing_and_curves(tmp_path, model_path):
    storage, runner, seen = _watched(tmp_path, model_path)
    record = new_job(storage, tmp_path, 2 * TILE + 1_000, JobParameters(curves=True))
    runner.run(record.id)  # plans, queues the tiles
    for _kind, args in list(runner.queued):
        runner.tiled.run_tile(*args, "worker@a")
    tiles_end = seen[-1][1]
    assert runner.queued[-1] == ("detect", [record.id]) and seen[-1][0] == "assembling"
    runner.run(record.id)  # assembles, writes, traces
    _moves_through(seen, ("assembling", "write", "curves"))
    # the last steps have a share of their own (11 % with curves), not the 5 % the tiles left
    assert tiles_end < 0.92, seen


def test_a_whole_jobs_progress_moves_through_writing_and_curves(tmp_path, model_path):
    storage, runner, seen = _watched(tmp_path, model_path)
    record = new_job(storage, tmp_path, TILE - 1_000, JobParameters(curves=True))
    runner.run(record.id)
    _moves_through(seen, ("write", "curves"))
    detected = max(p for stage, p, _ in seen if stage not in ("write", "curves", None))
    assert detected < 0.9, seen
