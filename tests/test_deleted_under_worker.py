"""A job deleted while a worker runs it leaves no file behind, a tiled job that ends in its
assembly leaves no work files, a tiled job whose work files cannot be deleted still has its
callback queued, and callback URLs that the allow-list check and httpx read differently are
refused up front (in-process: ``JobRunner``s on a ``LocalStorage``, or on Redis and moto's S3
server, each with its own folder as another machine would have)."""

from __future__ import annotations

import subprocess
import sys
import time

import pytest

from service import housekeeping
from tests.service_fixtures import (
    REPO,
    MotoServer,
    RedisServer,
    new_job,
    wait_until,
)
from worker import callbacks, lifecycle, tiled
from worker.jobs import JobRecord, TileProgress, TileRun
from worker.runner import JobRunner, worker_name
from worker.settings import Settings
from worker.shared_storage import SharedStorage
from worker.states import JobState, TileState
from worker.storage import LocalStorage, Storage, open_storage


def deleting_on_share(storage: Storage, api: Storage, job_id: str, name: str) -> None:
    """Make the worker's first share of a file named ``name...`` delete the job first, through
    the API's storage ``api``: a DELETE landing while the worker writes."""
    share = storage.share

    def racing(key: str) -> None:
        if key.rpartition("/")[2].startswith(name) and api.read(job_id) is not None:
            api.delete(job_id)
        share(key)

    storage.share = racing


@pytest.fixture(scope="module")
def s3_servers(tmp_path_factory):
    """Redis and moto's S3 server, for ``SharedStorage``; the AWS_* variables to reach moto."""
    root = tmp_path_factory.mktemp("s3")
    redis, moto = RedisServer(root), MotoServer(root / "moto.log")
    redis.start()
    try:
        moto.start()
        yield redis.url, moto.create_bucket("scans")
    finally:
        moto.stop()
        redis.stop()


def job_files(storage: Storage, job_id: str) -> list[str]:
    """What is left of a job's files: in the store (S3) and in this process' folder."""
    left = sorted(str(p) for p in storage.local(storage.key(job_id, "")).rglob("*"))
    if storage.local(storage.key(job_id, "")).exists():
        left.append("the local folder")
    if isinstance(storage, SharedStorage):
        answer = storage.blobs.client.list_objects_v2(Bucket="scans", Prefix="")
        left += [o["Key"] for o in answer.get("Contents", []) if job_id in o["Key"]]
    return left


def machines(tmp_path, store: str, request, monkeypatch, **options) -> tuple[Settings, list]:
    """The settings of a job service on ``store`` ("local" or "s3") and three storages of it:
    a worker's, the API's and another worker's (on S3 each its own folder; locally the same)."""
    if store == "s3":
        redis_url, env = request.getfixturevalue("s3_servers")
        for name, value in env.items():
            monkeypatch.setenv(name, value)
        options.update(storage_url="s3://scans/t", broker_url=redis_url)
    settings = Settings(data_dir=tmp_path / "data", **options)
    storage = open_storage(settings)
    if store == "local":
        return settings, [storage] * 3
    others = [open_storage(settings.model_copy(update={"data_dir": tmp_path / n})) for n in "ab"]
    return settings, [storage, *others]


@pytest.mark.parametrize("store", ["local", "s3"])
@pytest.mark.parametrize(
    "n, deleted_at",
    [(3_000, "result."), (6_000, "plan.npz")],
    ids=["writing results", "planning tiles"],
)
def test_a_job_deleted_while_its_worker_writes_leaves_no_file(
    tmp_path, model_path, store, n, deleted_at, request, monkeypatch
):
    settings, (storage, api, _) = machines(
        tmp_path, store, request, monkeypatch, model_path=model_path, tile_points=4_000
    )
    queued = []
    runner = JobRunner(settings, storage, enqueue=lambda kind, args: queued.append(args))
    record = new_job(storage, tmp_path, n)
    deleting_on_share(storage, api, record.id, deleted_at)
    runner.run(record.id)
    assert storage.read(record.id) is None
    # what the worker wrote after the DELETE (results, the tiles' work files) is gone too:
    # with no record, nothing would ever expire it
    assert job_files(storage, record.id) == []
    assert queued == []  # a deleted job's tiles are not queued


@pytest.mark.parametrize("store", ["local", "s3"])
@pytest.mark.parametrize("end", ["failed", "cancelled"])
def test_a_tiled_job_that_ends_in_its_assembly_leaves_no_work_files(
    tmp_path, model_path, store, end, request, monkeypatch
):
    settings, (storage, api, other) = machines(
        tmp_path, store, request, monkeypatch, model_path=model_path, tile_points=4_000
    )
    queued = []
    runner = JobRunner(settings, storage, enqueue=lambda kind, args: queued.append((kind, args)))
    record = new_job(storage, tmp_path, 6_000)
    runner.run(record.id)  # plans, and queues the tiles
    for kind, args in list(queued):
        assert kind == "tile"
        runner.tiled.run_tile(*args, "worker@a")
    assert queued[-1] == ("detect", [record.id])
    assert storage.read(record.id).stage == "assembling"
    if end == "cancelled":  # as the API cancels a job awaiting its assembly: it ends at once
        api.request_cancel(record.id)
        api.update(record.id, lambda r: lifecycle.cancel(r, now=time.time(), settings=settings))
    else:  # a tile's answers the assembly cannot read
        garbage = tmp_path / "garbage.npz"
        garbage.write_bytes(b"not an npz")
        key = other.key(record.id, "work/tile-0.npz")
        if isinstance(other, SharedStorage):
            other.blobs.put_file(key, garbage)
        else:
            garbage.replace(other.local(key))
    # another worker assembles it (on S3 with nothing of the job's in its own folder)
    JobRunner(settings, other).run(record.id)
    assert other.read(record.id).state == end
    # not kept until the job expires: neither in the store nor in the assembler's folder
    assert [f for f in job_files(other, record.id) if "/work" in f] == []
    storage.drop_ended_copies()  # the first worker's next heartbeat: its copies go too
    assert [f for f in job_files(storage, record.id) if "/work" in f] == []


def test_a_second_delivery_of_a_planned_job_in_its_planners_own_process_leaves_it(tmp_path):
    """A job in its tiles stage names its planner as its worker. Its task delivered again (the
    sweep requeued it while a killed pool process restarted) to that same process was taken
    for a planner gone: the job was planned again, or on its last attempt failed
    ``worker_lost``."""
    storage, runner, notified = _notifying_runner(tmp_path)
    tiles = TileProgress(total=2, runs=[TileRun(state=TileState.RUNNING), TileRun()])
    record = _tiled_job(storage, tmp_path, tiles)
    record = storage.update(
        record.id,
        lambda r: r.model_copy(update={"worker": worker_name(), "attempts": 2}),
    )
    runner.run(record.id)  # this process planned it
    assert storage.read(record.id) == record and notified == []


def test_a_job_given_up_while_planning_leaves_no_work_files(tmp_path):
    """Its planner killed -9 twice while it wrote ``work/`` (the job had no tiles yet): the
    delivery that then gave the job up (``worker_lost``), or the sweep, left ``points.npy``,
    the cloud in tile order, until the job expired."""
    storage, runner, _ = _notifying_runner(tmp_path)
    settings = runner.settings
    jobs = []
    for _ in range(2):  # one given up by its next delivery, one by the sweep
        record = new_job(
            storage,
            tmp_path,
            1_000,
            state=JobState.RUNNING,
            stage="planning",
            worker="gone:1",
            attempts=settings.max_attempts,
            started_at=time.time() - 600,
            heartbeat_at=time.time() - 600,
        )
        storage.work_dir(record.id).mkdir()
        (storage.work_dir(record.id) / "points.npy").write_bytes(b"half the cloud")
        jobs.append(record.id)
    runner.run(jobs[0])
    assert housekeeping.sweep(settings, storage, None)["lost"] == 1
    for job_id in jobs:
        assert storage.read(job_id).error.code == "worker_lost"
        assert not storage.work_dir(job_id).exists()


def test_a_half_written_result_of_a_killed_attempt_goes_when_the_job_ends_or_expires(
    tmp_path, model_path
):
    """A worker killed mid-write (kill -9 at the stage ``write``) left ``.result.json.<random>.part``
    in the job's folder; the attempt that then finished the job left it there, and so did the
    expiry: it went only with the record, two TTLs later."""
    settings = Settings(data_dir=tmp_path / "data", model_path=model_path)
    storage = LocalStorage(settings.data_dir)
    record = new_job(storage, tmp_path, 3_000, attempts=1)  # queued again after the kill
    folder = storage.job_dir(record.id)
    (folder / ".result.json.tcdd0i6o.part").write_bytes(b'{"n_points": 30')
    JobRunner(settings, storage).run(record.id)
    assert storage.read(record.id).state == JobState.SUCCEEDED
    assert [p.name for p in folder.glob(".*")] == []
    (folder / ".result.ply.k1ll3d00.part").write_bytes(b"ply\n")  # a job no task tidied
    housekeeping.sweep(settings, storage, None, now=storage.read(record.id).expires_at + 1)
    assert sorted(p.name for p in folder.iterdir()) == ["job.json", "job.lock"]


def test_a_delete_killed_once_the_record_is_gone_leaves_no_file_in_the_store(
    tmp_path, s3_servers, monkeypatch
):
    """``SharedStorage.delete`` deleted the record, then the files: a process killed -9 in
    between (here as soon as the record's key went) left every blob of the job, named by no
    record, for good."""
    redis_url, env = s3_servers
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    settings = Settings(data_dir=tmp_path / "api", storage_url="s3://scans/k", broker_url=redis_url)
    storage = open_storage(settings)
    record = new_job(storage, tmp_path, 1_000, state=JobState.SUCCEEDED)
    for name in ["result.ply", *[f"work/tile-{t}.npz" for t in range(20)]]:
        storage.local(storage.key(record.id, name)).parent.mkdir(parents=True, exist_ok=True)
        storage.local(storage.key(record.id, name)).write_bytes(b"answers")
        storage.share(storage.key(record.id, name))

    def stored() -> list[str]:
        return [f for f in job_files(storage, record.id) if f.startswith("k/")]

    assert len(stored()) == 22  # the input, the result, the tiles' answers
    other = {**settings.model_dump(), "data_dir": str(tmp_path / "b")}
    script = (
        "from worker.settings import Settings; from worker.storage import open_storage; "
        f"open_storage(Settings(**{other!r})).delete({record.id!r})"
    )
    process = subprocess.Popen([sys.executable, "-c", script], cwd=REPO)
    try:
        wait_until(lambda: storage.read(record.id) is None, 30, interval=0.0005)
    finally:
        process.kill()
        process.wait()
    assert stored() == []


def test_a_tile_that_fails_still_queues_the_callback_when_its_work_files_cannot_go(
    tmp_path, monkeypatch
):
    storage, runner, notified = _notifying_runner(tmp_path)
    tiles = TileProgress(total=2, runs=[TileRun(state=TileState.RUNNING), TileRun()])
    record = _tiled_job(storage, tmp_path, tiles)

    def store_down(job_id: str) -> None:
        raise OSError("s3://scans/: cannot delete 'work/': cannot connect to the endpoint")

    monkeypatch.setattr(storage, "delete_work", store_down)
    runner.tiled.run_tile(record.id, 0, "worker@a")  # its plan is gone too: the tile fails
    ended = storage.read(record.id)
    assert ended.state == JobState.FAILED and ended.error.message.startswith("tile 0: ")
    assert [run.state for run in ended.tiles.runs] == [TileState.FAILED, TileState.ABANDONED]
    assert notified == [record.id]


def test_tiles_failing_or_stopping_after_their_job_ended_queue_no_second_callback(tmp_path):
    storage, runner, notified = _notifying_runner(tmp_path)
    record = _tiled_job(
        storage, tmp_path, TileProgress(total=3, runs=[TileRun() for _ in range(3)])
    )
    runner.tiled.run_tile(record.id, 0, "worker@a")  # no plan: tile 0 fails, the job with it
    assert notified == [record.id]
    # tiles 1 and 2 started before that and end after it: one fails too, one sees a cancel
    runner.tiled._tile_failed(record.id, 1, RuntimeError("no plan either"))
    storage.request_cancel(record.id)
    runner.tiled._tile_failed(record.id, 2, tiled._Cancelled())
    assert notified == [record.id]  # the job ended once: one callback


@pytest.mark.parametrize(
    "url",
    [
        "http://hooks.example/a\tb",  # urlsplit drops the tab; httpx refuses the URL
        "http://hooks.example/a\nb",
        " http://hooks.example/",  # urlsplit strips it; httpx: "missing an http:// protocol"
        "http://hooks.example/a b",
        "http://hooks.example/\x7f",
    ],
)
def test_a_callback_url_with_blanks_or_control_characters_is_refused(url):
    assert callbacks.refusal("http://hooks.example/ok", ["hooks.example"]) is None
    assert "spaces or control characters" in callbacks.refusal(url, ["hooks.example"])
    record = JobRecord(
        id="0" * 32,
        created_at=0.0,
        input_format="ply",
        input_filename="a.ply",
        callback_url=url,
        state=JobState.SUCCEEDED,
    )
    with pytest.raises(callbacks.DeliveryError):  # never an unexpected error in the task
        callbacks.deliver(record, Settings(callback_allowed_hosts=["hooks.example"]))


def _notifying_runner(tmp_path):
    """A local store, a runner on it, and the list of job ids whose callback it queued."""
    storage = LocalStorage(tmp_path / "data")
    notified = []
    runner = JobRunner(Settings(data_dir=tmp_path / "data"), storage, notify=notified.append)
    return storage, runner, notified


def _tiled_job(storage, tmp_path, tiles: TileProgress):
    """A running 1,000-point job in its tiles stage, with a callback."""
    return new_job(
        storage,
        tmp_path,
        1_000,
        state=JobState.RUNNING,
        stage="tiles",
        tiles=tiles,
        callback_url="http://hooks.example/done",
    )
