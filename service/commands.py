"""``mslnet serve``: the API and its workers on one machine, with nothing else installed.

The embedded default (no ``MSLNET_BROKER_URL``): when ``redis-server`` is on PATH, ``serve``
starts one itself on a free loopback port (append-only file under ``MSLNET_DATA_DIR/redis``, so
queued jobs survive a restart) and stops it on exit. Otherwise it falls back to kombu's filesystem
transport (messages as files under ``MSLNET_DATA_DIR/queue``).

Why Redis first: it is the broker every multi-machine deployment uses, so the one-machine set-up
runs exactly the code path of production (acks_late redelivery after a crashed worker, visibility
timeout, the same readiness checks); the filesystem transport polls, has no redelivery of
unacknowledged messages, and works only where API and workers share a disk, which is fine for a
laptop but is the fallback, not the default. ``--broker`` forces either.

With ``MSLNET_BROKER_URL=redis://...`` set, ``serve`` starts no broker and uses that one, and more
``mslnet worker`` processes on other machines can share the queue and ``MSLNET_DATA_DIR``.

The command supervises its children (broker, worker, API), each in its own session so that Ctrl-C
reaches only the supervisor, which stops them in order (API, worker, broker); on Linux the children
are also told to exit if the supervisor dies (``PR_SET_PDEATHSIG``). A child that dies on its own
is started again with back-off (``_Child``): a killed worker costs its job one attempt, not the
service.

The worker compiles the detection kernels before it takes a job (``worker.warmup``); ``/readyz``
answers 503 until then, and ``serve`` prints a line once it holds.
"""

from __future__ import annotations

import argparse
import ctypes
import errno
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time

STOP_TIMEOUT = 15.0
#: seconds before a child that exited is started again, doubling up to the maximum
RESTART_DELAY, RESTART_DELAY_MAX = 1.0, 60.0


def _free_port(host: str = "127.0.0.1") -> int:
    with socket.socket() as sock:
        sock.bind((host, 0))
        return sock.getsockname()[1]


def cannot_listen(host: str, port: int) -> str:
    """Why the API could not listen on ``host:port`` ("" when it can), tried the way uvicorn
    binds (``SO_REUSEADDR``): a port in use would otherwise crash the API at each restart,
    for ever, behind a broker and a worker that started fine."""
    try:
        family, kind, _, _, address = socket.getaddrinfo(
            host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE
        )[0]
        with socket.socket(family, kind) as sock:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.bind(address)
    except (OSError, OverflowError) as exc:
        why = "it is in use" if getattr(exc, "errno", None) == errno.EADDRINUSE else str(exc)
        return f"cannot listen on {host}:{port}: {why}; pick another --port or --host"
    return ""


def _api_answers(host: str, port: int) -> bool:
    """Whether the API answers ``/healthz`` on ``host:port`` (its wildcard addresses asked on
    loopback): "ready" is not printed while the API restarts over and over behind a worker that
    warmed up fine."""
    import httpx

    host = {"": "127.0.0.1", "0.0.0.0": "127.0.0.1", "::": "::1"}.get(host, host)
    netloc = f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
    try:
        return httpx.get(f"http://{netloc}/healthz", timeout=2.0).status_code == 200
    except httpx.HTTPError:
        return False


def _die_with_parent() -> None:  # runs in the child between fork and exec
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def _spawn(argv: list[str], env: dict[str, str], log_path=None) -> subprocess.Popen:
    output = open(log_path, "ab") if log_path else None  # noqa: SIM115
    return subprocess.Popen(
        argv,
        env=env,
        start_new_session=True,
        stdout=output,
        stderr=output,
        preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None,
    )


def _stop(process: subprocess.Popen | None, name: str, timeout: float = STOP_TIMEOUT) -> None:
    if process is None or process.poll() is not None:
        return
    process.send_signal(signal.SIGTERM)
    try:
        process.wait(timeout)
    except subprocess.TimeoutExpired:
        print(f"mslnet serve: {name} did not stop in {timeout:g} s; killing it", flush=True)
        process.kill()
        process.wait(5)


def _wait_for_redis(port: int, process: subprocess.Popen, timeout: float = 15.0) -> None:
    import redis

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise RuntimeError(f"redis-server exited with status {process.returncode}")
        try:
            if redis.Redis(host="127.0.0.1", port=port, socket_connect_timeout=0.3).ping():
                return
        except redis.RedisError:
            time.sleep(0.1)
    raise RuntimeError(f"redis-server did not answer within {timeout:g} s")


def start_broker(choice: str, data_dir) -> tuple[str, subprocess.Popen | None]:
    """(broker URL, the redis-server process or None) for the embedded default."""
    redis_server = shutil.which("redis-server")
    if choice == "redis" and redis_server is None:
        raise RuntimeError("--broker redis: redis-server is not on PATH")
    if choice == "filesystem" or redis_server is None:
        return "filesystem://", None
    port = _free_port()
    return f"redis://127.0.0.1:{port}/0", _redis_server(redis_server, port, data_dir)


def restart_broker(url: str, data_dir) -> subprocess.Popen:
    """The embedded redis-server of ``url`` again, on its port, from its append-only file."""
    redis_server = shutil.which("redis-server")
    if redis_server is None:
        raise RuntimeError("redis-server is no longer on PATH")
    return _redis_server(redis_server, int(url.rsplit(":", 1)[1].split("/")[0]), data_dir)


def _redis_server(redis_server: str, port: int, data_dir) -> subprocess.Popen:
    folder = data_dir / "redis"
    folder.mkdir(parents=True, exist_ok=True)
    process = _spawn(
        [
            redis_server,
            "--bind",
            "127.0.0.1",
            "--port",
            str(port),
            "--protected-mode",
            "yes",
            "--dir",
            str(folder),
            "--appendonly",
            "yes",
            "--save",
            "",
            "--loglevel",
            "warning",
        ],
        dict(os.environ),
        folder / "redis.log",
    )
    try:
        _wait_for_redis(port, process)
    except RuntimeError:
        _stop(process, "redis-server")
        raise
    return process


def run_serve(args: argparse.Namespace) -> int:
    from worker.settings import SettingsError, get_settings
    from worker.storage import open_storage
    from worker.warmup import model_refusal

    if why := cannot_listen(args.host, args.port):  # before anything is started
        print(f"mslnet serve: {why}", flush=True)
        return 2
    try:
        settings = get_settings()
    except SettingsError as exc:  # before anything is started
        print(f"mslnet serve: {exc}", flush=True)
        return 2
    if args.broker == "redis" and not settings.broker_url and not shutil.which("redis-server"):
        print(
            "mslnet serve: --broker redis: redis-server is not on PATH; install it "
            "(apt-get install redis-server) or use --broker filesystem",
            flush=True,
        )
        return 2
    # the worker refuses such a model, exit 2, and would be restarted for ever
    if why := model_refusal(settings.model_path, settings.device):
        print(f"mslnet serve: {why}", flush=True)
        return 2
    data_dir = settings.data_dir
    data_dir.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "MSLNET_DATA_DIR": str(data_dir)}
    stop = threading.Event()
    exit_code = [0]

    def _on_signal(signum, _frame):
        stop.set()

    signal.signal(signal.SIGTERM, _on_signal)
    signal.signal(signal.SIGINT, _on_signal)
    children: dict[str, _Child] = {}
    try:
        if settings.broker_url:
            broker = settings.broker_url
        else:
            broker, redis_process = start_broker(args.broker, data_dir)
            if redis_process is not None:
                children["redis-server"] = _Child(
                    "redis-server", lambda: restart_broker(broker, data_dir), redis_process
                )
        env["MSLNET_BROKER_URL"] = broker
        worker_argv = [sys.executable, "-m", "worker", "--concurrency", str(args.workers)]
        from service.framing import HTTP_PROTOCOL  # uvicorn's world: here, not at every command

        api_argv = [
            sys.executable,
            "-m",
            "uvicorn",
            "service.app:create_app",
            "--factory",
            "--http",
            HTTP_PROTOCOL,
            "--host",
            args.host,
            "--port",
            str(args.port),
            "--log-level",
            "warning",
        ]
        children["worker"] = _Child("worker", lambda: _spawn(worker_argv, env))
        children["API"] = _Child("API", lambda: _spawn(api_argv, env))
        shown = broker.split("@")[-1]
        print(
            f"mslnet serve: http://{args.host}:{args.port} (docs at /docs); broker {shown}; "
            f"{args.workers} worker process(es); data in {data_dir}",
            flush=True,
        )
        storage, started, announced = open_storage(settings), time.monotonic(), False
        while not stop.wait(0.5):
            worker = children["worker"].process
            if (
                not announced
                and any(
                    w.get("ready") is True and w.get("pid") == worker.pid
                    for w in storage.live_workers(3 * settings.heartbeat_interval + 1)
                )
                and _api_answers(args.host, args.port)
            ):
                announced = True
                print(
                    f"mslnet serve: ready in {time.monotonic() - started:.0f} s "
                    "(the worker has compiled its kernels, the API answers)",
                    flush=True,
                )
            for child in children.values():
                child.watch()
    except RuntimeError as exc:
        print(f"mslnet serve: {exc}", flush=True)
        exit_code[0] = 1
    finally:
        for name in ("API", "worker", "redis-server"):
            if name in children:
                _stop(
                    children[name].process, name, timeout=30.0 if name == "worker" else STOP_TIMEOUT
                )
    return exit_code[0]


class _Child:
    """One supervised child: started now, started again with back-off whenever it exits.

    The back-off doubles from ``RESTART_DELAY`` up to ``RESTART_DELAY_MAX`` while the child keeps
    dying soon after its start, and is forgotten once it has run for ``RESTART_DELAY_MAX``. Jobs a
    dead worker held are redelivered (acks_late) or queued again by the API's sweep.
    """

    def __init__(self, name: str, spawn, process: subprocess.Popen | None = None) -> None:
        self.name, self.spawn = name, spawn
        self.process = process or spawn()
        self.started = time.monotonic()
        self.delay, self.restart_at = RESTART_DELAY, None

    def watch(self) -> None:
        now = time.monotonic()
        if self.restart_at is not None:
            if now >= self.restart_at:
                self.restart_at = None
                try:
                    self.process, self.started = self.spawn(), now
                except (OSError, RuntimeError) as exc:
                    print(f"mslnet serve: could not restart the {self.name}: {exc}", flush=True)
                    self.restart_at = now + self.delay
            return
        if self.process.poll() is None:
            return
        if now - self.started >= RESTART_DELAY_MAX:
            self.delay = RESTART_DELAY
        print(
            f"mslnet serve: the {self.name} exited ({self.process.returncode}); "
            f"restarting it in {self.delay:g} s",
            flush=True,
        )
        self.restart_at = now + self.delay
        self.delay = min(2 * self.delay, RESTART_DELAY_MAX)


def within(low: int, high: int, what: str):
    """argparse ``type``: an integer from ``low`` to ``high``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = low - 1
        if not low <= value <= high:
            raise argparse.ArgumentTypeError(f"expected {what} ({low} to {high}), got {text!r}")
        return value

    return parse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--host", default="127.0.0.1", help="address of the API (default 127.0.0.1)"
    )
    parser.add_argument(
        "--port",
        type=within(1, 65535, "a TCP port"),
        default=8000,
        help="port of the API (default 8000)",
    )
    parser.add_argument(
        "--workers",
        type=within(1, 1024, "a process count"),
        default=1,
        help="detection jobs run at once (default 1)",
    )
    parser.add_argument(
        "--broker",
        choices=("auto", "redis", "filesystem"),
        default="auto",
        help="embedded broker when MSLNET_BROKER_URL is unset: auto (redis-server "
        "if on PATH, else filesystem), redis, or filesystem",
    )


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "serve",
        help="run the job API with its workers on this machine",
        description="Run the HTTP job API and detection workers on this machine. Without "
        "MSLNET_BROKER_URL it starts its own broker (redis-server when on PATH, else a filesystem "
        "queue under MSLNET_DATA_DIR). Ctrl-C or SIGTERM stops everything it started.",
    )
    add_arguments(parser)
    parser.set_defaults(func=run_serve)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="mslnet serve")
    add_arguments(parser)
    return run_serve(parser.parse_args(argv))
