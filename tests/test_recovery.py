"""The job record is the truth, with real processes: a killed worker main process, a Redis that
lost its queue, the hard time limit, concurrent admission, and the API under load on a long
history. Its own stack, with a sweep every second and a 3 s stale time."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import sqlite3
import subprocess
import sys
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import httpx
import pytest
import redis as redis_client

from service import housekeeping
from tests.service_fixtures import (
    REPO,
    ApiServer,
    WorkerProcess,
    api_process,
    cube_points,
    free_port,
    ply_bytes,
    quick_recovery,
    redis_settings,
    running,
    settings_env,
    submit,
    wait_for_job,
    wait_until,
)
from worker.client import QueueClient
from worker.jobs import JobRecord, TileProgress, TileRun, new_job_id
from worker.storage import LocalStorage


@pytest.fixture(scope="module")
def recovery(tmp_path_factory, model_path):
    root = tmp_path_factory.mktemp("recovery")
    options = quick_recovery(
        model_path,
        queue="recovery",
        stale_after=3,
        publish_timeout=1.0,
        callback_allowed_hosts=["127.0.0.1"],
    )
    redis, settings = redis_settings(root, **options)
    api = ApiServer(settings)
    with running(api, servers=[redis]) as client:
        yield settings, redis, api, client, root


@contextlib.contextmanager
def _worker(settings, log):
    worker = WorkerProcess(settings, log)
    worker.start()
    try:
        yield worker
    finally:
        pids = worker._tree() if worker.process and worker.process.poll() is None else []
        worker.stop()
        for pid in pids:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)


def _wait_running(storage, job_id: str) -> None:
    """Until job ``job_id`` runs past reading its cloud (on a worker to kill or freeze)."""
    wait_until(
        lambda: (r := storage.read(job_id)) and r.state == "running" and r.stage != "read",
        60,
        what="the job to run",
    )


def test_worker_main_process_killed_mid_job_finishes_on_a_new_worker(recovery):
    settings, _, _, client, root = recovery
    storage = LocalStorage(settings.data_dir)
    with _worker(settings, root / "w1.log") as first:
        job_id = submit(client, cube_points(60_000, seed=31))
        _wait_running(storage, job_id)
        pool = first._tree()[1:]
        os.kill(first.process.pid, signal.SIGKILL)  # the main process: no one acks or requeues
        first.process.wait(10)
        for pid in pool:  # its pool goes with it, as when a container or machine dies
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
    with _worker(settings, root / "w2.log"):
        job = wait_for_job(client, job_id, timeout=120)
    assert job["state"] == "succeeded", job
    assert job["attempts"] == 2 and job["n_points"] == 60_000


def test_a_worker_frozen_past_the_stale_time_leaves_the_run_that_took_over_alone(recovery):
    """A worker frozen (SIGSTOP: a paused container, a hung shared volume, a machine swapping)
    for over ``MSLNET_STALE_AFTER`` mid-job: the sweep queued the job again and a second worker
    ran it to its end. Thawed, the first went on and wrote every result file again over the
    second's after the job had succeeded (with workers of two models, the PLY of one beside
    the record of the other). It now stops at its next report, the job taken over."""
    settings, _, _, client, root = recovery
    storage = LocalStorage(settings.data_dir)
    with _worker(settings, root / "w-frozen.log") as first:
        job_id = submit(client, cube_points(60_000, seed=35))
        _wait_running(storage, job_id)
        with first.frozen(storage.job_dir(job_id) / "job.lock"):
            wait_until(
                lambda: storage.read(job_id).state == "queued", 30, what="the sweep to requeue it"
            )
            with _worker(settings, root / "w-took-over.log"):
                job = wait_for_job(client, job_id, timeout=120)
        assert job["state"] == "succeeded" and job["attempts"] == 2, job
        results = sorted(storage.job_dir(job_id).glob("result.*"))
        written = {path.name: path.stat().st_mtime_ns for path in results}
        wait_until(  # thawed, the first worker's task runs on to its end
            lambda: " succeeded in " in first.log_tail(100_000),
            60,
            interval=0.2,
            what="the first worker's task to end",
        )
        assert {path.name: path.stat().st_mtime_ns for path in results} == written
        assert client.get(f"/v1/jobs/{job_id}").json() == job


def test_jobs_queued_when_redis_restarts_empty_all_finish(recovery):
    settings, redis, _, client, root = recovery
    ids = [submit(client, cube_points(800, seed=40 + i)) for i in range(3)]
    redis.stop()  # no persistence: the three messages are gone
    redis.start()
    queue = QueueClient(settings)
    assert queue.held_jobs() == set()
    wait_until(lambda: queue.held_jobs() == set(ids), 30, what="the sweep to queue them again")
    # a worker that takes one while its pool warms up, killed -9 before it claims it: the
    # message stayed "delivered" (held) until the visibility timeout, the job queued till then
    doomed = WorkerProcess(settings, root / "w-doomed.log")
    doomed.start(wait=False)
    broker = redis_client.Redis.from_url(redis.url)
    wait_until(lambda: broker.hlen("unacked"), 60, interval=0.005, what="a message taken")
    for pid in doomed._tree():
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
    doomed.stop()
    records = map(LocalStorage(settings.data_dir).read, ids)
    assert [record.state for record in records] == ["queued"] * 3  # none claimed
    with _worker(settings, root / "w3.log"):
        jobs = [wait_for_job(client, job_id, timeout=120) for job_id in ids]
    assert [j["state"] for j in jobs] == ["succeeded"] * 3, jobs
    assert all(j["attempts"] == 1 for j in jobs)


class _Hook(BaseHTTPRequestHandler):
    """A callback receiver that answers 204 and counts the POSTs per path."""

    hits: dict = {}
    delay = 0.0  # seconds it takes to answer its first POST, after counting it

    def do_POST(self):  # noqa: N802
        self.rfile.read(int(self.headers["Content-Length"]))
        type(self).hits[self.path] = type(self).hits.get(self.path, 0) + 1
        if sum(type(self).hits.values()) == 1:
            time.sleep(self.delay)
        self.send_response(204)
        self.end_headers()

    def log_message(self, *args):
        pass


@contextlib.contextmanager
def _receiver(delay: float = 0.0):
    _Hook.hits, _Hook.delay = {}, delay
    server = ThreadingHTTPServer(("127.0.0.1", 0), _Hook)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        yield f"http://127.0.0.1:{server.server_port}"
    finally:
        server.shutdown()


def test_a_job_that_ends_while_redis_is_down_calls_back_once_redis_is_back(recovery):
    settings, redis, _, client, root = recovery
    storage = LocalStorage(settings.data_dir)
    with _receiver() as hook, _worker(settings, root / "w-callback.log") as worker:
        response = client.post(
            "/v1/jobs",
            files={"file": ("scan.ply", ply_bytes(cube_points(60_000, seed=33)))},
            data={"callback_url": f"{hook}/ended"},
        )
        assert response.status_code == 202, response.text
        job_id = response.json()["id"]
        _wait_running(storage, job_id)
        with worker.frozen(storage.job_dir(job_id) / "job.lock"):
            redis.stop()  # the job ends while the broker is down: its callback is not queued
        ended = wait_until(
            lambda: (r := storage.read(job_id)) and r.finished and r, 60, what="the job to end"
        )
        assert ended.state == "succeeded" and ended.callback_state == "pending", ended
        wait_until(
            lambda: f"could not queue the callback of job {job_id}" in worker.log_tail(100_000),
            30,
            interval=0.2,
            what="the worker to give up queueing the callback",
        )
        redis.start()  # empty: no message of the job, nor of its callback
        wait_until(
            lambda: storage.read(job_id).callback_state == "delivered",
            40,
            interval=0.2,
            what=f"the callback to be delivered\n{worker.log_tail()}",
        )
        time.sleep(1.5)  # one more sweep: the callback, delivered, is not queued again
    assert _Hook.hits == {"/ended": 1}
    assert storage.index.callbacks_due() == []


def test_a_callback_in_flight_as_redis_restarts_reaches_its_receiver_once(recovery):
    """Redis restarted empty while a callback's POST waits for its receiver's answer: the
    message the worker holds is in no Redis now, so the sweep queues the callback again
    (``MSLNET_STALE_AFTER`` after the job ended, as for a message the broker lost), and the
    worker ran that second message once the first delivery had ended and recorded
    ``delivered``: the receiver got two POSTs of one job. A callback no longer due is not sent
    again. One worker, so the second message runs after the first delivery."""
    settings, redis, _, client, root = recovery
    storage, queue = LocalStorage(settings.data_dir), QueueClient(settings)
    with _receiver(delay=5.0) as hook, _worker(settings, root / "w-restored.log"):
        response = client.post(
            "/v1/jobs",
            files={"file": ("scan.ply", ply_bytes(cube_points(2_000, seed=34)))},
            data={"callback_url": f"{hook}/slow"},
        )
        assert response.status_code == 202, response.text
        job_id = response.json()["id"]
        wait_until(lambda: _Hook.hits, 60, interval=0.01, what="the callback's POST")
        redis.stop()
        redis.start()
        wait_until(
            lambda: storage.read(job_id).callback_state == "delivered",
            30,
            interval=0.1,
            what="the callback to be delivered",
        )
        wait_until(  # the message given back (or queued again by the sweep) is taken and run
            lambda: queue.held_jobs() == set() and storage.index.callbacks_due() == [],
            30,
            interval=0.1,
            what="no callback message left",
        )
    assert _Hook.hits == {"/slow": 1}


def test_a_callback_whose_worker_was_killed_mid_delivery_is_queued_again(recovery, tmp_path):
    """The worker, main process and pool, killed -9 while its callback's POST waits for the
    receiver: the message stays delivered and unacknowledged in Redis, which the sweep counted
    as held, so the callback read ``pending`` until the broker's visibility timeout gave it
    back (two hours; seen: still pending 38 s on, with a second worker up). A callback's
    message delivered longer ago than its countdown and one attempt is now a dead worker's."""
    settings, _, _, _, root = recovery
    quick = settings.model_copy(
        update={
            "data_dir": tmp_path / "data",
            "queue": "callback-killed",
            "callback_retries": 0,
            "callback_timeout": 1,
        }
    )
    storage, queue = LocalStorage(quick.data_dir), QueueClient(quick)
    with _receiver(delay=30) as hook:
        now = time.time()
        record = _stored(
            storage,
            state="succeeded",
            created_at=now - 5,
            finished_at=now,
            expires_at=now + 3600,
            callback_url=f"{hook}/killed",
            callback_state="pending",
        )
        with _worker(quick, root / "w-killed-mid-callback.log") as first:
            queue.submit_callback(record.id)  # as the worker that ended it did
            wait_until(lambda: _Hook.hits, 60, interval=0.005, what="the callback's POST")
            for pid in first._tree():
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)
        with _worker(quick, root / "w-after-callback-kill.log"):

            def delivered() -> bool:
                housekeeping.sweep(quick, storage, queue)
                return storage.read(record.id).callback_state == "delivered"

            wait_until(delivered, 60, interval=0.5, what="the callback to be delivered")
    assert _Hook.hits == {"/killed": 2}  # the first cut short by the kill: at least once


def _stored(storage: LocalStorage, **fields) -> JobRecord:
    """A job record with ``fields``, created in ``storage`` with a stub PLY as its input."""
    upload = storage.new_upload_path()
    upload.write_bytes(b"ply\n")
    record = JobRecord(id=new_job_id(), input_format="ply", input_filename="a.ply", **fields)
    storage.create(record, upload)
    return record


def test_the_sweep_queues_a_callback_again_only_when_the_broker_lost_it(recovery, tmp_path):
    settings, redis, _, _, _ = recovery
    quiet = settings.model_copy(update={"queue": "unconsumed-callbacks"})  # no worker takes it
    storage, queue = LocalStorage(tmp_path), QueueClient(quiet)
    broker = redis_client.Redis.from_url(redis.url)
    now = time.time()
    record = _stored(
        storage,
        state="succeeded",
        created_at=now - 30,
        finished_at=now - 10,
        expires_at=now + 3600,
        callback_url="http://127.0.0.1:9/hook",
        callback_state="pending",
    )
    assert storage.index.callbacks_due() == [record.id]
    queue.submit_callback(record.id)  # as the worker that ended it did
    assert f"callback:{record.id}" in queue.held_jobs()
    assert housekeeping.sweep(quiet, storage, queue, now=now)["callbacks"] == 0
    assert broker.llen(quiet.queue) == 1  # held: no duplicate
    broker.delete(quiet.queue)  # the broker lost it (a restart without persistence, a flush)
    young = record.finished_at + quiet.stale_after / 2  # its ender may still be queueing it
    assert housekeeping.sweep(quiet, storage, queue, now=young)["callbacks"] == 0
    assert housekeeping.sweep(quiet, storage, queue, now=now)["callbacks"] == 1
    assert housekeeping.sweep(quiet, storage, queue, now=now)["callbacks"] == 0
    assert broker.llen(quiet.queue) == 1
    storage.update(record.id, lambda r: r.model_copy(update={"callback_state": "delivered"}))
    assert storage.index.callbacks_due() == []
    broker.delete(quiet.queue)


def test_the_sweep_leaves_an_assembly_waiting_in_the_queue_and_queues_it_again_if_lost(
    recovery, tmp_path
):
    """A tiled job whose tiles are all done waits for a worker to take its assembly, as long as
    the jobs queued before it take: it was "recovered" as if a worker had gone silent (queued
    again, progress back to 0, an attempt spent: worker_lost on its last one)."""
    settings, redis, _, _, _ = recovery
    quiet = settings.model_copy(update={"queue": "unconsumed-assembly"})  # no worker takes it
    storage, queue = LocalStorage(tmp_path), QueueClient(quiet)
    broker = redis_client.Redis.from_url(redis.url)
    now = time.time()
    record = _stored(
        storage,
        state="running",
        stage="assembling",
        progress=0.95,
        attempts=quiet.max_attempts,  # its last one: its planner was killed before
        created_at=now - 60,
        started_at=now - 50,
        heartbeat_at=now - 10 * quiet.stale_after,  # its last tile was done long ago
        tiles=TileProgress(total=2, done=2, runs=[TileRun(state="done") for _ in range(2)]),
    )
    queue.submit_assembly(record.id)  # as the task that did its last tile did
    counts = housekeeping.sweep(quiet, storage, queue, now=now)
    assert counts == dict.fromkeys(counts, 0), counts
    assert storage.read(record.id) == record  # waiting: no worker of it is silent
    assert broker.llen(quiet.queue) == 1
    broker.delete(quiet.queue)  # the broker lost it (a restart without persistence, a flush)
    assert housekeeping.sweep(quiet, storage, queue, now=now)["requeued"] == 1
    assert housekeeping.sweep(quiet, storage, queue, now=now)["requeued"] == 0
    # queued again at the priority of what finishes a job (on Redis, the queue's own list)
    assert broker.llen(quiet.queue) == 1 and storage.read(record.id) == record
    broker.delete(quiet.queue)


def test_a_killed_assembler_runs_again_however_long_the_tiles_took(recovery, tmp_path):
    """The assembler of a tiled job killed with its worker (no redelivery: the sweep's case),
    its tiles having taken longer in all than the soft time limit (a large scan's, behind other
    jobs): the sweep measured the assembler's run from the planner's start, read it as stopped
    by the hard limit and failed the job ``timeout``, where each task was well within it. The
    record is made by the lifecycle's own transitions at the times a real run had them."""
    from worker import lifecycle
    from worker.processes import pid_alive

    settings, _, _, _, _ = recovery
    quiet = settings.model_copy(
        update={"queue": "unconsumed-assembler", "task_soft_time_limit": 60, "task_time_limit": 70}
    )
    storage, queue = LocalStorage(tmp_path), QueueClient(quiet)
    gone = subprocess.Popen([sys.executable, "-c", "pass"])  # the killed assembler's pid
    gone.wait()
    assert not pid_alive(gone.pid)
    now = time.time()
    record = _stored(storage, created_at=now - 400)
    planned = TileProgress(total=2, runs=[TileRun(), TileRun()])
    steps = [  # (seconds ago, transition): planned, two tiles 3 min each, then the assembly
        (
            390,
            lambda r, t: lifecycle.start(
                r, worker="h:1", now=t, settings=quiet, cancel_asked=False
            ),
        ),
        (
            385,
            lambda r, t: lifecycle.tiles_planned(
                r, planned, worker="h:1", now=t, progress=0.1, timings={}
            ),
        ),
        (200, lambda r, t: lifecycle.tile_done(r, 0, worker="a@h", pid=2, now=t, progress=0.5)),
        (20, lambda r, t: lifecycle.tile_done(r, 1, worker="a@h", pid=2, now=t, progress=0.95)),
        (
            19,
            lambda r, t: lifecycle.assemble(r, worker=f"{socket.gethostname()}:{gone.pid}", now=t),
        ),
        (10, lambda r, t: lifecycle.beat(r, worker=f"{socket.gethostname()}:{gone.pid}", now=t)),
    ]
    for ago, step in steps:
        storage.update(record.id, lambda r, ago=ago, step=step: step(r, now - ago))
    assert storage.read(record.id).stage == "assembling"
    counts = housekeeping.sweep(quiet, storage, queue, now=now)
    after = storage.read(record.id)
    assert (after.state, after.error, counts["requeued"]) == ("queued", None, 1), after.error
    assert record.id in queue.held_jobs()  # its assembly, queued again
    redis_client.Redis.from_url(settings.broker_url).delete(quiet.queue)


def test_slots_a_killed_api_held_go_at_the_next_reservation(tmp_path):
    """An API killed -9 between taking an upload's admission slot and creating its job (the
    body in, the record being written; or the check at the door, a slot taken and given back)
    held the slot for an hour (``RESERVATION_TTL``): with ``MSLNET_MAX_QUEUED=2``, two such
    slots and no job queued answered every upload 429 queue_full."""
    LocalStorage(tmp_path)  # the job index
    taker = (
        "import os, signal, sys; from worker.storage import LocalStorage; "
        "index = LocalStorage(sys.argv[1]).index; "
        "assert index.reserve(2) and index.reserve(2) and index.reserve(2) is None; "
        "os.kill(os.getpid(), signal.SIGKILL)"
    )
    killed = subprocess.run([sys.executable, "-c", taker, str(tmp_path)], cwd=REPO)
    assert killed.returncode == -signal.SIGKILL

    def reserved() -> int:
        with contextlib.closing(sqlite3.connect(tmp_path / "index.db")) as db:
            return db.execute("SELECT count(*) FROM reservations").fetchone()[0]

    assert reserved() == 2
    index = LocalStorage(tmp_path).index
    token = index.reserve(2)  # the killed process' two are dropped first
    assert token is not None and reserved() == 1
    assert index.reserve(2) is not None and index.reserve(2) is None  # live ones are kept


def test_the_hard_time_limit_reads_timeout(recovery):
    settings, _, _, client, root = recovery
    # no soft limit (0), as for a job stuck in compiled code that never sees the soft one
    slow = settings.model_copy(
        update={"queue": "hard-limit", "task_soft_time_limit": 0, "task_time_limit": 2}
    )
    storage = LocalStorage(settings.data_dir)
    upload = storage.new_upload_path()
    upload.write_bytes(ply_bytes(cube_points(400_000, seed=50)))
    record = JobRecord(
        id=new_job_id(),
        created_at=time.time(),
        input_format="ply",
        input_filename="big.ply",
        input_file="input.ply",
    )
    storage.create(record, upload)
    with _worker(slow, root / "w4.log"):
        QueueClient(slow).submit(record.id)
        job = wait_for_job(client, record.id, timeout=60)
    assert job["state"] == "failed" and job["error"]["code"] == "timeout", job
    assert "hard time limit of 2 s" in job["error"]["message"]


def test_the_queue_cap_holds_against_concurrent_uploads(recovery, tmp_path):
    settings, _, _, _, _ = recovery
    capped = settings.model_copy(
        update={"data_dir": tmp_path / "capped", "queue": "capped", "max_queued": 3}
    )
    api = ApiServer(capped)
    api.start()
    body = ply_bytes(cube_points(2_000, seed=60))
    barrier, statuses = threading.Barrier(20), []
    try:
        with httpx.Client(base_url=api.url, timeout=60) as client:

            def post():
                barrier.wait()
                response = client.post("/v1/jobs", files={"file": ("c.ply", body)})
                statuses.append(response.status_code)

            threads = [threading.Thread(target=post) for _ in range(20)]
            for thread in threads:
                thread.start()
            for thread in threads:
                thread.join()
            assert sorted(statuses) == [202] * 3 + [429] * 17, statuses
            assert client.get("/v1/jobs", params={"state": "queued"}).json()["total"] == 3
    finally:
        api.stop()


POSTER = """
import sys, threading, httpx
url, n, body = sys.argv[1], int(sys.argv[2]), open(sys.argv[3], "rb").read()
codes = []
def post():
    with httpx.Client(timeout=120) as c:
        codes.append(c.post(url + "/v1/jobs", files={"file": ("c.ply", body)}).status_code)
threads = [threading.Thread(target=post) for _ in range(n)]
[t.start() for t in threads]
[t.join() for t in threads]
print(" ".join(map(str, codes)))
"""


def test_healthz_stays_fast_while_20_uploads_run_against_20000_records(recovery, tmp_path):
    settings, _, _, _, _ = recovery
    busy = settings.model_copy(
        update={"data_dir": tmp_path / "busy", "queue": "busy", "housekeeping_interval": 3600}
    )
    storage, now = LocalStorage(busy.data_dir), time.time()
    stub = tmp_path / "stub"
    for i in range(20_000):
        stub.write_bytes(b"ply\n")
        state = ("succeeded", "failed", "cancelled")[i % 3]
        storage.create(
            JobRecord(
                id=new_job_id(),
                state=state,
                created_at=now - 86_000 + i,
                finished_at=now - 86_000 + i + 1,
                expires_at=now + 1000 + i,
                input_format="ply",
                input_filename=f"old-{i}.ply",
            ),
            stub,
        )
    port = free_port()
    log = open(tmp_path / "api.log", "wb")  # noqa: SIM115
    api = subprocess.Popen(
        [sys.executable, "-m", "uvicorn", "service.app:create_app", "--factory"]
        + ["--port", str(port), "--log-level", "warning"],
        env=settings_env(busy),
        cwd=REPO,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    url = f"http://127.0.0.1:{port}"
    body = tmp_path / "cloud.ply"
    body.write_bytes(ply_bytes(cube_points(20_000, seed=70)))
    try:
        with httpx.Client(base_url=url, timeout=10) as client:

            def started():
                assert api.poll() is None, (tmp_path / "api.log").read_text()
                return _answers(client)

            wait_until(started, 90, interval=0.2, what="the API to start")
            start = time.perf_counter()
            page = client.get("/v1/jobs", params={"limit": 50})
            list_seconds = time.perf_counter() - start
            assert page.json()["total"] == 20_000 and len(page.json()["jobs"]) == 50
            posters = subprocess.Popen(
                [sys.executable, "-c", POSTER, url, "20", str(body)],
                stdout=subprocess.PIPE,
                text=True,
                cwd=REPO,
            )
            latencies = []
            while posters.poll() is None:
                start = time.perf_counter()
                assert client.get("/healthz").status_code == 200
                latencies.append(time.perf_counter() - start)
                time.sleep(0.01)
            codes = posters.stdout.read().split()
    finally:
        api.terminate()
        api.wait(10)
        log.close()
    assert codes == ["202"] * 20, codes
    latencies.sort()
    assert len(latencies) >= 10, "the uploads finished before /healthz was measured"
    # on 2 shared cores, with the 20 uploads parsed beside it and other tenants' load, the
    # scheduler alone adds tens of ms now and then (p90 52-157 ms and a slowest 497 ms seen on
    # a healthy server at load 5; the suite's other test process runs beside it): the bound is
    # on the 90th percentile, well below the 0.5-1 s that a blocked event loop gave every
    # request, and the slowest under two seconds
    p90 = latencies[int(0.9 * len(latencies))]
    assert p90 < 0.2 and latencies[-1] < 2.0, (
        f"/healthz p90 {p90 * 1000:.0f} ms, max {latencies[-1] * 1000:.0f} ms"
    )
    assert list_seconds < 1.0, f"listing 50 of 20,000 jobs took {list_seconds:.2f} s"


def _answers(client) -> bool:
    with contextlib.suppress(httpx.HTTPError):
        return client.get("/healthz").status_code == 200
    return False


def test_an_api_killed_as_it_binds_an_idempotency_key_leaves_the_retry_one_job(tmp_path):
    """The API recorded the job, then bound its Idempotency-Key: killed in between, it left a
    queued job (which the sweep queues and runs) that the key did not name, so the client's
    retry with the same key made a second one. Here the API is stopped where it next touches
    the key's binding once the upload has begun (the binding's path made a FIFO: opening or
    reading it blocks), killed -9 there, and the key asked again of a new API process."""
    import hashlib

    redis, settings = redis_settings(tmp_path, queue="idempotency", housekeeping_interval=3600)
    storage = LocalStorage(settings.data_dir)
    key, body = "retry-after-a-kill", ply_bytes(cube_points(2_000, seed=71))
    binding = storage.idempotency_dir / hashlib.sha256(f"\n{key}".encode()).hexdigest()
    began = threading.Event()

    def slow_body():
        yield body[:1000]
        began.wait(30)
        yield body[1000:]

    def post(url, content):
        return httpx.post(
            f"{url}/v1/jobs",
            params={"filename": "scan.ply"},
            headers={"Idempotency-Key": key, "Content-Type": "application/x-ply"},
            content=content,
            timeout=60,
        )

    api, url = api_process(settings, tmp_path / "api.log")

    def first_post():  # its answer never comes: the API is killed under it
        with contextlib.suppress(httpx.HTTPError):
            post(url, slow_body())

    first = threading.Thread(target=first_post)
    writer = None
    try:
        first.start()
        wait_until(lambda: any(storage.uploads_dir.iterdir()), 30, what="the upload to begin")
        os.mkfifo(binding)
        began.set()

        def blocked():  # the API holds the FIFO open: a writer may open it without waiting
            try:
                return os.open(binding, os.O_WRONLY | os.O_NONBLOCK)
            except OSError:
                return None

        writer = wait_until(blocked, 30, what="the API to reach the key's binding")
        time.sleep(0.5)  # into the read that blocks
        api.kill()
        api.wait(10)
    finally:
        if api.poll() is None:
            api.kill()
            api.wait(10)
        if writer is not None:
            os.close(writer)
        binding.unlink(missing_ok=True)
        first.join(30)
    api, url = api_process(settings, tmp_path / "api.log")
    try:
        retry = post(url, body)
        assert retry.status_code == 202, retry.text
        listed = httpx.get(f"{url}/v1/jobs", timeout=10).json()
        again = post(url, body)
        other = post(url, body[:-12] + bytes(12))  # another upload under the same key
    finally:
        api.terminate()
        api.wait(10)
        redis.stop()
    assert [job["id"] for job in listed["jobs"]] == [retry.json()["id"]], listed
    assert again.status_code == 202 and again.json()["id"] == retry.json()["id"], again.text
    assert other.status_code == 422 and other.json()["code"] == "idempotency_key_reused"


def test_requests_with_one_idempotency_key_at_once_make_one_job(tmp_path):
    """Eight at once on a real API process: each answers 202 with the same job (the key is
    bound under its lock before the job is recorded, so none records a second one)."""
    redis, settings = redis_settings(tmp_path, queue="idempotency", housekeeping_interval=3600)
    api, url = api_process(settings, tmp_path / "api.log")
    body, answers = ply_bytes(cube_points(2_000, seed=72)), []

    def post():
        answers.append(
            httpx.post(
                f"{url}/v1/jobs",
                files={"file": ("scan.ply", body)},
                headers={"Idempotency-Key": "at-once"},
                timeout=60,
            )
        )

    try:
        posters = [threading.Thread(target=post) for _ in range(8)]
        for poster in posters:
            poster.start()
        for poster in posters:
            poster.join(60)
        listed = httpx.get(f"{url}/v1/jobs", timeout=10).json()
    finally:
        api.terminate()
        api.wait(10)
        redis.stop()
    assert [a.status_code for a in answers] == [202] * 8, [a.text for a in answers]
    assert len({a.json()["id"] for a in answers}) == 1
    assert [job["id"] for job in listed["jobs"]] == [answers[0].json()["id"]], listed
