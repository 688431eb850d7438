"""A callback host that answers a header line every second, never finishing, holds one attempt
for ``MSLNET_CALLBACK_TIMEOUT`` and a margin, not for the jobs' time limit: the delivery fails
with the reason and the jobs queued behind it run (a real worker, a real trickling server)."""

from __future__ import annotations

import socket
import threading
import time

from tests.service_fixtures import (
    ApiServer,
    WorkerProcess,
    cube_points,
    ply_bytes,
    redis_settings,
    running,
    submit,
    wait_for_job,
    wait_until,
)


def trickling_server() -> tuple[int, threading.Event]:
    """A loopback HTTP server that sends its status line, then one header line a second."""
    listener = socket.socket()
    listener.bind(("127.0.0.1", 0))
    listener.listen(8)
    done = threading.Event()

    def answer(conn: socket.socket) -> None:
        with conn:
            conn.recv(65536)
            try:
                conn.sendall(b"HTTP/1.1 200 OK\r\n")
                while not done.wait(1.0):
                    conn.sendall(b"X-Slow: 1\r\n")
            except OSError:
                pass

    def serve() -> None:
        listener.settimeout(0.5)
        while not done.is_set():
            try:
                conn, _ = listener.accept()
            except TimeoutError:
                continue
            threading.Thread(target=answer, args=(conn,), daemon=True).start()
        listener.close()

    threading.Thread(target=serve, daemon=True).start()
    return listener.getsockname()[1], done


def test_a_trickling_callback_host_cannot_hold_the_worker(tmp_path, model_path):
    port, done = trickling_server()
    redis, settings = redis_settings(
        tmp_path,
        model_path=model_path,
        callback_allowed_hosts=[f"127.0.0.1:{port}"],
        callback_timeout=2,
        callback_retries=0,
        heartbeat_interval=0.5,
    )
    worker = WorkerProcess(settings, tmp_path / "worker.log")
    try:
        with running(ApiServer(settings), [worker], [redis]) as client:
            body = ply_bytes(cube_points(2_000, seed=1))
            answer = client.post(
                "/v1/jobs",
                files={"file": ("a.ply", body)},
                data={"callback_url": f"http://127.0.0.1:{port}/hook"},
            )
            assert answer.status_code == 202, answer.text
            first = answer.json()["id"]
            assert wait_for_job(client, first)["state"] == "succeeded"
            second = submit(client, cube_points(2_000, seed=2))  # queued behind the callback
            started = time.monotonic()

            def delivery_failed():
                state = client.get(f"/v1/jobs/{first}").json()["callback_state"] or ""
                return state if state.startswith("failed") else None

            state = wait_until(delivery_failed, 40, interval=0.2, what="the delivery to fail")
            assert "no complete answer within 7 s" in state, state
            assert wait_for_job(client, second, timeout=60)["state"] == "succeeded"
            # the attempt was stopped after the timeout and the margin, not at the time limit
            assert time.monotonic() - started < 40, worker.log_tail()
    finally:
        done.set()
