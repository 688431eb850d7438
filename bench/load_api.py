"""Load benchmark of the job API: N concurrent clients upload clouds, poll, download the result.

    python bench/load_api.py --workers 1 2 --clients 4 --jobs 16 --points 100000
    python bench/load_api.py --workers 1 --clients 20 --jobs 40 --points 20000 --history 20000

For each worker count it starts ``mslnet serve`` (``python -m service``, the embedded default) on a
fresh data directory, or uses ``--url`` of a running server. It records throughput (jobs/min),
latency per job from upload to downloaded result (p50/p95), and that no job is lost (every
submitted job ends ``succeeded`` and its PLY has one row per input point), and how fast
``/healthz`` answers meanwhile. ``--history N`` first fills the data directory with N finished
jobs (a day of records), so listing, admission and sweeps run against a long history. Prints a
Markdown table for BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np

REPO = Path(__file__).resolve().parents[1]


def cube_ply(n: int, seed: int) -> bytes:
    rng = np.random.default_rng(seed)
    points = rng.uniform(-0.5, 0.5, size=(n, 3))
    axis = rng.integers(0, 3, size=n)
    points[np.arange(n), axis] = rng.choice([-0.5, 0.5], size=n)
    header = f"ply\nformat binary_little_endian 1.0\nelement vertex {n}\n"
    header += "property float x\nproperty float y\nproperty float z\nend_header\n"
    return header.encode() + points.astype("<f4").tobytes()


def vertex_count(ply: bytes) -> int:
    head = ply[: ply.index(b"end_header")].decode()
    return next(
        int(line.split()[2]) for line in head.splitlines() if line.startswith("element vertex")
    )


def start_server(workers: int, data_dir: Path) -> tuple[subprocess.Popen, str]:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    env = {k: v for k, v in os.environ.items() if k != "MSLNET_BROKER_URL"}
    env["MSLNET_DATA_DIR"] = str(data_dir)
    process = subprocess.Popen(
        [sys.executable, "-m", "service", "--port", str(port), "--workers", str(workers)],
        env=env,
        cwd=REPO,
    )
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        try:
            if httpx.get(f"{url}/readyz", timeout=2).status_code == 200:
                return process, url
        except httpx.HTTPError:
            pass
        if process.poll() is not None:
            raise RuntimeError("mslnet serve exited")
        time.sleep(0.5)
    process.terminate()
    raise RuntimeError("mslnet serve did not become ready in 120 s")


def fill_history(data_dir: Path, n: int) -> None:
    """``n`` finished jobs of the last day in ``data_dir``, as the service would have left them."""
    sys.path.insert(0, str(REPO))
    from worker.jobs import JobRecord, new_job_id
    from worker.storage import LocalStorage

    storage, now, stub = LocalStorage(data_dir), time.time(), data_dir / "stub"
    for i in range(n):
        stub.write_bytes(b"ply\n")
        at = now - 86_000 + i * 86_000 / max(n, 1)
        record = JobRecord(
            id=new_job_id(),
            state=("succeeded", "failed", "cancelled")[i % 3],
            created_at=at,
            finished_at=at + 1,
            expires_at=at + 86_400,
            input_format="ply",
            input_filename=f"old-{i}.ply",
        )
        storage.create(record, stub)


def health_latencies(url: str, stop: threading.Event, out: list[float]) -> None:
    with httpx.Client(base_url=url, timeout=10) as client:
        while not stop.wait(0.05):
            start = time.perf_counter()
            client.get("/healthz")
            out.append(time.perf_counter() - start)


def one_job(url: str, body: bytes, n: int, headers: dict, timeout: float) -> dict:
    start = time.perf_counter()
    with httpx.Client(base_url=url, timeout=60, headers=headers) as client:
        for _ in range(50):  # 429/503 are back-pressure: honour Retry-After
            answer = client.post("/v1/jobs", files={"file": ("cube.ply", body)})
            if answer.status_code not in (429, 503):
                break
            time.sleep(float(answer.headers.get("retry-after", "1")))
        if answer.status_code != 202:
            return {"ok": False, "why": f"submit {answer.status_code}: {answer.text[:200]}"}
        job_id = answer.json()["id"]
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            job = client.get(f"/v1/jobs/{job_id}").json()
            if job["state"] in ("succeeded", "failed", "cancelled", "expired"):
                break
            time.sleep(0.25)
        else:
            return {
                "ok": False,
                "why": f"job {job_id} not finished after {timeout} s",
                "id": job_id,
            }
        if job["state"] != "succeeded":
            return {
                "ok": False,
                "why": f"job {job_id} {job['state']}: {job.get('error')}",
                "id": job_id,
            }
        ply = client.get(f"/v1/jobs/{job_id}/result", params={"format": "ply"}).content
        rows = vertex_count(ply)
        return {
            "ok": rows == n,
            "why": f"{rows} rows for {n} points",
            "id": job_id,
            "latency": time.perf_counter() - start,
            "timings": job["timings"],
        }


def run(url: str, clients: int, jobs: int, points: int, headers: dict, timeout: float) -> dict:
    bodies = [cube_ply(points, seed) for seed in range(min(jobs, 4))]
    start = time.perf_counter()
    with httpx.Client(base_url=url, timeout=60, headers=headers) as client:
        client.get("/v1/jobs", params={"limit": 50}).raise_for_status()
    list_seconds = time.perf_counter() - start
    health, stop = [], threading.Event()
    poller = threading.Thread(target=health_latencies, args=(url, stop, health), daemon=True)
    poller.start()
    start = time.perf_counter()
    with ThreadPoolExecutor(clients) as pool:
        results = list(
            pool.map(
                lambda i: one_job(url, bodies[i % len(bodies)], points, headers, timeout),
                range(jobs),
            )
        )
    elapsed = time.perf_counter() - start
    stop.set()
    poller.join()
    health.sort()
    latencies = sorted(r["latency"] for r in results if r["ok"])
    failures = [r["why"] for r in results if not r["ok"]]

    def pct(q: float) -> float:
        return (
            latencies[min(len(latencies) - 1, int(q * len(latencies)))]
            if latencies
            else float("nan")
        )

    return {
        "jobs": jobs,
        "ok": len(latencies),
        "lost": len(failures),
        "failures": failures[:5],
        "seconds": elapsed,
        "per_minute": 60 * len(latencies) / elapsed,
        "p50": statistics.median(latencies) if latencies else float("nan"),
        "p95": pct(0.95),
        "list_ms": 1000 * list_seconds,
        "healthz_p50_ms": 1000 * statistics.median(health) if health else float("nan"),
        "healthz_p95_ms": 1000 * health[int(0.95 * len(health))] if health else float("nan"),
        "healthz_max_ms": 1000 * health[-1] if health else float("nan"),
    }


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--url", help="a running server (default: start mslnet serve per worker count)"
    )
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--clients", type=int, default=4)
    parser.add_argument("--jobs", type=int, default=16)
    parser.add_argument("--points", type=int, default=100_000)
    parser.add_argument("--api-key", default=os.environ.get("MSLNET_BENCH_API_KEY"))
    parser.add_argument("--timeout", type=float, default=1800)
    parser.add_argument(
        "--history", type=int, default=0, help="finished jobs to put in storage first"
    )
    args = parser.parse_args()
    headers = {"Authorization": f"Bearer {args.api_key}"} if args.api_key else {}
    rows = []
    for workers in [None] if args.url else args.workers:
        process = None
        with tempfile.TemporaryDirectory(prefix="mslnet-load-") as data_dir:
            url = args.url
            if url is None:
                fill_history(Path(data_dir), args.history)
                process, url = start_server(workers, Path(data_dir))
            try:
                result = run(url, args.clients, args.jobs, args.points, headers, args.timeout)
            finally:
                if process is not None:
                    process.send_signal(signal.SIGTERM)
                    process.wait(60)
        rows.append((workers, result))
        print(f"workers={workers}: {result}", file=sys.stderr, flush=True)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    print(
        f"\n{args.clients} clients, {args.jobs} jobs of {args.points} points, {cores} cores, "
        f"{args.history} finished jobs in storage first\n"
    )
    print(
        "| workers | jobs ok / submitted | lost | wall s | jobs/min | p50 s | p95 s "
        "| list 50 ms | /healthz p50 / p95 / max ms |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for workers, r in rows:
        print(
            f"| {workers or 'server'} | {r['ok']} / {r['jobs']} | {r['lost']} | {r['seconds']:.1f} | "
            f"{r['per_minute']:.2f} | {r['p50']:.1f} | {r['p95']:.1f} | {r['list_ms']:.0f} | "
            f"{r['healthz_p50_ms']:.0f} / {r['healthz_p95_ms']:.0f} / {r['healthz_max_ms']:.0f} |"
        )
    return 0 if all(r["lost"] == 0 for _, r in rows) else 1


if __name__ == "__main__":
    threading.current_thread().name = "load"
    sys.exit(main())
