"""A job split into tile tasks across two real worker processes: the tiles spread, the labels
equal ``mslnet detect`` with the same tiles, a worker killed mid-tile loses nothing, a cancel
stops the tiles, and an ended job's tiles read how they ended, whatever tile task comes later."""

from __future__ import annotations

import contextlib
import io
import os
import signal

import numpy as np
import pytest

from tests.service_fixtures import (
    ApiServer,
    WorkerProcess,
    generated_part,
    noisy_cube,
    ply_bytes,
    quick_recovery,
    redis_settings,
    running,
    submit,
    wait_for_job,
    wait_until,
    with_strays,
)
from worker.client import QueueClient
from worker.storage import LocalStorage

TILE = 12_000


@pytest.fixture(scope="module")
def tiled(tmp_path_factory, model_path):
    root = tmp_path_factory.mktemp("tiled")
    redis, settings = redis_settings(
        root, **quick_recovery(model_path, queue="tiled", tile_points=TILE)
    )
    workers = [WorkerProcess(settings, root / f"worker{i}.log") for i in range(2)]
    with running(ApiServer(settings), workers, [redis]) as client:
        yield settings, workers, client


def test_tiles_spread_over_two_workers_and_the_labels_equal_mslnet_detect(tiled, model_path):
    from mslcore import DetectConfig, detect

    _, _, client = tiled
    points, stray = with_strays(generated_part(90_000, seed=3), 200, seed=3)
    copied = np.random.default_rng(3).choice(len(points), 3_000, replace=False)
    points = np.concatenate([points, points[copied]])  # part of the scan merged in twice
    stray = np.concatenate([stray, stray[copied]])
    job_id, seen = submit(client, points), []

    def finished():  # every progress the job shows on its way, polled
        job = client.get(f"/v1/jobs/{job_id}").json()
        seen.append((job["progress"], job.get("stage")))
        return job if job["state"] in ("succeeded", "failed") else None

    job = wait_until(finished, 240, interval=0.05, what="the tiled job")
    assert job["state"] == "succeeded", job
    progress = [value for value, _ in seen]
    assert progress == sorted(progress), seen  # tiles, then assembly: it never goes back
    tiles = job["tiles"]
    assert tiles["total"] >= 8 and tiles["done"] == tiles["total"] and tiles["failed"] == 0
    assert len(tiles["by_worker"]) == 2, tiles["by_worker"]  # both workers ran some tiles
    assert all("@" in run["worker"] for run in tiles["runs"])
    result = np.load(io.BytesIO(client.get(job["links"]["result_npz"]).content))
    config = DetectConfig(tile_points=TILE, model_path=model_path)
    alone = detect(points.astype(np.float64), config=config)
    assert alone.tiles == tiles["total"]
    assert np.array_equal(result["sharp"].astype(bool), alone.labels)
    assert np.array_equal(result["sharpness"], alone.sharpness.astype(np.float32))
    # each tile flagged its own outliers, as ``detect`` does in the same tiles
    assert np.array_equal(result["outlier"].astype(bool), alone.outliers)
    assert job["n_outliers"] == alone.n_outliers and (alone.outliers & stray).sum() >= 150
    # each copy described once, in the tiles of its first, and answered alike
    assert np.array_equal(result["sharpness"][-3_000:], result["sharpness"][copied])
    assert job["n_copies"] == alone.n_copies == 3_000
    # described from the distinct points gathered in the cloud itself, then put back
    assert np.array_equal(result["points"], points.astype(np.float64))


def test_a_cloud_too_noisy_to_tile_as_it_lies_is_seen_coarser_as_mslnet_detect_sees_it(
    tiled, model_path
):
    from mslcore import DetectConfig, detect

    _, _, client = tiled
    points = noisy_cube(40_000, noise=1.5)[0].astype(np.float32)  # a dense scan's noise
    job = wait_for_job(client, submit(client, points), timeout=240)
    assert job["state"] == "succeeded", job
    assert job["tiles"] is None and job["noise_factor"] >= 2  # not tiled: seen coarser whole
    result = np.load(io.BytesIO(client.get(job["links"]["result_npz"]).content))
    alone = detect(
        points.astype(np.float64), config=DetectConfig(tile_points=TILE, model_path=model_path)
    )
    assert alone.noise.factor == job["noise_factor"]
    assert np.array_equal(result["sharp"].astype(bool), alone.labels)
    summary = client.get(job["links"]["result_json"]).json()
    assert summary["noise_factor"] == job["noise_factor"]


@pytest.mark.parametrize("target", [5_000, 600])  # the cloud simplified, a copy of it by cubes
def test_a_preview_of_a_cloud_above_the_tile_size_is_a_preview_as_mslnet_detect_gives(
    tiled, model_path, target
):
    from mslcore import DetectConfig, detect

    _, _, client = tiled
    points = with_strays(generated_part(30_000, seed=4), 60, seed=3)[0]
    response = client.post(
        "/v1/jobs",
        files={"file": ("part.ply", ply_bytes(points))},
        data={"target_points": str(target)},
    )
    assert response.status_code == 202, response.text
    job = wait_for_job(client, response.json()["id"], timeout=240)
    assert job["state"] == "succeeded", job
    assert job["tiles"] is None  # was tiled at full resolution, the preview ignored
    summary = client.get(job["links"]["result_json"]).json()
    config = DetectConfig(tile_points=TILE, target_points=target, model_path=model_path)
    alone = detect(points.astype(np.float64), config=config)
    assert summary["network_points"] == alone.network_points < 1.2 * target
    assert summary["sharp_indices"] == np.flatnonzero(alone.labels).tolist()
    assert summary["n_outliers"] == int(alone.outliers.sum()) >= 50


def test_a_worker_killed_mid_tile_loses_nothing_and_a_cancel_stops_the_tiles(tiled):
    settings, workers, client = tiled
    storage = LocalStorage(settings.data_dir)
    job_id = submit(client, generated_part(90_000, seed=4))

    def running_tile(on_planner: bool = False):
        record = storage.read(job_id)
        if record and record.tiles and record.stage == "tiles":
            planner = record.worker.rpartition(":")[2]  # the pool process that planned it
            for run in record.tiles.runs:
                if run.state == "running" and (not on_planner or str(run.pid) == planner):
                    return run.pid
        return None

    # the planner's pool process mid-tile: its tile is delivered again; and so is the job's own
    # task (as the sweep or the broker's visibility timeout does), which finds its planner gone
    pid = wait_until(lambda: running_tile(on_planner=True), 120, what="a tile on its planner")
    os.kill(pid, signal.SIGKILL)
    QueueClient(settings).submit(job_id)
    job = wait_for_job(client, job_id, timeout=240)
    assert job["state"] == "succeeded", job
    assert job["attempts"] == 1, job  # planned once: the second delivery left its tiles alone
    assert max(run.attempts for run in storage.read(job_id).tiles.runs) == 2  # one rerun
    assert all(w.process.poll() is None for w in workers)

    job_id = submit(client, generated_part(90_000, seed=5))
    wait_until(running_tile, 120, what="a tile to run")
    cancelled = client.post(f"/v1/jobs/{job_id}/cancel").json()
    assert cancelled["state"] == "cancelled" and cancelled["stage"] is None, cancelled
    wait_until(
        lambda: not storage.work_dir(job_id).exists(), 60, what="the tiles' work to be dropped"
    )
    record = storage.read(job_id)
    assert record.state == "cancelled" and record.tiles.done < record.tiles.total
    # no tile of an ended job reads running or queued: those not done were cancelled with it
    states = {run["state"] for run in client.get(f"/v1/jobs/{job_id}").json()["tiles"]["runs"]}
    assert states <= {"done", "cancelled"} and "cancelled" in states, states
    with contextlib.suppress(FileNotFoundError):
        assert not list(storage.work_dir(job_id).iterdir())


def test_a_planner_frozen_past_the_stale_time_leaves_the_plan_of_the_one_that_took_over(tiled):
    """The planner frozen (SIGSTOP) mid-plan past ``MSLNET_STALE_AFTER``: the sweep queued the
    job again and the other worker planned it and queued its tiles. Thawed, the first planner
    went on, deleted the work folder and wrote the cloud and plan again under the tiles
    reading them (in blocks, not whole at once: a tile opening it meanwhile read a short
    file). It now stops before it writes, the job taken over."""
    settings, workers, client = tiled
    storage = LocalStorage(settings.data_dir)
    job_id = submit(client, generated_part(90_000, seed=10))
    record = wait_until(
        lambda: (r := storage.read(job_id)) and r.stage == "planning" and r,
        120,
        interval=0.01,
        what="the job to be planned",
    )
    planner_pid = int(record.worker.rpartition(":")[2])
    first, other = sorted(workers, key=lambda w: planner_pid not in w._tree())
    ended = first.log_tail(1_000_000).count(" succeeded in ")
    plan = storage.work_dir(job_id) / "plan.npz"
    lock = storage.job_dir(job_id) / "job.lock"
    with first.frozen(lock):
        wait_until(
            lambda: (r := storage.read(job_id)).stage == "tiles" and r.worker != record.worker,
            60,
            interval=0.02,
            what="the other worker to plan it",
        )
        other_frozen = other.frozen(lock)
        other_frozen.__enter__()  # its tiles wait, so the job cannot end meanwhile
    try:
        inode = plan.stat().st_ino
        wait_until(  # thawed, the first planner's task runs on to its end
            lambda: first.log_tail(1_000_000).count(" succeeded in ") > ended,
            60,
            interval=0.2,
            what="the first planner's task to end",
        )
        assert plan.stat().st_ino == inode
    finally:
        other_frozen.__exit__(None, None, None)
    job = wait_for_job(client, job_id, timeout=240)
    assert job["state"] == "succeeded" and job["attempts"] == 2, job


def test_a_tile_that_fails_on_its_data_fails_the_job_once_with_the_reason(tiled):
    settings, workers, client = tiled
    storage = LocalStorage(settings.data_dir)
    job_id = submit(client, generated_part(90_000, seed=6))
    plan = storage.work_dir(job_id) / "plan.npz"
    wait_until(lambda: storage.read(job_id).stage == "tiles", 120, what="the job to be planned")
    with contextlib.ExitStack() as frozen:
        for worker in workers:
            frozen.enter_context(worker.frozen())
        plan.write_bytes(b"not a plan")  # what every tile starts by reading
    job = wait_for_job(client, job_id, timeout=120)
    assert job["state"] == "failed" and job["error"]["message"].startswith("tile "), job
    assert job["tiles"]["failed"] == 1 and job["tiles"]["done"] < job["tiles"]["total"]
    assert str(settings.data_dir) not in job["error"]["message"]
    # the tile that failed reads failed, those not done abandoned: none queued or running
    failed = int(job["error"]["message"].partition(":")[0].split()[1])
    states = [run["state"] for run in job["tiles"]["runs"]]
    assert states[failed] == "failed" and states.count("failed") == 1, states
    assert set(states) <= {"done", "failed", "abandoned"} and "abandoned" in states, states
    # every tile's task delivered again after the end (a redelivery, a sweep's late requeue)
    # leaves them as they ended
    queue = QueueClient(settings)
    for t in range(len(states)):
        queue.submit_tile(job_id, t)
    after = submit(client, generated_part(2_000, seed=6))  # queued behind those tile tasks
    assert wait_for_job(client, after, timeout=120)["state"] == "succeeded"
    wait_until(lambda: queue.held_jobs() == set(), 30, what="the tile tasks to be taken")
    again = client.get(f"/v1/jobs/{job_id}").json()
    assert [run["state"] for run in again["tiles"]["runs"]] == states, again["tiles"]
    assert again["state"] == "failed" and again["error"] == job["error"]


def test_a_worker_gone_with_its_pool_mid_tile_has_its_tile_requeued_by_the_sweep(tiled):
    """No redelivery here (the main process died with the message unacked): the tile's silence
    makes the API's sweep queue it again, and the other worker runs it."""
    settings, workers, client = tiled
    storage = LocalStorage(settings.data_dir)
    job_id = submit(client, generated_part(90_000, seed=9))
    doomed = workers[0]
    pool = set(doomed._tree()[1:])

    def its_tile():
        record = storage.read(job_id)
        if record and record.tiles:
            return any(r.state == "running" and r.pid in pool for r in record.tiles.runs)
        return False

    wait_until(its_tile, 120, interval=0.02, what="a tile on the first worker")
    for pid in [doomed.process.pid, *pool]:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
    doomed.process.wait(10)
    try:
        job = wait_for_job(client, job_id, timeout=240)
        assert job["state"] == "succeeded", job
        assert max(run.attempts for run in storage.read(job_id).tiles.runs) == 2
    finally:
        doomed.process = None
        doomed.start()  # the module's other tests want two workers


def test_a_jobs_assembly_goes_ahead_of_the_work_queued_before_it(tmp_path, model_path):
    """Two tiled jobs on one worker process: the first one's assembly, queued by its last tile,
    waited behind every tile of the second (its results with it). On Redis it is sent at a
    higher priority than tiles and new jobs, so it runs next; and the sweep's view of the
    queue (``held_jobs``) sees the messages of every priority."""
    tile = 20_000
    redis, settings = redis_settings(
        tmp_path, model_path=model_path, queue="ahead", tile_points=tile, heartbeat_interval=0.5
    )
    idle = QueueClient(settings.model_copy(update={"queue": "nobody-takes"}))
    idle.submit_assembly("a" * 32)
    idle.submit_tile("b" * 32, 0)
    idle.submit("c" * 32)
    idle.submit_callback("d" * 32)
    assert idle.held_jobs() == {"a" * 32, f"{'b' * 32}:0", "c" * 32, f"callback:{'d' * 32}"}
    storage = LocalStorage(settings.data_dir)
    with running(
        ApiServer(settings), [WorkerProcess(settings, tmp_path / "worker.log")], [redis]
    ) as client:
        first = submit(client, generated_part(2 * tile + 5_000, seed=6))
        second = submit(client, generated_part(2 * tile + 5_000, seed=7))
        assert wait_for_job(client, first, timeout=240)["state"] == "succeeded"
        assert wait_for_job(client, second, timeout=240)["state"] == "succeeded"
        ended = storage.read(first).finished_at
        runs = storage.read(second).tiles.runs
        before = [run.heartbeat_at <= ended for run in runs]  # the time each was done
        assert not all(before), (ended, [run.heartbeat_at for run in runs])


def test_a_job_waiting_for_its_assembly_is_cancelled_at_once(tmp_path, model_path):
    """All its tiles done and its assembly's task queued behind another job's (one worker, on
    the filesystem broker, which has no priorities): the cancel only flagged it (202, state
    running) and the job stayed running, its work files kept, until the worker came to its
    assembly. Now it ends at once, as a queued job does, and the assembly and tile tasks that
    arrive afterwards change nothing."""
    from worker.lifecycle import awaits_assembly
    from worker.settings import Settings

    tile = 20_000
    settings = Settings(
        broker_url="filesystem://",
        data_dir=tmp_path / "data",
        torch_threads=1,
        model_path=model_path,
        queue="assembly",
        tile_points=tile,
        heartbeat_interval=0.5,
    )
    worker = WorkerProcess(settings, tmp_path / "worker.log")
    with running(ApiServer(settings), [worker]) as client:
        storage, queue = LocalStorage(settings.data_dir), QueueClient(settings)
        job_id = submit(client, generated_part(2 * tile + 5_000, seed=6))
        wait_until(
            lambda: (r := storage.read(job_id)) is not None and r.stage == "tiles",
            120,
            what="the job's tiles to be queued",
        )
        # queued behind the tiles, ahead of the assembly the last of them queues
        other = submit(client, generated_part(tile - 1_000, seed=7))
        record = wait_until(
            lambda: (r := storage.read(job_id)) is not None and awaits_assembly(r) and r,
            120,
            interval=0.01,
            what="the job to await its assembly",
        )
        with worker.frozen(storage.job_dir(job_id) / "job.lock"):
            assert awaits_assembly(storage.read(job_id))  # still: the worker runs the other job
            assert storage.work_dir(job_id).is_dir()
            answer = client.post(f"/v1/jobs/{job_id}/cancel")
            assert answer.status_code == 202, answer.text
            assert answer.json()["state"] == "cancelled", answer.json()
            assert not storage.work_dir(job_id).exists()
        ended = storage.read(job_id)
        assert ended.state == "cancelled" and ended.tiles.done == ended.tiles.total
        assert wait_for_job(client, other)["state"] == "succeeded"

        # the queued assembly, then a tile and an assembly delivered again, change nothing
        def taken(*tasks: str) -> bool:
            held = queue.held_jobs()
            return held is not None and not held & set(tasks)

        wait_until(lambda: taken(job_id), 60, what="the assembly task to be taken")
        queue.submit_tile(job_id, 0)
        queue.submit(job_id)
        wait_until(lambda: taken(job_id, f"{job_id}:0"), 60, what="the tasks sent again")
        assert storage.read(job_id) == ended
        assert not storage.work_dir(job_id).exists()
        assert record.tiles.done == record.tiles.total
