"""``mslnet serve``, the embedded default: one command, no broker configured, stops cleanly."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from tests.service_fixtures import (
    BAD_FRAMING,
    REPO,
    cube_points,
    free_port,
    ply_bytes,
    raw_answer,
    wait_for_job,
    wait_until,
)


def processes_with(marker: str) -> list[int]:
    """Pids of live processes whose environment holds ``marker``."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            if marker.encode() in (entry / "environ").read_bytes():
                status = (entry / "status").read_text()
                if "\nState:\tZ" not in status:
                    found.append(int(entry.name))
        except OSError:
            continue
    return found


def is_worker_main(pid: int) -> bool:
    """The ``python -m worker`` process itself (not its pool, which shares its command line)."""
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        parent = int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
        parent_argv = Path(f"/proc/{parent}/cmdline").read_bytes().split(b"\0")
    except (OSError, ValueError, IndexError):
        return False
    return b"worker" in argv and b"-m" in argv and b"worker" not in parent_argv


@pytest.mark.parametrize("broker", ["auto", "filesystem"])
def test_serve_runs_a_job_and_stops_with_its_children(tmp_path, model_path, broker):
    data_dir = tmp_path / f"serve-{broker}"
    env = {k: v for k, v in os.environ.items() if not k.startswith("MSLNET_")}
    env.update(
        MSLNET_DATA_DIR=str(data_dir), MSLNET_HEARTBEAT_INTERVAL="0.5", MSLNET_TORCH_THREADS="1"
    )
    if model_path:
        env["MSLNET_MODEL_PATH"] = model_path
    port = free_port()
    log = open(tmp_path / "serve.log", "wb")  # noqa: SIM115
    process = subprocess.Popen(
        [
            "nice",
            "-n",
            "10",
            sys.executable,
            "-m",
            "service",
            "--port",
            str(port),
            "--broker",
            broker,
        ],
        env=env,
        cwd=REPO,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    marker = f"MSLNET_DATA_DIR={data_dir}"
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30) as client:

            def ready():
                assert process.poll() is None, (tmp_path / "serve.log").read_text()
                try:
                    return client.get("/readyz").status_code == 200
                except httpx.HTTPError:
                    return False

            wait_until(ready, 90, interval=0.3, what="mslnet serve to be ready")
            wait_until(  # said once the worker has warmed up and the API answers
                lambda: b"mslnet serve: ready in" in (tmp_path / "serve.log").read_bytes(),
                10,
                what="serve to say it is ready",
            )
            if broker == "auto":
                assert any((data_dir / "redis").iterdir()), "serve should have started redis-server"
            response = client.post(
                "/v1/jobs", files={"file": ("c.ply", ply_bytes(cube_points(1200)))}
            )
            assert response.status_code == 202, response.text
            job = wait_for_job(client, response.json()["id"], timeout=90)
            assert job["state"] == "succeeded", job
            assert client.get(job["links"]["result_ply"]).content.startswith(b"ply")
            framing = raw_answer(f"http://127.0.0.1:{port}", BAD_FRAMING["content_length"])
            assert framing[1]["content-type"] == "application/problem+json", framing
            assert len(processes_with(marker)) >= 3  # supervisor, worker (+ its pool), API
            if broker == "auto":
                # a worker that dies is started again, and the service goes on
                (worker,) = [p for p in processes_with(marker) if is_worker_main(p)]
                os.kill(worker, signal.SIGKILL)
                wait_until(
                    lambda: b"restarting it" in (tmp_path / "serve.log").read_bytes(),
                    20,
                    what="serve to restart its worker",
                )
                response = client.post(
                    "/v1/jobs", files={"file": ("d.ply", ply_bytes(cube_points(1300)))}
                )
                job = wait_for_job(client, response.json()["id"], timeout=120)
                assert job["state"] == "succeeded", job
                assert process.poll() is None
    finally:
        process.send_signal(signal.SIGTERM)
        code = process.wait(60)
        log.close()
    assert code == 0, (tmp_path / "serve.log").read_text()
    wait_until(lambda: not processes_with(marker), 20, what="serve's children to exit")


def _refused(module: str, *argv: str, env: dict) -> list[str]:
    """``python -m module argv...``, which must exit 2 before it starts anything; the lines it
    printed (stdout and stderr)."""
    run = subprocess.run(
        [sys.executable, "-m", module, *argv],
        env=env,
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert run.returncode == 2, run.stdout + run.stderr
    return (run.stdout + run.stderr).strip().splitlines()


def test_serve_on_a_port_in_use_says_so_and_exits_before_starting_anything(tmp_path):
    """It started the broker and the worker, restarted the API every 1 s doubling to 60 s for
    ever ("address already in use" each time) and even printed "ready"."""
    import socket

    env = {k: v for k, v in os.environ.items() if not k.startswith("MSLNET_")}
    env["MSLNET_DATA_DIR"] = str(tmp_path / "data")
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        lines = _refused("service", "--port", str(port), "--broker", "filesystem", env=env)
    assert len(lines) == 1 and f"127.0.0.1:{port}" in lines[0] and "in use" in lines[0], lines
    assert not (tmp_path / "data" / "queue").exists()  # no broker was started


@pytest.mark.parametrize(
    ("command", "setting"),
    [
        ("service", "MSLNET_TILE_POINTS=abc"),
        ("service", "MSLNET_HOUSEKEEPING_INTERVAL=0"),
        ("worker", "MSLNET_UPLOAD_TIMEOUT=-1"),
    ],
    ids=["serve-text", "serve-zero", "worker-negative"],
)
def test_serve_and_worker_refuse_a_setting_they_cannot_take_in_one_line(tmp_path, command, setting):
    """``MSLNET_TILE_POINTS=abc`` ended 'unexpected ValidationError: 1 validation error for
    Settings\\ntile_points...', exit 1; ``MSLNET_HOUSEKEEPING_INTERVAL=0`` was taken and the API's
    sweep ran without a pause (a core busy), ``MSLNET_UPLOAD_TIMEOUT=-1`` answered every upload
    408: now each names the variable and exits 2 before anything starts."""
    name, value = setting.split("=")
    env = {k: v for k, v in os.environ.items() if not k.startswith("MSLNET_")}
    env.update({"MSLNET_DATA_DIR": str(tmp_path / "data"), name: value})
    env["MSLNET_BROKER_URL"] = "redis://127.0.0.1:1/0"  # never reached
    argv = ["--port", str(free_port()), "--broker", "filesystem"] if command == "service" else []
    lines = _refused(command, *argv, env=env)
    assert len(lines) == 1 and f"{name}={value!r} is not valid" in lines[0], lines
    assert not (tmp_path / "data").exists()


def test_serve_with_broker_redis_but_no_redis_server_says_what_to_do(tmp_path):
    """``--broker redis`` with no redis-server on PATH printed only that, exit 1, after it had
    made the data directory: now it names the way out and exits 2 before anything starts."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("MSLNET_")}
    env.update(MSLNET_DATA_DIR=str(tmp_path / "data"), PATH=str(tmp_path))  # no redis-server
    lines = _refused("service", "--port", str(free_port()), "--broker", "redis", env=env)
    assert len(lines) == 1 and "redis-server is not on PATH" in lines[0], lines
    assert "--broker filesystem" in lines[0] and not (tmp_path / "data").exists()


def test_the_api_alone_refuses_to_start_without_a_broker(tmp_path):
    """``mslnet api`` without ``MSLNET_BROKER_URL`` listened, took every upload and answered it
    503 ``queue_unavailable`` "retry in a few seconds" (never true), ``/readyz`` 500 ``internal``:
    now it says so in one line, as ``mslnet worker`` does, and exits 2 before it listens."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("MSLNET_")}
    env["MSLNET_DATA_DIR"] = str(tmp_path / "data")
    lines = _refused("service.api", "--port", str(free_port()), env=env)
    assert len(lines) == 1 and "MSLNET_BROKER_URL is not set" in lines[0], lines
    assert "mslnet serve" in lines[0] and not (tmp_path / "data").exists()


def test_the_app_under_plain_uvicorn_without_a_broker_is_not_ready_and_says_why(tmp_path):
    """``uvicorn service.app:create_app --factory`` (``service.app``'s way to run it) starts
    without ``MSLNET_BROKER_URL``, where ``mslnet api`` refuses to: ``/readyz`` answered 500
    (the broker check raised) and the sweep logged a traceback each second. Now ``/readyz``
    is 503 ``not_ready`` naming the variable in one line, and an upload 503 saying the same."""
    from tests.service_fixtures import stop_process

    port, log = free_port(), tmp_path / "api.log"
    env = {k: v for k, v in os.environ.items() if not k.startswith("MSLNET_")}
    env.update(MSLNET_DATA_DIR=str(tmp_path / "data"), MSLNET_HOUSEKEEPING_INTERVAL="0.2")
    argv = [sys.executable, "-m", "uvicorn", "service.app:create_app", "--factory"]
    with open(log, "wb") as output:
        api = subprocess.Popen(
            [*argv, "--port", str(port)], env=env, cwd=REPO, stdout=output, stderr=output
        )
    url = f"http://127.0.0.1:{port}"
    try:

        def answers():
            assert api.poll() is None, log.read_text()
            try:
                return httpx.get(f"{url}/readyz", timeout=5)
            except httpx.HTTPError:
                return None

        ready = wait_until(answers, 30, interval=0.2, what="the API to answer")
        assert ready.status_code == 503, ready.text
        problem = ready.json()
        assert problem["code"] == "not_ready" and "\n" not in problem["detail"], problem
        assert "MSLNET_BROKER_URL is not set" in problem["detail"], problem
        upload = httpx.post(
            f"{url}/v1/jobs", files={"file": ("a.ply", ply_bytes(cube_points(500)))}, timeout=30
        )
        assert upload.status_code == 503 and upload.json()["code"] == "queue_unavailable"
        assert "MSLNET_BROKER_URL is not set" in upload.json()["detail"], upload.text
        time.sleep(1.0)  # a few sweeps
    finally:
        stop_process(api, timeout=10)
    assert "Traceback" not in log.read_text(), log.read_text()


@pytest.mark.parametrize(
    "argv", [["--port", "99999"], ["--port", "0"], ["--workers", "0"]], ids=["port", "0", "workers"]
)
def test_serve_refuses_a_port_or_worker_count_it_cannot_use(argv, capsys):
    """``--port 99999`` started the broker and the worker before the API failed on it."""
    from service.commands import main

    with pytest.raises(SystemExit) as stopped:
        main(argv)
    assert stopped.value.code == 2
    assert f"argument {argv[0]}" in capsys.readouterr().err


def _image_api_commands() -> dict[str, list[str]]:
    """The API command of the image (the Dockerfile's exec-form CMD) and of docker-compose.yml's
    api service, as this machine runs them (``python`` is this interpreter)."""
    import json
    import re

    cmd = [
        line for line in (REPO / "Dockerfile").read_text().splitlines() if line.startswith("CMD [")
    ][-1]
    compose = (REPO / "docker-compose.yml").read_text()
    block = re.search(r"^  api:\n(.*?)(?=^  \S|^\S|\Z)", compose, re.MULTILINE | re.DOTALL)
    found = re.search(r"^\s+command:\s*(\[.*?\])", block.group(1), re.MULTILINE)
    commands = {"Dockerfile": json.loads(cmd[4:]), "compose": json.loads(found.group(1))}
    return {
        where: [sys.executable if word == "python" else word for word in argv]
        for where, argv in commands.items()
    }


def _on_port(argv: list[str], port: int) -> list[str]:
    argv = list(argv)
    argv[argv.index("--port") + 1] = str(port)
    argv[argv.index("--host") + 1] = "127.0.0.1"
    return argv


@pytest.mark.parametrize("where", ["Dockerfile", "compose"])
def test_the_images_api_command_refuses_a_bad_setting_in_one_line(tmp_path, where):
    """uvicorn's ``--factory`` loading of ``service.app:create_app`` printed a 40-line
    traceback ending in the reason for ``MSLNET_TILE_POINTS=abc`` and exited 1."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("MSLNET_")}
    env.update(MSLNET_DATA_DIR=str(tmp_path / "data"), MSLNET_TILE_POINTS="abc")
    env["MSLNET_BROKER_URL"] = "redis://127.0.0.1:1/0"  # never reached
    argv = _on_port(_image_api_commands()[where], free_port())
    run = subprocess.run(argv, env=env, cwd=REPO, capture_output=True, text=True, timeout=60)
    lines = (run.stdout + run.stderr).strip().splitlines()
    assert run.returncode == 2, run.stdout + run.stderr
    assert len(lines) == 1 and "MSLNET_TILE_POINTS='abc' is not valid" in lines[0], lines
    assert not (tmp_path / "data").exists()


def test_the_images_api_command_serves_and_takes_the_proxys_client_address(tmp_path):
    """The image's CMD listens, answers ``/healthz``, and with ``--proxy-headers`` logs the
    client that loopback's proxy names in ``X-Forwarded-For``."""
    from tests.service_fixtures import RedisServer, stop_process

    redis = RedisServer(tmp_path)
    redis.start()
    port, log = free_port(), tmp_path / "api.log"
    env = {k: v for k, v in os.environ.items() if not k.startswith("MSLNET_")}
    env.update(MSLNET_DATA_DIR=str(tmp_path / "data"), MSLNET_BROKER_URL=redis.url)
    argv = _on_port(_image_api_commands()["Dockerfile"], port)
    with open(log, "wb") as output:
        api = subprocess.Popen(argv, env=env, cwd=REPO, stdout=output, stderr=subprocess.STDOUT)
    try:

        def healthy():
            assert api.poll() is None, log.read_text()
            try:
                return httpx.get(
                    f"http://127.0.0.1:{port}/healthz",
                    headers={"X-Forwarded-For": "203.0.113.9"},
                    timeout=1,
                ).status_code
            except httpx.HTTPError:
                return None

        assert wait_until(healthy, 30, interval=0.2, what="the API to answer") == 200
        framing = raw_answer(f"http://127.0.0.1:{port}", BAD_FRAMING["chunked_body"])
        assert framing[1]["content-type"] == "application/problem+json", framing
    finally:
        stop_process(api, timeout=10)
        redis.stop()
    assert '203.0.113.9:0 - "GET /healthz' in log.read_text(), log.read_text()


@pytest.mark.parametrize("command", ["worker", "service"])
@pytest.mark.parametrize("model", ["missing", "broken"])
def test_worker_and_serve_refuse_a_model_they_cannot_load_in_one_line(tmp_path, command, model):
    """The worker stayed up with a missing or broken ``MSLNET_MODEL_PATH``, its heartbeat said
    ready, ``/readyz`` answered 200 and every job failed ``internal`` with the loader's
    exception; ``mslnet serve`` started it and restarted it as it went."""
    path = tmp_path / f"{model}.pt"
    if model == "broken":
        path.write_text("not a checkpoint\n")
    env = {k: v for k, v in os.environ.items() if not k.startswith("MSLNET_")}
    env.update(MSLNET_DATA_DIR=str(tmp_path / "data"), MSLNET_MODEL_PATH=str(path))
    env["MSLNET_BROKER_URL"] = "redis://127.0.0.1:1/0"  # never reached
    if command == "service":
        del env["MSLNET_BROKER_URL"]
    argv = ["--port", str(free_port()), "--broker", "filesystem"] if command == "service" else []
    lines = _refused(command, *argv, env=env)
    assert len(lines) == 1 and lines[0].startswith(
        f"mslnet {'serve' if command == 'service' else 'worker'}: "
    ), lines
    assert f"MSLNET_MODEL_PATH={str(path)!r} cannot be loaded" in lines[0], lines
    assert not (tmp_path / "data").exists()
