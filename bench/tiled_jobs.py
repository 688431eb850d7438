"""One large job split into tile tasks, on N real workers sharing only Redis and a store.

    python bench/tiled_jobs.py --points 3000000 --workers 2 --store s3 --kill
    python bench/tiled_jobs.py --points 20000000 --workers 1 2 --store local

For each worker count it starts a redis-server, (``--store s3``) moto's S3 server on loopback
with a bucket, N ``mslnet worker`` processes each with its own data directory (``--store local``:
one shared directory), and the API; uploads one generated part of ``--points`` points, and
records the job's wall time from upload to finished, the time per stage, how the tiles spread
over the workers, and the per-tile cost. ``--kill`` SIGKILLs one worker's pool process in the
middle of a tile. ``--check`` compares the labels with ``mslnet detect`` in this process (same
tile size). Prints a Markdown table for BENCHMARKS.md. Needs the test extras (moto).
"""

from __future__ import annotations

import argparse
import io
import os
import signal
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tests.service_fixtures import (  # noqa: E402
    ApiServer,
    MotoServer,
    RedisServer,
    WorkerProcess,
    generated_part,
    ply_bytes,
    running,
    wait_for_job,
    wait_until,
)
from worker.settings import Settings  # noqa: E402
from worker.storage import open_storage  # noqa: E402

TILE_STAGES = ("graph", "neighbourhoods", "normals", "descriptors", "inference")


def run(points: np.ndarray, workers: int, store: str, kill: bool, tile: int, root: Path) -> dict:
    redis = RedisServer(root)
    redis.start()
    moto = None
    base = dict(
        broker_url=redis.url,
        queue="bench",
        tile_points=tile,
        heartbeat_interval=1.0,
        stale_after=30,
        housekeeping_interval=5,
        max_attempts=3,
        max_upload_bytes=2**34,
        max_points=10**9,
        task_soft_time_limit=3 * 3600,
        task_time_limit=3 * 3600 + 60,
        visibility_timeout=4 * 3600,
    )
    if store == "s3":
        moto = MotoServer(root / "moto.log")
        moto.start()
        os.environ.update(moto.create_bucket("bench"))
        base["storage_url"] = "s3://bench/mslnet"
    shared = root / "data"
    procs = [
        WorkerProcess(
            Settings(data_dir=shared if store == "local" else root / f"w{i}", **base),
            root / f"w{i}.log",
        )
        for i in range(workers)
    ]
    api_settings = Settings(data_dir=shared if store == "local" else root / "api", **base)
    api = ApiServer(api_settings)
    body = ply_bytes(points)
    servers = [redis] if moto is None else [redis, moto]
    with running(api, procs, servers, start_timeout=300, timeout=600) as client:
        start = time.perf_counter()
        answer = client.post("/v1/jobs", files={"file": ("part.ply", body)})
        answer.raise_for_status()
        job_id = answer.json()["id"]
        killed = None
        if kill:
            storage = open_storage(api_settings)

            def running_tile():
                record = storage.read(job_id)
                if record and record.tiles and record.tiles.done >= 1:
                    return next((r.pid for r in record.tiles.runs if r.state == "running"), None)
                return None

            killed = wait_until(running_tile, 3600, interval=0.2, what="a tile to run")
            os.kill(killed, signal.SIGKILL)
        job = wait_for_job(client, job_id, timeout=4 * 3600)
        wall = time.perf_counter() - start
        result = None
        if job["state"] == "succeeded":
            result = np.load(io.BytesIO(client.get(job["links"]["result_npz"]).content))
    return {"job": job, "wall": wall, "result": result, "killed": killed}


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--points", type=int, default=3_000_000)
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--store", choices=("local", "s3"), default="s3")
    parser.add_argument("--tile-points", type=int, default=Settings().tile_points)
    parser.add_argument("--kill", action="store_true", help="SIGKILL a worker mid-tile")
    parser.add_argument("--check", action="store_true", help="compare with mslnet detect")
    args = parser.parse_args()
    points = generated_part(args.points, seed=5)
    alone = None
    if args.check:
        from mslcore import DetectConfig, detect

        start = time.perf_counter()
        alone = detect(points.astype(np.float64), config=DetectConfig(tile_points=args.tile_points))
        print(f"mslnet detect in this process: {time.perf_counter() - start:.1f} s", flush=True)
    rows = []
    for workers in args.workers:
        with tempfile.TemporaryDirectory(prefix="mslnet-tiled-") as root:
            out = run(points, workers, args.store, args.kill, args.tile_points, Path(root))
        job = out["job"]
        tiles = job.get("tiles") or {}
        same = None
        if alone is not None and out["result"] is not None:
            same = bool(
                np.array_equal(out["result"]["sharp"].astype(bool), alone.labels)
                and np.array_equal(out["result"]["sharpness"], alone.sharpness.astype(np.float32))
            )
        per_tile = job["timings"]
        rows.append((workers, job, out["wall"], tiles, same, out["killed"], per_tile))
        print(
            f"workers={workers}: {job['state']} in {out['wall']:.1f} s, tiles {tiles.get('by_worker')}, "
            f"identical to detect: {same}, timings {per_tile}",
            flush=True,
        )
    print(
        f"\n{args.points} points, tiles of {args.tile_points}, store {args.store}, "
        f"{len(os.sched_getaffinity(0))} cores"
        + (", one worker process killed mid-tile" if args.kill else "")
        + "\n"
    )
    print(
        "| workers | state | wall s | tiles | tiles per worker | labels = detect | tile-seconds (describe+classify) |"
    )
    print("|---|---|---|---|---|---|---|")
    for workers, job, wall, tiles, same, _, timings in rows:
        spread = ", ".join(
            str(n) for n in sorted(tiles.get("by_worker", {}).values(), reverse=True)
        )
        tile_s = sum(timings.get(k, 0.0) for k in TILE_STAGES)
        print(
            f"| {workers} | {job['state']} | {wall:.1f} | {tiles.get('total')} | {spread} | {same} | "
            f"{tile_s:.1f} |"
        )
    return 0 if all(job["state"] == "succeeded" for _, job, *_ in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
