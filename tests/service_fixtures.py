"""Helpers of the service and worker tests: real processes on loopback, small generated clouds."""

from __future__ import annotations

import contextlib
import fcntl
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np

from worker.settings import Settings

REPO = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def wait_until(predicate, timeout: float, interval: float = 0.05, what: str = "condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def stop_process(process: subprocess.Popen, timeout: float) -> None:
    """SIGTERM, then SIGKILL after ``timeout`` seconds."""
    process.terminate()
    try:
        process.wait(timeout)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait(5)


class _LoopbackServer:
    """A server subprocess on a free loopback port, stopped by SIGTERM (SIGKILL after 10 s)."""

    def __init__(self) -> None:
        self.port = free_port()
        self.process: subprocess.Popen | None = None

    def stop(self) -> None:
        if self.process is not None:
            stop_process(self.process, timeout=10)
            self.process = None


class RedisServer(_LoopbackServer):
    """A real ``redis-server`` on a free loopback port, no persistence."""

    def __init__(self, workdir: Path) -> None:
        super().__init__()
        self.workdir = workdir

    @property
    def url(self) -> str:
        return f"redis://127.0.0.1:{self.port}/0"

    def start(self) -> None:
        self.process = subprocess.Popen(
            [
                "redis-server",
                "--port",
                str(self.port),
                "--bind",
                "127.0.0.1",
                "--save",
                "",
                "--appendonly",
                "no",
                "--dir",
                str(self.workdir),
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        wait_until(self.ping, 10, what="redis-server to answer")

    def ping(self) -> bool:
        import redis

        try:
            return bool(redis.Redis(port=self.port, socket_connect_timeout=0.2).ping())
        except redis.RedisError:
            return False


def settings_env(settings: Settings) -> dict[str, str]:
    env = dict(os.environ)
    for name, value in settings.model_dump().items():
        key = f"MSLNET_{name.upper()}"
        if value is None:
            env.pop(key, None)
        elif isinstance(value, list):
            env[key] = ",".join(value)
        else:
            env[key] = str(value)
    env["PYTHONUNBUFFERED"] = "1"
    return env


def _lock_is_free(path: Path) -> bool:
    with open(path, "a+") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return False
        fcntl.flock(handle, fcntl.LOCK_UN)
        return True


class WorkerProcess:
    """``python -m worker`` (the same code as ``mslnet worker``) as a real subprocess."""

    def __init__(self, settings: Settings, log_path: Path, concurrency: int = 1) -> None:
        self.settings, self.log_path, self.concurrency = settings, log_path, concurrency
        self.process: subprocess.Popen | None = None

    def start(self, timeout: float = 90, wait: bool = True) -> None:
        """Start the worker; with ``wait``, return once it says it has warmed up."""
        self._terminated = False
        self._log = open(self.log_path, "ab")  # noqa: SIM115
        self.process = subprocess.Popen(
            [
                "nice",
                "-n",
                "10",
                sys.executable,
                "-m",
                "worker",
                "--concurrency",
                str(self.concurrency),
            ],
            env=settings_env(self.settings),
            cwd=REPO,
            stdout=self._log,
            stderr=subprocess.STDOUT,
        )
        if wait:
            self.wait_ready(timeout)

    def wait_ready(self, timeout: float = 90) -> None:
        """Return once the started worker says it has warmed up."""
        from worker.storage import open_storage

        storage = open_storage(self.settings)

        def ready():
            if self.process.poll() is not None:
                raise AssertionError(
                    f"worker exited ({self.process.returncode}):\n{self.log_tail()}"
                )
            return any(
                w.get("ready") is True and w.get("pid") == self.process.pid
                for w in storage.live_workers(5.0)
            )

        wait_until(ready, timeout, interval=0.2, what="the worker's warmed-up heartbeat")

    def _tree(self) -> list[int]:
        """The worker's pid and its pool processes' pids (from /proc), parents first."""
        pids, i = [self.process.pid], 0
        while i < len(pids):
            for children in Path(f"/proc/{pids[i]}/task").glob("*/children"):
                with contextlib.suppress(OSError):
                    pids += [int(c) for c in children.read_text().split()]
            i += 1
        return pids

    @contextlib.contextmanager
    def frozen(self, job_lock: Path | None = None) -> Iterator[None]:
        """SIGSTOP the worker and its pool for the block, so a test sees a job hold still.

        A job-timing test races the worker otherwise (a fast machine finishes the job first).
        With ``job_lock`` the freeze never lands while the worker holds that job's lock, which
        would block the API.
        """
        while True:
            pids = self._tree()
            for pid in pids:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGSTOP)
            if job_lock is None or _lock_is_free(job_lock):
                break
            for pid in reversed(pids):
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGCONT)
            time.sleep(0.01)
        try:
            yield
        finally:
            for pid in reversed(pids):
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGCONT)

    def log_tail(self, n: int = 4000) -> str:
        with contextlib.suppress(OSError):
            return self.log_path.read_text(errors="replace")[-n:]
        return ""

    def terminate(self) -> None:
        """SIGTERM (Celery's warm shutdown), once; ``stop`` then waits for it."""
        if self.process is not None and not self._terminated:
            self.process.terminate()
            self._terminated = True

    def stop(self) -> None:
        if self.process is None:
            return
        self.terminate()
        try:
            self.process.wait(20)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait(5)
        self._log.close()
        self.process = None


class ApiServer:
    """The real FastAPI app under uvicorn on a loopback port, in a thread of the test process."""

    def __init__(self, settings: Settings) -> None:
        import uvicorn

        from service.app import create_app
        from service.framing import HTTP_PROTOCOL

        self.port = free_port()
        self.app = create_app(settings)
        config = uvicorn.Config(
            self.app,
            host="127.0.0.1",
            port=self.port,
            log_level="warning",
            lifespan="on",
            http=HTTP_PROTOCOL,
        )
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self) -> None:
        self.thread.start()
        wait_until(lambda: self.server.started, 20, what="uvicorn to start")

    def stop(self) -> None:
        self.server.should_exit = True
        if self.thread.is_alive():  # not when a fixture failed before starting it
            self.thread.join(10)


def api_process(settings: Settings, log_path: Path, env: dict | None = None):
    """The API alone (``python -m service.api``, the image's command) as a subprocess on a free
    loopback port, once it answers ``/healthz``; (the process, its URL). ``env``: more variables."""
    port = free_port()
    with open(log_path, "ab") as log:
        api = subprocess.Popen(
            [sys.executable, "-m", "service.api", "--port", str(port), "--log-level", "warning"],
            env={**settings_env(settings), **(env or {})},
            cwd=REPO,
            stdout=log,
            stderr=subprocess.STDOUT,
        )
    url = f"http://127.0.0.1:{port}"

    def answers():
        assert api.poll() is None, log_path.read_text()
        with contextlib.suppress(httpx.HTTPError):
            return httpx.get(f"{url}/healthz", timeout=2).status_code == 200
        return False

    wait_until(answers, 60, interval=0.1, what="the API to start")
    return api, url


def quick_recovery(model_path: str | None, **options) -> dict:
    """Settings of a stack whose workers beat and whose housekeeping sweeps every second or
    less, so a killed or silent worker's job is taken up again within a test; and ``options``."""
    quick = dict(heartbeat_interval=0.5, stale_after=4, housekeeping_interval=1, max_attempts=3)
    return {**quick, "model_path": model_path, **options}


def redis_settings(root: Path, **options) -> tuple[RedisServer, Settings]:
    """A started ``RedisServer`` under ``root``, and the settings of a stack on it: data in
    ``root / "data"``, one torch thread, and ``options``."""
    redis = RedisServer(root)
    redis.start()
    options = {"data_dir": root / "data", "torch_threads": 1, **options}
    return redis, Settings(broker_url=redis.url, **options)


@contextlib.contextmanager
def running(
    api: ApiServer, workers=(), servers=(), *, start_timeout: float = 90, **client_options
) -> Iterator[httpx.Client]:
    """Start ``workers``, then ``api``; yield a client of the API. On the way out, whatever
    happened, stop the API, the workers, then ``servers`` (Redis, moto).

    The workers warm up side by side, and shut down side by side (each one's SIGTERM is sent
    before any is waited for)."""
    try:
        for worker in workers:
            worker.start(wait=False)
        for worker in workers:
            worker.wait_ready(timeout=start_timeout)
        api.start()
        with httpx.Client(base_url=api.url, **{"timeout": 60, **client_options}) as client:
            yield client
    finally:
        api.stop()
        for worker in workers:
            worker.terminate()
        for worker in workers:
            worker.stop()
        for server in servers:
            server.stop()


class DroppingProxy:
    """A TCP relay to ``port`` of one HTTP/1.1 request a connection (sent on with ``Connection:
    close``), which hangs up on the client instead of relaying the answer of the first
    ``POST`` (the server has made the job, the client never hears of it), and in the middle of
    the body of the first result download (``mslnet submit``'s retries). ``heads`` and
    ``answers``: the head of each request and of the server's answer, lowercased."""

    def __init__(self, port: int) -> None:
        self.target, self.dropped, self.cut, self.heads, self.answers = port, 0, 0, [], []
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.port = self.listener.getsockname()[1]
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self) -> None:
        while True:
            try:
                client, _ = self.listener.accept()
            except OSError:
                return
            threading.Thread(target=self._relay, args=(client,), daemon=True).start()

    def _relay(self, client: socket.socket) -> None:
        with client:
            data = b""
            while b"\r\n\r\n" not in data:
                if not (chunk := client.recv(65536)):
                    return
                data += chunk
            head, _, body = data.partition(b"\r\n\r\n")
            self.heads.append(head.lower())
            lines = [
                line for line in head.split(b"\r\n") if not line.lower().startswith(b"connection:")
            ]
            length = next(
                (
                    int(line.split(b":")[1])
                    for line in lines
                    if line.lower().startswith(b"content-length:")
                ),
                0,
            )
            while len(body) < length:
                body += client.recv(65536)
            with socket.create_connection(("127.0.0.1", self.target)) as upstream:
                upstream.sendall(b"\r\n".join([*lines, b"Connection: close"]) + b"\r\n\r\n" + body)
                answer = b""
                while chunk := upstream.recv(65536):
                    answer += chunk
            self.answers.append(answer.partition(b"\r\n\r\n")[0].lower())
            if lines[0].startswith(b"POST") and not self.dropped:
                self.dropped += 1
                return  # the job is made; its answer never reaches the client
            if b"/result" in lines[0] and not self.cut:
                self.cut += 1
                answer = answer[: len(answer) // 2]  # the headers and part of the body
            client.sendall(answer)

    def close(self) -> None:
        self.listener.close()


#: requests whose HTTP framing uvicorn's parser refuses before the app sees them
BAD_FRAMING = {
    "content_length": b"POST /v1/jobs HTTP/1.1\r\nHost: t\r\nContent-Length: 12x\r\n\r\n",
    "two_lengths": b"POST /v1/jobs HTTP/1.1\r\nHost: t\r\nContent-Length: 3\r\n"
    b"Content-Length: 5\r\n\r\nabc",
    "chunked_body": b"POST /v1/jobs?filename=c.xyz HTTP/1.1\r\nHost: t\r\n"
    b"Content-Type: application/octet-stream\r\nTransfer-Encoding: chunked\r\n\r\n"
    b"5\r\n0 0 0\r\nzz\r\nabc\r\n0\r\n\r\n",
    "header_line": b"GET /healthz HTTP/1.1\r\nHost: t\r\nno colon here\r\n\r\n",
}


def raw_answer(url: str, request: bytes) -> tuple[str, dict[str, str], bytes]:
    """Send ``request`` as it is to the server at ``url``; its answer's status line, headers
    (lowercased names) and body, read until the server closes the connection."""
    host, port = url.removeprefix("http://").rsplit(":", 1)
    with socket.create_connection((host, int(port)), timeout=10) as sock:
        sock.sendall(request)
        data = b""
        while chunk := sock.recv(65536):
            data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    status, *lines = head.decode("latin-1").split("\r\n")
    headers = {k.strip().lower(): v.strip() for k, _, v in (x.partition(":") for x in lines)}
    return status, headers, body


def submit(client: httpx.Client, points: np.ndarray, name: str = "scan.ply") -> str:
    """Upload ``points`` as a binary PLY job; its id (asserting the 202)."""
    response = client.post("/v1/jobs", files={"file": (name, ply_bytes(points))})
    assert response.status_code == 202, response.text
    return response.json()["id"]


# -- clouds --------------------------------------------------------------------------------------
def generated_part(n: int, seed: int) -> np.ndarray:
    """(n, 3) float32 points sampled on generated CAD part ``seed`` (sharp edges and faces)."""
    from mslcore.training.synthetic import make_mesh, sample_cloud

    mesh, segments = make_mesh(seed)
    return sample_cloud(mesh, segments, n, seed=seed).points.astype(np.float32)


def with_strays(
    points: np.ndarray, n: int, seed: int, gap: float = 5.0
) -> tuple[np.ndarray, np.ndarray]:
    """``points`` with ``n`` stray points inserted at random rows: half isolated in the
    bounding box grown by a tenth, half in floating groups of 3-6, every one at least ``gap``
    spacings (nearest-neighbour distances) from the cloud. Returns (the cloud, (len,) bool: which rows are strays)."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(seed)
    tree = cKDTree(points)
    spacing = float(np.median(tree.query(points[:: max(1, len(points) // 2000)], k=2)[0][:, 1]))
    low, high = points.min(axis=0), points.max(axis=0)
    margin = 0.1 * (high - low)
    strays: list[np.ndarray] = []
    while sum(len(group) for group in strays) < n:
        alone = sum(len(group) for group in strays) < n // 2
        centre = rng.uniform(low - margin, high + margin)
        group = centre + rng.normal(
            scale=0.7 * spacing, size=(1 if alone else rng.integers(3, 7), 3)
        )
        if tree.query(group)[0].min() > gap * spacing:
            strays.append(group)
    stray = np.concatenate(strays)[:n].astype(points.dtype)
    rows = np.sort(rng.choice(len(points) + n, size=n, replace=False))
    is_stray = np.zeros(len(points) + n, dtype=bool)
    is_stray[rows] = True
    cloud = np.empty((len(points) + n, 3), dtype=points.dtype)
    cloud[is_stray], cloud[~is_stray] = stray, points
    return cloud, is_stray


def cube_points(n: int, seed: int = 0) -> np.ndarray:
    """(n, 3) points sampled uniformly on the surface of the unit cube."""
    rng = np.random.default_rng(seed)
    points = rng.uniform(-0.5, 0.5, size=(n, 3))
    axis = rng.integers(0, 3, size=n)
    points[np.arange(n), axis] = rng.choice([-0.5, 0.5], size=n)
    return points


def new_job(storage, tmp_path, n: int, parameters=None, **fields):
    """A queued job record of a ``cube_points`` cloud of ``n`` points, made in ``storage``
    (``fields`` set on the record)."""
    from worker.jobs import JobParameters, JobRecord, new_job_id

    upload = tmp_path / "upload.ply"
    upload.write_bytes(ply_bytes(cube_points(n, seed=5)))
    record = JobRecord(
        id=new_job_id(),
        created_at=time.time(),
        n_points=n,
        parameters=parameters or JobParameters(),
        input_format="ply",
        input_filename="scan.ply",
        input_file="input.ply",
        **fields,
    )
    storage.create(record, upload)
    return record


def noisy_cube(n: int, noise: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``cube_points`` moved by Gaussian noise of ``noise`` spacings (h = sqrt(6 / n)) in every
    axis, and their labels by the BENCHMARK rule (within h of an edge, clean positions)."""
    clean = cube_points(n, seed)
    spacing = np.sqrt(6 / n)
    to_edge = np.sort(0.5 - np.abs(clean), axis=1)[:, 1]  # the second nearest face's distance
    moved = clean + np.random.default_rng(seed + 1).normal(scale=noise * spacing, size=clean.shape)
    return moved, to_edge <= spacing


def ply_bytes(points: np.ndarray, *, ascii: bool = False, extra: dict | None = None) -> bytes:
    """A PLY file of ``points`` (float32 x y z, plus float32 ``extra`` properties)."""
    extra = extra or {}
    names = ["x", "y", "z", *extra]
    header = [
        "ply",
        "format ascii 1.0" if ascii else "format binary_little_endian 1.0",
        f"element vertex {len(points)}",
        *[f"property float {name}" for name in names],
        "end_header",
    ]
    columns = [points[:, 0], points[:, 1], points[:, 2], *extra.values()]
    table = np.column_stack(columns).astype("<f4")
    head = ("\n".join(header) + "\n").encode()
    if ascii:
        return head + "\n".join(" ".join(f"{v:.6f}" for v in row) for row in table).encode() + b"\n"
    return head + table.tobytes()


def read_ply_table(data: bytes) -> tuple[list[tuple[str, str]], np.ndarray]:
    """Parse a binary little-endian PLY's vertex element (what the service returns)."""
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode().splitlines()
    assert "format binary_little_endian 1.0" in header
    types = {
        "float": "<f4",
        "float32": "<f4",
        "double": "<f8",
        "float64": "<f8",
        "uchar": "u1",
        "uint8": "u1",
        "int": "<i4",
        "int32": "<i4",
        "uint": "<u4",
        "short": "<i2",
        "ushort": "<u2",
    }
    props = [(line.split()[2], line.split()[1]) for line in header if line.startswith("property")]
    count = next(int(line.split()[2]) for line in header if line.startswith("element vertex"))
    dtype = np.dtype([(name, types[kind]) for name, kind in props])
    return props, np.frombuffer(data[end:], dtype=dtype, count=count)


def wait_for_job(
    client: httpx.Client,
    job_id: str,
    states=("succeeded", "failed", "cancelled", "expired"),
    timeout: float = 90,
) -> dict:
    def done():
        job = client.get(f"/v1/jobs/{job_id}").json()
        return job if job["state"] in states else None

    return wait_until(done, timeout, interval=0.1, what=f"job {job_id} to reach {states}")


def wired_app(settings: Settings, storage):
    """``create_app``'s app with its settings, ``storage`` and a ``JobService`` on a queue client
    given by ``dependency_overrides``: the routes on real objects, with no server process."""
    from service.app import create_app
    from service.deps import get_jobs, get_settings, get_storage
    from service.jobs import JobService
    from worker.client import QueueClient

    app = create_app(settings)
    jobs = JobService(settings, storage, QueueClient(settings))
    app.dependency_overrides.update(
        {get_settings: lambda: settings, get_storage: lambda: storage, get_jobs: lambda: jobs}
    )
    return app


#: the members every problem document of the API has (RFC 9457, ``service.errors.problem``)
PROBLEM_MEMBERS = {"type", "title", "status", "detail", "code", "instance"}


def assert_problem(response: httpx.Response, status: int, code: str | None = None) -> dict:
    """``response`` is the problem document of ``status`` (and ``code``, when given); its body."""
    assert response.status_code == status, response.text
    assert response.headers["content-type"] == "application/problem+json", response.headers
    problem = response.json()
    assert PROBLEM_MEMBERS <= set(problem) and problem["detail"], problem
    assert problem["status"] == status and type(problem["status"]) is int, problem
    assert problem["type"] == f"/problems/{problem['code']}", problem
    assert problem["instance"] == response.request.url.path, problem
    if code is not None:
        assert problem["code"] == code, problem
    return problem


class MotoServer(_LoopbackServer):
    """moto's standalone S3-compatible server (``python -m moto.server``) on a free loopback port.

    A real HTTP server in a subprocess, so the code under test (and its child processes) talks
    S3 over the network exactly as it would to MinIO or AWS.
    """

    ACCESS_KEY, SECRET_KEY, REGION = "test", "test", "us-east-1"

    def __init__(self, log_path: Path | None = None) -> None:
        super().__init__()
        self.log_path = log_path

    @property
    def endpoint(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self, timeout: float = 30) -> None:
        self._log = open(self.log_path, "ab") if self.log_path else subprocess.DEVNULL  # noqa: SIM115
        self.process = subprocess.Popen(
            [sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(self.port)],
            stdout=self._log,
            stderr=subprocess.STDOUT,
        )

        def answers() -> bool:
            if self.process.poll() is not None:
                raise AssertionError(f"moto server exited ({self.process.returncode})")
            try:
                return httpx.get(f"{self.endpoint}/moto-api/", timeout=0.5).status_code < 500
            except httpx.HTTPError:
                return False

        wait_until(answers, timeout, interval=0.1, what="the moto server to answer")

    @property
    def env(self) -> dict[str, str]:
        """The AWS_* variables that point boto3 (here or in a child process) at this server.

        No profile files and no instance metadata: nothing of the machine's own AWS setup.
        """
        return {
            "AWS_ENDPOINT_URL": self.endpoint,
            "AWS_ACCESS_KEY_ID": self.ACCESS_KEY,
            "AWS_SECRET_ACCESS_KEY": self.SECRET_KEY,
            "AWS_REGION": self.REGION,
            "AWS_DEFAULT_REGION": self.REGION,
            "AWS_CONFIG_FILE": os.devnull,
            "AWS_SHARED_CREDENTIALS_FILE": os.devnull,
            "AWS_EC2_METADATA_DISABLED": "true",
        }

    def create_bucket(self, bucket: str) -> dict[str, str]:
        """Create ``bucket`` (if it is not there yet); return :attr:`env` for child processes."""
        import boto3

        client = boto3.client(
            "s3",
            endpoint_url=self.endpoint,
            aws_access_key_id=self.ACCESS_KEY,
            aws_secret_access_key=self.SECRET_KEY,
            region_name=self.REGION,
        )
        with contextlib.suppress(client.exceptions.BucketAlreadyOwnedByYou):
            client.create_bucket(Bucket=bucket)
        return self.env

    def stop(self) -> None:
        started = self.process is not None
        super().stop()
        if started and self._log is not subprocess.DEVNULL:
            self._log.close()
