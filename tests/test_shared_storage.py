"""Machines that share nothing but Redis and an S3-compatible store (moto's server on loopback):
an API and two workers, each with its own data directory, which keeps no copy of a job that
has ended."""

from __future__ import annotations

import contextlib
import io
import os
import signal
import subprocess
import sys
import time

import httpx
import numpy as np
import pytest
from plyfile import PlyData
from redis.exceptions import RedisError

from tests.service_fixtures import (
    ApiServer,
    DroppingProxy,
    MotoServer,
    RedisServer,
    WorkerProcess,
    assert_problem,
    generated_part,
    ply_bytes,
    quick_recovery,
    redis_settings,
    running,
    submit,
    wait_for_job,
    wait_until,
)
from worker.storage import open_storage

TILE = 12_000
VIEW = 20_000


@pytest.fixture(scope="module")
def shared(tmp_path_factory, model_path):
    root = tmp_path_factory.mktemp("shared")
    moto = MotoServer(root / "moto.log")
    moto.start()
    env = moto.create_bucket("scans")
    with pytest.MonkeyPatch.context() as patch:
        for name, value in env.items():  # the API here, and the workers through their env
            patch.setenv(name, value)
        options = dict(
            storage_url="s3://scans/mslnet", queue="shared", tile_points=TILE, view_points=VIEW
        )
        redis, base = redis_settings(root, **quick_recovery(model_path, **options))
        api_settings = base.model_copy(update={"data_dir": root / "api"})
        workers = [
            WorkerProcess(
                base.model_copy(update={"data_dir": root / f"worker{i}"}), root / f"w{i}.log"
            )
            for i in range(2)
        ]
        with running(ApiServer(api_settings), workers, [redis, moto]) as client:
            yield api_settings, workers, client, root, redis


def test_a_tiled_job_runs_on_two_workers_sharing_only_redis_and_the_store(shared, model_path):
    from mslcore import DetectConfig, detect

    settings, workers, client, root, _ = shared
    points = generated_part(90_000, seed=7)
    job_id = submit(client, points)
    storage = open_storage(settings)

    def running_tile():
        """A running tile's pid, once each worker has finished a tile (so the kill below
        cannot leave one worker with none)."""
        record = storage.read(job_id)
        if record and record.tiles:
            done_by = {r.worker for r in record.tiles.runs if r.state == "done"}
            if len(done_by) == 2:
                return next((r.pid for r in record.tiles.runs if r.state == "running"), None)
        return None

    os.kill(wait_until(running_tile, 120, what="a tile to run"), signal.SIGKILL)
    job = wait_for_job(client, job_id, timeout=240)
    assert job["state"] == "succeeded", job
    assert job["tiles"]["total"] >= 8 and len(job["tiles"]["by_worker"]) == 2, job["tiles"]
    assert max(run.attempts for run in storage.read(job_id).tiles.runs) == 2
    # nothing but Redis and the store is shared: the workers' own folders hold no job record
    for i in range(2):
        assert not list((root / f"worker{i}").glob("jobs/*/job.json"))
    streamed = client.get(job["links"]["result_npz"])
    assert (
        streamed.status_code == 200 and "scan.sharp.npz" in streamed.headers["content-disposition"]
    )
    result = np.load(io.BytesIO(streamed.content))
    alone = detect(
        points.astype(np.float64), config=DetectConfig(tile_points=TILE, model_path=model_path)
    )
    assert np.array_equal(result["sharp"].astype(bool), alone.labels)
    assert np.array_equal(result["sharpness"], alone.sharpness.astype(np.float32))
    moved = client.get(job["links"]["result_ply"], params={"redirect": "true"})
    assert moved.status_code == 307
    assert (
        httpx.get(moved.headers["location"]).content
        == client.get(job["links"]["result_ply"]).content
    )
    assert not storage.blobs.size(f"jobs/{job_id}/work/plan.npz")  # work files dropped
    view = np.asarray(
        PlyData.read(io.BytesIO(client.get(job["links"]["view"]).content))["vertex"].data
    )
    assert len(view) == VIEW  # the dashboard's view, from the store
    assert np.array_equal(view["sharpness"], result["sharpness"][view["index"]])

    small = client.post(
        "/v1/jobs", files={"file": ("part.ply", ply_bytes(generated_part(3_000, 8)))}
    )
    listed = client.get("/v1/jobs").json()
    assert {job_id, small.json()["id"]} <= {j["id"] for j in listed["jobs"]}
    assert wait_for_job(client, small.json()["id"], timeout=120)["state"] == "succeeded"
    assert client.delete(f"/v1/jobs/{job_id}").status_code == 204
    assert client.get(f"/v1/jobs/{job_id}").status_code == 404
    assert storage.blobs.size(f"jobs/{job_id}/{job['input']['filename']}") is None
    assert storage.blobs.size(f"jobs/{job_id}/result.ply") is None
    assert storage.blobs.size(f"jobs/{job_id}/view.ply") is None


def test_a_tiled_job_that_ended_leaves_no_local_copy_on_either_worker(shared):
    """The worker that assembles a job drops its copies; the other one, which planned it or
    ran some of its tiles, drops its own (input, plan, tiles' answers) once it sees it ended."""
    settings, workers, client, root, _ = shared
    storage = open_storage(settings)
    job_id = submit(client, generated_part(60_000, seed=11))
    job = wait_for_job(client, job_id, timeout=240)
    assert job["state"] == "succeeded", job
    assert len(job["tiles"]["by_worker"]) == 2, job["tiles"]  # both held some of its files
    folders = [root / f"worker{i}" / storage.key(job_id, "") for i in range(2)]

    def copies_left():
        return [str(p) for f in folders if f.exists() for p in [f, *f.rglob("*")]]

    with contextlib.suppress(AssertionError):  # a few heartbeats
        wait_until(lambda: not any(f.exists() for f in folders), 15)
    assert copies_left() == []
    assert all(w.process.poll() is None for w in workers)


def test_a_result_streamed_from_the_store_says_its_length(shared):
    """A result streamed through the API from the store was sent chunked with no
    Content-Length, its HEAD too: a client could neither see its size nor tell a download the
    store cut short from a whole one. Now the store's size, on GET and HEAD alike."""
    _, _, client, _, _ = shared
    job = wait_for_job(client, submit(client, generated_part(3_000, seed=2)), timeout=120)
    assert job["state"] == "succeeded", job
    for fmt in ("ply", "json"):
        url = f"/v1/jobs/{job['id']}/result?format={fmt}"
        got, head = client.get(url), client.head(url)
        assert got.status_code == head.status_code == 200
        assert "chunked" not in got.headers.get("transfer-encoding", "")
        assert int(got.headers["content-length"]) == len(got.content) > 0, fmt
        assert head.headers["content-length"] == got.headers["content-length"] and not head.content


def test_a_download_from_the_store_takes_range_and_conditions_as_a_local_one(shared):
    """A result, view or curves file streamed from the store was sent whole whatever the
    request said (no 206, no 416, no If-Range), with no ETag or Last-Modified, never 304:
    ``mslnet submit`` resuming a cut download by Range started over. Now the local store's
    answers, the bytes of each range read from the store by a ranged GET."""
    _, _, client, _, _ = shared
    response = client.post(
        "/v1/jobs",
        files={"file": ("scan.ply", ply_bytes(generated_part(3_000, seed=4)))},
        data={"curves": "true"},
    )
    job = wait_for_job(client, response.json()["id"], timeout=120)
    assert job["state"] == "succeeded", job
    for url in (
        job["links"]["result_ply"],
        job["links"]["result_json"],
        job["links"]["view"],
        f"/v1/jobs/{job['id']}/curves?format=json",
    ):
        whole = client.get(url)
        size, body = len(whole.content), whole.content
        assert size > 30, url  # the curves of few sharp points are a short JSON
        assert whole.status_code == 200 and whole.headers["accept-ranges"] == "bytes", url
        etag, modified = whole.headers["etag"], whole.headers["last-modified"]
        part = client.get(url, headers={"Range": "bytes=3-12"})
        assert part.status_code == 206 and part.content == body[3:13], url
        assert part.headers["content-range"] == f"bytes 3-12/{size}"
        assert part.headers["content-length"] == "10" and part.headers["etag"] == etag
        assert client.get(url, headers={"Range": "bytes=-7"}).content == body[-7:]
        assert client.get(url, headers={"Range": f"bytes={size - 5}-"}).content == body[-5:]
        for current in (etag, modified):
            resumed = client.get(url, headers={"Range": "bytes=13-", "If-Range": current})
            assert resumed.status_code == 206 and resumed.content == body[13:], url
        other = client.get(url, headers={"Range": "bytes=13-", "If-Range": '"other"'})
        assert other.status_code == 200 and other.content == body  # another version: whole
        several = client.get(url, headers={"Range": "bytes=0-4,20-29"})
        assert several.status_code == 206
        assert several.headers["content-type"].startswith("multipart/byteranges; boundary=")
        assert int(several.headers["content-length"]) == len(several.content)
        assert body[:5] in several.content and body[20:30] in several.content
        assert f"bytes 20-29/{size}".encode() in several.content
        beyond = client.get(url, headers={"Range": f"bytes={size}-"})
        assert_problem(beyond, 416, "range_not_satisfiable")
        assert beyond.headers["content-range"] == f"bytes */{size}"
        assert_problem(client.get(url, headers={"Range": "bytes=abc"}), 400, "bad_request")
        assert client.get(url, headers={"Range": "items=0-5"}).content == body  # unit ignored
        for headers in ({"If-None-Match": etag}, {"If-Modified-Since": modified}):
            for method in ("GET", "HEAD"):
                unchanged = client.request(method, url, headers=headers)
                assert unchanged.status_code == 304 and unchanged.content == b"", (url, headers)
                assert unchanged.headers["etag"] == etag
        assert client.get(url, headers={"If-None-Match": '"other"'}).content == body
        head = client.head(url, headers={"Range": "bytes=0-9"})
        assert head.status_code == 206 and head.headers["content-length"] == "10"


def test_submit_resumes_a_cut_download_from_the_store(shared, tmp_path):
    """``mslnet submit`` goes on with a cut download by Range: from the store the server
    answered 200 and the whole file again, so it started over."""
    _, _, client, _, _ = shared
    api_port = int(str(client.base_url).rstrip("/").rsplit(":", 1)[1])
    proxy = DroppingProxy(api_port)
    source = tmp_path / "part.ply"
    source.write_bytes(ply_bytes(generated_part(3_000, seed=7)))
    out = tmp_path / "part.ply.npz"
    try:
        run = subprocess.run(
            [sys.executable, "-m", "mslcore.cli", "submit", source, "-o", out]
            + ["--server", f"http://127.0.0.1:{proxy.port}"],
            capture_output=True,
            text=True,
            timeout=180,
        )
        assert run.returncode == 0, run.stderr
        assert proxy.cut == 1
        job_id = run.stdout.split("(job ")[1].split(")")[0]
        whole = client.get(f"/v1/jobs/{job_id}/result", params={"format": "npz"})
        assert out.read_bytes() == whole.content
        results = [
            (head, answer)
            for head, answer in zip(proxy.heads, proxy.answers)
            if b"/result" in head.split(b"\r\n")[0]
        ]
        assert len(results) == 2 and b"\r\nrange: bytes=" in results[1][0]
        assert results[1][1].startswith(b"http/1.1 206"), results[1][1]  # not the whole again
        assert f"\r\nif-range: {whole.headers['etag']}".encode() in results[1][0]
    finally:
        proxy.close()


def test_a_worker_beats_again_once_redis_is_back(shared):
    """Redis holds the heartbeats here: an outage must not stop them for good (``/readyz``
    would then say no worker is ready, whatever the workers do). Last in the module: Redis
    comes back empty."""
    settings, workers, client, root, redis = shared
    storage = open_storage(settings)
    redis.stop()
    try:
        # not ready, and says why: it answered 500 internal (the heartbeats unreadable)
        problem = assert_problem(client.get("/readyz"), 503, "not_ready")
        assert problem["checks"]["storage"]["ok"] is False, problem
        assert problem["checks"]["workers"]["detail"].startswith("unknown"), problem
        # the records are in Redis: every route that reads them says so, 503 (was 500 internal)
        for answer in (client.get("/v1/jobs"), client.get(f"/v1/jobs/{'a' * 32}")):
            assert_problem(answer, 503, "store_unavailable")
            assert answer.headers["Retry-After"] == "5"
        time.sleep(3 * settings.heartbeat_interval + 1)  # a few beats fail
    finally:
        redis.start()

    def beating():
        try:
            pids = {w.get("pid") for w in storage.live_workers(2.0)}
        except RedisError:  # this process' connection, until it reconnects
            return False
        return {w.process.pid for w in workers} <= pids

    wait_until(beating, 30, interval=0.2, what="both workers' heartbeats")
    assert all(w.process.poll() is None for w in workers)


def test_the_redis_index_keeps_the_due_callbacks_and_reads_an_earlier_versions_rows(tmp_path):
    import redis as redis_client

    from worker.index import IndexRow
    from worker.shared_storage import RedisIndex

    server = RedisServer(tmp_path)
    server.start()
    try:
        client = redis_client.Redis.from_url(server.url)
        index = RedisIndex(client, "t:")
        due = IndexRow("a" * 32, None, "succeeded", 1.0, 2.0, 9.0, callback_due=True)
        index.put(due)
        index.put(IndexRow("b" * 32, None, "succeeded", 1.0, 2.0, 9.0))
        assert index.callbacks_due() == ["a" * 32]
        index.put(due._replace(callback_due=False))  # delivered
        assert index.callbacks_due() == []
        index.put(due)
        index.remove(due.id)
        assert index.callbacks_due() == []
        client.set(f"t:row:{'c' * 32}", '["' + "c" * 32 + '", null, "failed", 1.0, 2.0, 9.0]')
        assert index.row("c" * 32).callback_due is False  # a row an earlier version wrote
    finally:
        server.stop()


def test_an_idempotency_key_taken_from_a_slow_maker_names_one_job(tmp_path, monkeypatch):
    """Records in Redis have no lock that dies with its holder: a request finding the key
    bound to a job not recorded yet waits for it (``KEY_MAKER_WAIT``, 1 s here), then takes
    the key over. The maker, still storing its upload (the store frozen, SIGSTOP), then finds
    the key taken: it records nothing, drops its upload and answers the taker's job."""
    import threading

    from worker import shared_storage
    from worker.jobs import JobRecord, new_job_id
    from worker.settings import Settings

    moto = MotoServer(tmp_path / "moto.log")
    moto.start()
    for name, value in moto.create_bucket("keys").items():
        monkeypatch.setenv(name, value)
    redis = RedisServer(tmp_path)
    redis.start()
    monkeypatch.setattr(shared_storage, "KEY_MAKER_WAIT", 1.0)
    base = Settings(data_dir=tmp_path / "a", broker_url=redis.url, storage_url="s3://keys/m")
    slow, taker = open_storage(base), open_storage(base.model_copy(update={"data_dir": tmp_path}))
    key, answers, records = "\nslow-maker", {}, []
    for who in ("slow", "taker"):
        upload = tmp_path / f"{who}.ply"
        upload.write_bytes(ply_bytes(np.eye(3)))
        record = JobRecord(
            id=new_job_id(),
            created_at=time.time(),
            input_format="ply",
            input_filename="scan.ply",
            input_file="input.ply",
        )
        records.append((who, record, upload))

    def make(storage, who, record, upload):
        answers[who] = storage.create_for_key(key, record, upload, "same-request")

    def bound_to(record) -> bool:
        raw = redis_client_for(redis).get(slow._idempotency_key(key))
        return raw is not None and raw.decode().startswith(record.id)

    threads = [
        threading.Thread(target=make, args=(storage, *made))
        for storage, made in zip((slow, taker), records)
    ]
    os.kill(moto.process.pid, signal.SIGSTOP)
    try:
        threads[0].start()
        wait_until(lambda: bound_to(records[0][1]), 10, what="the key bound to the slow maker")
        threads[1].start()
        wait_until(lambda: bound_to(records[1][1]), 10, what="the key taken over")
    finally:
        os.kill(moto.process.pid, signal.SIGCONT)
    for thread in threads:
        thread.join(60)
    try:
        assert answers["taker"] is None  # it made its job
        assert answers["slow"][0].id == records[1][1].id  # the slow one answers that job
        assert slow.read(records[0][1].id) is None and taker.read(records[1][1].id) is not None
        assert not slow.has(slow.input_key(records[0][1]))  # its upload is dropped
        assert slow.has(slow.input_key(records[1][1]))
        assert slow.index.unfinished() and [r.id for r in slow.index.unfinished()] == [
            records[1][1].id
        ]
    finally:
        redis.stop()
        moto.stop()


def redis_client_for(server: RedisServer):
    import redis

    return redis.Redis(port=server.port)


def test_an_api_killed_after_binding_a_key_leaves_its_retry_one_job_at_once(tmp_path):
    """With records in Redis: the API binds the Idempotency-Key, then stores the upload (the
    store frozen here, SIGSTOP) and is killed -9 there. The retry, on a new API process of the
    same host, finds the key's maker gone and takes the key over at once, one job."""
    from tests.service_fixtures import api_process, cube_points

    moto, env, redis, settings = _s3_api_stack(tmp_path, "keys")
    body, key = ply_bytes(cube_points(2_000, seed=73)), "killed-while-storing"

    def post(url, timeout=60):
        return httpx.post(
            f"{url}/v1/jobs",
            files={"file": ("scan.ply", body)},
            headers={"Idempotency-Key": key},
            timeout=timeout,
        )

    client = redis_client_for(redis)
    try:
        api, url = api_process(settings, tmp_path / "api.log", env)
        os.kill(moto.process.pid, signal.SIGSTOP)
        try:
            with contextlib.suppress(httpx.HTTPError):
                post(url, timeout=2)  # bound, then stuck storing the upload: no answer
            assert any(client.scan_iter(match="mslnet:*:idem:*"))
            api.kill()
            api.wait(10)
        finally:
            os.kill(moto.process.pid, signal.SIGCONT)
        api, url = api_process(settings, tmp_path / "api.log", env)
        start = time.monotonic()
        retry = post(url)
        seconds = time.monotonic() - start
        listed = httpx.get(f"{url}/v1/jobs", timeout=10).json()
        api.terminate()
        api.wait(10)
    finally:
        redis.stop()
        moto.stop()
    assert retry.status_code == 202, retry.text
    assert [job["id"] for job in listed["jobs"]] == [retry.json()["id"]], listed
    assert seconds < 10, f"the retry waited {seconds:.1f} s for a maker that was gone"


def test_an_upload_an_api_was_killed_storing_leaves_nothing_once_the_sweep_has_run(tmp_path):
    """With an S3 store the API stores the upload, then records its job: killed -9 in between
    (here while it sends a 74 MB upload to the store, in parts), it left the parts in the
    store under a job that no record names, for good (and a whole input, killed between the
    two). The sweep now deletes the files of a job whose making began an hour ago and that was
    never recorded."""
    from service import housekeeping
    from tests.service_fixtures import api_process

    moto, env, redis, settings = _s3_api_stack(tmp_path, "orphans")
    points = np.random.default_rng(0).random((6_200_000, 3), dtype=np.float32)
    body = ply_bytes(points)  # above the store's multipart threshold (64 MiB)
    with contextlib.ExitStack() as aws:
        for name, value in env.items():
            aws.enter_context(_env(name, value))
        storage = open_storage(settings)
        client = storage.blobs.client

        def left() -> list[str]:
            objects = client.list_objects_v2(Bucket="orphans", Prefix="m/").get("Contents", [])
            parts = client.list_multipart_uploads(Bucket="orphans", Prefix="m/").get("Uploads", [])
            return [item["Key"] for item in objects + parts]

        try:
            api, url = api_process(settings, tmp_path / "api.log", env)
            poster = subprocess.Popen(  # the client: its answer never comes
                [sys.executable, "-c", _POST, f"{url}/v1/jobs"], stdin=subprocess.PIPE
            )
            poster.stdin.write(body)
            poster.stdin.close()
            try:
                wait_until(left, 60, interval=0.01, what="the API to store the upload")
            finally:
                api.kill()
                api.wait(10)
                poster.wait(30)
            assert left() and list(storage.scan()) == []  # no record names them
            housekeeping.sweep(settings, storage, None)
            assert left()  # being stored, for all the sweep knows
            housekeeping.sweep(settings, storage, None, now=time.time() + 3601)
            assert left() == []
        finally:
            redis.stop()
            moto.stop()


def _s3_api_stack(tmp_path, bucket: str):
    """A moto server holding ``bucket``, a Redis, and the settings of an API over both (its
    records in Redis, its files under ``s3://<bucket>/m``): (moto, its AWS environment, redis,
    settings), both servers started."""
    from worker.settings import Settings

    moto = MotoServer(tmp_path / "moto.log")
    moto.start()
    env = moto.create_bucket(bucket)
    redis = RedisServer(tmp_path)
    redis.start()
    settings = Settings(
        data_dir=tmp_path / "api",
        broker_url=redis.url,
        storage_url=f"s3://{bucket}/m",
        queue=bucket,
        housekeeping_interval=3600,
    )
    return moto, env, redis, settings


#: a client process that posts its stdin as ``scan.ply`` to the URL it is given
_POST = """
import sys, httpx
body = sys.stdin.buffer.read()
try:
    httpx.post(sys.argv[1], files={"file": ("scan.ply", body)}, timeout=60)
except httpx.HTTPError:
    pass
"""


@contextlib.contextmanager
def _env(name: str, value: str):
    """The environment variable ``name`` set to ``value`` for the block."""
    old = os.environ.get(name)
    os.environ[name] = value
    try:
        yield
    finally:
        if old is None:
            os.environ.pop(name, None)
        else:
            os.environ[name] = old
