"""Production-install smoke tests: install as a user would, start the service, detect one part.

``python3 .ci/smoke_install.py readme``
    A fresh virtual environment, the README's install command and nothing else (no extras, so
    the test extras cannot hide a missing dependency), then ``mslnet serve`` with redis-server
    on PATH, on a free loopback port.

``python3 .ci/smoke_install.py dockerfile``
    The Dockerfile's own steps without a container engine: its ENV, its COPY sources in a fresh
    work directory, each of its RUN commands in a fresh virtual environment (standing in for the
    image's Python) as a non-root user, then what docker-compose.yml runs from the image, as that
    user: a redis-server, the worker command and the image's CMD (bound to loopback).

Both then wait for ``/readyz`` (the worker has compiled its kernels), ``POST /v1/detect`` the
included ``examples/part.ply`` and check the answer: a labeled PLY with every input point, in
input order, with ``sharp`` and ``sharpness``. Whatever happens, every process started is
stopped (found by a marker in its environment) and the temporary directory is removed. Any
failure exits 1 with a one-line reason and the logs' tails. Standard library only: it must run
before anything of the project is installed.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import pwd
import re
import shlex
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
import uuid
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PART = REPO / "examples" / "part.ply"
READY_TIMEOUT = 600.0  # a cold start compiles the kernels: about 20 s on two idle cores
DETECT_TIMEOUT = 300.0
SMOKE_USER = "mslnet-smoke"
# PLY property type -> struct code
PLY_TYPES = {
    "char": "b",
    "int8": "b",
    "uchar": "B",
    "uint8": "B",
    "short": "h",
    "int16": "h",
    "ushort": "H",
    "uint16": "H",
    "int": "i",
    "int32": "i",
    "uint": "I",
    "uint32": "I",
    "float": "f",
    "float32": "f",
    "double": "d",
    "float64": "d",
}


class SmokeFailure(Exception):
    """The install or the service did not do what a user is promised."""


def say(message: str) -> None:
    print(f"smoke: {message}", flush=True)


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def tail(path: Path, n: int = 3000) -> str:
    with contextlib.suppress(OSError):
        return path.read_text(errors="replace")[-n:]
    return ""


# ------------------------------------------------------------------------------------- processes


class Processes:
    """What this run started; ``stop_all`` ends them, and anything else that carries the marker."""

    def __init__(self, marker: str) -> None:
        self.marker = marker
        self.started: list[tuple[str, subprocess.Popen]] = []

    def start(
        self, name: str, argv: list[str], env: dict, log: Path, **options
    ) -> subprocess.Popen:
        env = {**env, "MSLNET_SMOKE_MARKER": self.marker}
        with open(log, "ab") as output:
            process = subprocess.Popen(
                argv,
                env=env,
                stdout=output,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                start_new_session=True,
                **options,
            )
        self.started.append((name, process))
        return process

    def marked(self) -> list[int]:
        """Pids of live processes whose environment holds this run's marker."""
        needle = f"MSLNET_SMOKE_MARKER={self.marker}".encode()
        found = []
        for entry in Path("/proc").iterdir():
            if not entry.name.isdigit() or int(entry.name) == os.getpid():
                continue
            with contextlib.suppress(OSError):
                if needle in (entry / "environ").read_bytes():
                    if "\nState:\tZ" not in (entry / "status").read_text():
                        found.append(int(entry.name))
        return found

    def stop(self, name: str, process: subprocess.Popen, timeout: float = 60.0) -> int:
        """SIGTERM, then SIGKILL after ``timeout``; returns the exit status."""
        if process.poll() is None:
            process.send_signal(signal.SIGTERM)
            try:
                process.wait(timeout)
            except subprocess.TimeoutExpired:
                say(f"{name} did not stop within {timeout:g} s after SIGTERM; killing it")
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(process.pid, signal.SIGKILL)
                process.wait(10)
        return process.returncode

    def stop_all(self) -> None:
        for name, process in reversed(self.started):
            self.stop(name, process)
        deadline = time.monotonic() + 20
        while self.marked() and time.monotonic() < deadline:
            time.sleep(0.3)
        for pid in self.marked():
            say(f"process {pid} outlived its parent; killing it")
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)


def run(argv: list[str] | str, what: str, log: Path, **options) -> None:
    """Run one install step to completion; its output goes to ``log``; fails loudly."""
    say(f"{what}: {argv if isinstance(argv, str) else shlex.join(argv)}")
    start = time.monotonic()
    with open(log, "ab") as output:
        output.write(f"\n$ {argv}\n".encode())
        output.flush()
        code = subprocess.call(
            argv, stdout=output, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, **options
        )
    if code != 0:
        raise SmokeFailure(f"{what} failed (exit {code}):\n{tail(log)}")
    say(f"{what}: done in {time.monotonic() - start:.0f} s")


# ------------------------------------------------------------------------------------------ HTTP


def http(method: str, url: str, body: bytes | None = None, headers=None, timeout: float = 10.0):
    """(status, headers, body) of one request; network errors raise OSError."""
    request = urllib.request.Request(url, data=body, method=method, headers=headers or {})
    try:
        with urllib.request.urlopen(request, timeout=timeout) as response:
            return response.status, response.headers, response.read()
    except urllib.error.HTTPError as error:
        return error.code, error.headers, error.read()


def wait_ready(base: str, alive, logs: list[Path]) -> float:
    """Poll ``/readyz`` until it answers 200; returns the seconds it took."""
    start = time.monotonic()
    last = "no answer"
    while time.monotonic() - start < READY_TIMEOUT:
        if (why := alive()) is not None:
            raise SmokeFailure(
                f"{why} before the service was ready:\n" + "\n".join(map(tail, logs))
            )
        try:
            status, _, body = http("GET", f"{base}/readyz", timeout=5)
            if status == 200:
                return time.monotonic() - start
            last = f"{status} {body[:300].decode(errors='replace')}"
        except OSError as error:
            last = str(error)
        time.sleep(0.5)
    raise SmokeFailure(
        f"/readyz not ready after {READY_TIMEOUT:g} s (last: {last}):\n"
        + "\n".join(map(tail, logs))
    )


def ply_table(data: bytes) -> tuple[int, list[tuple[str, str]], int]:
    """(vertex count, [(property, struct code)], byte offset of the body) of a binary LE PLY."""
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise SmokeFailure(f"not a PLY file: {data[:120]!r}")
    header = data[:end].decode("ascii").splitlines()
    if "format binary_little_endian 1.0" not in header:
        raise SmokeFailure("the PLY is not binary little-endian")
    count, properties, element = None, [], None
    for line in header:
        words = line.split()
        if words[:1] == ["element"]:
            element = words[1]
            if element == "vertex":
                count = int(words[2])
        elif words[:1] == ["property"] and element == "vertex":
            if words[1] == "list" or words[1] not in PLY_TYPES:
                raise SmokeFailure(f"unexpected vertex property: {line}")
            properties.append((words[2], PLY_TYPES[words[1]]))
    if count is None:
        raise SmokeFailure("the PLY has no vertex element")
    return count, properties, end + len(b"end_header\n")


def vertices(data: bytes) -> tuple[list[str], list[tuple]]:
    count, properties, offset = ply_table(data)
    layout = struct.Struct("<" + "".join(code for _, code in properties))
    if len(data) < offset + count * layout.size:
        raise SmokeFailure(f"the PLY holds fewer bytes than its {count} vertices need")
    rows = [layout.unpack_from(data, offset + i * layout.size) for i in range(count)]
    return [name for name, _ in properties], rows


def detect_part(base: str) -> None:
    """POST /v1/detect of examples/part.ply; the answer must label every point, in input order."""
    source = PART.read_bytes()
    boundary = uuid.uuid4().hex
    body = (
        (
            f'--{boundary}\r\nContent-Disposition: form-data; name="file"; filename="part.ply"\r\n'
            "Content-Type: application/octet-stream\r\n\r\n"
        ).encode()
        + source
        + f"\r\n--{boundary}--\r\n".encode()
    )
    start = time.monotonic()
    status, headers, answer = http(
        "POST",
        f"{base}/v1/detect",
        body,
        {"Content-Type": f"multipart/form-data; boundary={boundary}"},
        timeout=DETECT_TIMEOUT,
    )
    seconds = time.monotonic() - start
    if status != 200:
        raise SmokeFailure(f"POST /v1/detect answered {status}: {answer[:500]!r}")
    names_in, rows_in = vertices(source)
    names_out, rows_out = vertices(answer)
    for name in ("x", "y", "z", "nx", "ny", "nz", "sharp", "sharpness", "outlier"):
        if name not in names_out:
            raise SmokeFailure(f"the labeled PLY has no {name!r} property: {names_out}")
    if len(rows_out) != len(rows_in):
        raise SmokeFailure(f"{len(rows_in)} points sent, {len(rows_out)} answered")
    xyz_in = [names_in.index(axis) for axis in "xyz"]
    xyz_out = [names_out.index(axis) for axis in "xyz"]
    for i, (a, b) in enumerate(zip(rows_in, rows_out, strict=True)):
        if [a[j] for j in xyz_in] != [b[j] for j in xyz_out]:
            raise SmokeFailure(f"point {i} moved or is out of order: {a} -> {b}")
    sharp = names_out.index("sharp")
    sharpness = names_out.index("sharpness")
    if not all(row[sharp] in (0, 1) and 0.0 <= row[sharpness] <= 1.0 for row in rows_out):
        raise SmokeFailure("sharp must be 0/1 and sharpness within [0, 1]")
    n_sharp = sum(row[sharp] for row in rows_out)
    say(
        f"POST /v1/detect part.ply: 200 in {seconds:.1f} s, {len(rows_out)} of {len(rows_in)} "
        f"points labeled in input order, {n_sharp} sharp (job {headers.get('X-Mslnet-Job')})"
    )


def docs_assets(base: str) -> None:
    """``/docs`` and the Swagger UI files it names answer 200 from this install (package data)."""
    status, _, page = http("GET", f"{base}/docs")
    if status != 200:
        raise SmokeFailure(f"GET /docs answered {status}")
    urls = re.findall(r'(?:src|href)="([^"]+)"', page.decode())
    if not urls or not all(url.startswith("/static/") for url in urls):
        raise SmokeFailure(f"/docs names files outside /static: {urls}")
    for url in urls:
        status, _, _ = http("GET", f"{base}{url}")
        if status != 200:
            raise SmokeFailure(f"GET {url} (named by /docs) answered {status}")
    say(f"/docs: {len(urls)} Swagger UI files served from the install")


# ---------------------------------------------------------------------------------------- README


def readme_install_command() -> str:
    """The install command of the README's "Two commands" block (``pip install ... && mslnet serve``)."""
    text = (REPO / "README.md").read_text()
    found = re.search(r"^(pip install [^\n&]+?) && mslnet serve\s*$", text, re.MULTILINE)
    if found is None:
        raise SmokeFailure("README.md has no `pip install ... && mslnet serve` line")
    return found.group(1)


def clean_env(**changes: str) -> dict[str, str]:
    """The environment without the project's settings or an active virtual environment."""
    env = {
        k: v
        for k, v in os.environ.items()
        if not k.startswith(("MSLNET_", "PYTHON", "VIRTUAL_ENV", "CONDA"))
    }
    env.update(changes)
    return env


def smoke_readme(work: Path, processes: Processes) -> None:
    command = readme_install_command()
    venv = work / "venv"
    log = work / "install.log"
    run([sys.executable, "-m", "venv", str(venv)], "fresh venv", log)
    env = clean_env(
        PATH=f"{venv / 'bin'}:{os.environ.get('PATH', '')}",
        VIRTUAL_ENV=str(venv),
        MSLNET_DATA_DIR=str(work / "data"),
    )
    run(["bash", "-c", command], "README install", log, cwd=REPO, env=env)
    if shutil.which("redis-server", path=env["PATH"]) is None:
        raise SmokeFailure("redis-server is not on PATH")
    port = free_port()
    serve_log = work / "serve.log"
    serve = processes.start(
        "mslnet serve",
        [str(venv / "bin" / "mslnet"), "serve", "--port", str(port)],
        env,
        serve_log,
        cwd=work,
    )
    base = f"http://127.0.0.1:{port}"

    def alive():
        return None if serve.poll() is None else f"mslnet serve exited ({serve.returncode})"

    seconds = wait_ready(base, alive, [serve_log])
    say(f"mslnet serve: /readyz 200 after {seconds:.0f} s")
    if not any((work / "data" / "redis").iterdir()):
        raise SmokeFailure("mslnet serve did not start its own redis-server")
    detect_part(base)
    docs_assets(base)
    code = processes.stop("mslnet serve", serve)
    if code != 0:
        raise SmokeFailure(f"mslnet serve exited {code} on SIGTERM:\n{tail(serve_log)}")
    say(f"mslnet serve stopped cleanly:\n{tail(serve_log, 1200)}")


# ------------------------------------------------------------------------------------ Dockerfile


def dockerfile_instructions(path: Path) -> list[tuple[str, str]]:
    """(instruction, arguments) of a Dockerfile, continuation lines joined, comments dropped."""
    instructions, pending = [], ""
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if line.startswith("#") or (not line and not pending):
            continue  # Docker drops comment lines, also inside a continued instruction
        if line.endswith("\\"):
            pending += line[:-1] + " "
            continue
        line, pending = pending + line, ""
        keyword, _, arguments = line.partition(" ")
        instructions.append((keyword.upper(), arguments.strip()))
    return instructions


def docker_env(arguments: str) -> dict[str, str]:
    """``ENV a=1 b=2`` (or ``ENV a 1``) as a dict."""
    words = shlex.split(arguments)
    if words and "=" not in words[0]:
        return {words[0]: " ".join(words[1:])}
    return dict(word.split("=", 1) for word in words)


def compose_worker_command() -> list[str]:
    """The worker service's command in docker-compose.yml (a JSON-style list)."""
    text = (REPO / "docker-compose.yml").read_text()
    block = re.search(r"^  worker:\n(.*?)(?=^  \S|^\S|\Z)", text, re.MULTILINE | re.DOTALL)
    command = block and re.search(r"^\s+command:\s*(\[.*?\])", block.group(1), re.MULTILINE)
    if not command:
        raise SmokeFailure("docker-compose.yml: no command for the worker service")
    return json.loads(command.group(1))


def smoke_user(work: Path) -> tuple[dict, str]:
    """(``subprocess`` options that run a command as a non-root user, that user's home).

    As root, a system account ``mslnet-smoke`` (created when missing) with a fresh home under
    ``work``; as any other user, that user.
    """
    if os.geteuid() != 0:
        return {}, str(Path.home())
    try:
        pwd.getpwnam(SMOKE_USER)
    except KeyError:
        subprocess.run(
            ["useradd", "--system", "--no-create-home", "--shell", "/usr/sbin/nologin", SMOKE_USER],
            check=True,
        )
    home = work / "home"
    home.mkdir()
    # this machine's way to the package registries (indexes, local wheels) comes along, as a
    # build host's network does; nothing else of this user's set-up does
    for config in (Path.home() / ".config" / "pip" / "pip.conf", Path.home() / ".pip" / "pip.conf"):
        if config.is_file():
            target = home / config.relative_to(Path.home())
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(config, target)
    subprocess.run(["chown", "-R", f"{SMOKE_USER}:{SMOKE_USER}", str(work)], check=True)
    return {"user": SMOKE_USER, "group": SMOKE_USER, "extra_groups": []}, str(home)


def user_python(as_user: dict, cwd: Path) -> str:
    """A Python 3.11 (the image's) that the non-root user can run and make a venv with."""
    candidates = [sys.executable, "/usr/local/bin/python3.11", "/usr/bin/python3.11"]
    check = "import sys, ensurepip, venv; assert sys.version_info[:2] == (3, 11)"
    for python in candidates:
        try:
            probe = subprocess.run([python, "-c", check], capture_output=True, cwd=cwd, **as_user)
        except OSError:  # missing, or behind a directory the user may not enter
            continue
        if probe.returncode == 0:
            return python
    raise SmokeFailure(f"no Python 3.11 with venv that {SMOKE_USER} may run among {candidates}")


def own(as_user: dict, *paths: Path) -> None:
    """Give ``paths`` (recursively) to the non-root user, as Docker's COPY gives them to root."""
    if as_user:
        for path in paths:
            subprocess.run(["chown", "-R", f"{SMOKE_USER}:{SMOKE_USER}", str(path)], check=True)


def smoke_dockerfile(work: Path, processes: Processes) -> None:
    instructions = dockerfile_instructions(REPO / "Dockerfile")
    as_user, home = smoke_user(work)
    log = work / "build.log"
    app, volumes, venv = work / "app", work / "volumes", work / "venv"
    for folder in (app, volumes):
        folder.mkdir()
    own(as_user, app, volumes, log.parent)
    log.touch()
    own(as_user, log)
    python = user_python(as_user, work)
    run(
        [python, "-m", "venv", str(venv)],
        "fresh venv (standing in for the image's Python)",
        log,
        cwd=work,
        **as_user,
    )
    env = clean_env(
        PATH=f"{venv / 'bin'}:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin",
        VIRTUAL_ENV=str(venv),
        HOME=home,
        USER=as_user.get("user", os.environ.get("USER", "")),
        # PyTorch's CPU index is out of reach here: go on to the local wheel at once
        PIP_RETRIES="0",
    )
    workdir, cmd, steps = app, None, 0
    for keyword, arguments in instructions:
        if keyword == "ENV":
            env.update(docker_env(arguments))
        elif keyword == "WORKDIR":
            workdir = app / arguments.lstrip("/").removeprefix("app").lstrip("/")
            workdir.mkdir(parents=True, exist_ok=True)
            own(as_user, workdir)
        elif keyword == "COPY":
            *sources, target = shlex.split(arguments)
            destination = workdir / target
            for source in sources:
                origin = REPO / source
                into = destination / origin.name if target.endswith("/") else destination
                if origin.is_dir():
                    shutil.copytree(origin, into, ignore=shutil.ignore_patterns("__pycache__"))
                else:
                    into.parent.mkdir(parents=True, exist_ok=True)
                    shutil.copy2(origin, into)
            own(as_user, app)
        elif keyword == "VOLUME":
            for volume in json.loads(arguments) if arguments.startswith("[") else arguments.split():
                (volumes / volume.lstrip("/")).mkdir(parents=True, exist_ok=True)
            own(as_user, volumes)
        elif keyword == "RUN":
            if arguments.split()[0] in ("useradd", "adduser"):
                say(f"skipped (the image's account; {SMOKE_USER} stands in): {arguments}")
                continue
            steps += 1
            run(
                ["/bin/sh", "-c", arguments],
                f"Dockerfile RUN {steps}",
                log,
                cwd=workdir,
                env=env,
                **as_user,
            )
        elif keyword == "CMD":
            cmd = json.loads(arguments)
    if steps == 0 or cmd is None:
        raise SmokeFailure("the Dockerfile has no RUN step or no CMD in exec form")
    # what docker-compose.yml runs from the image, its data volume under the work directory
    data = volumes / env.get("MSLNET_DATA_DIR", "/data").lstrip("/")
    data.mkdir(parents=True, exist_ok=True)
    redis_dir = work / "redis"
    redis_dir.mkdir()
    own(as_user, volumes, redis_dir)
    redis_server = shutil.which("redis-server")
    if redis_server is None:
        raise SmokeFailure("redis-server is not on PATH")
    redis_port, api_port = free_port(), free_port()
    env.update(MSLNET_DATA_DIR=str(data), MSLNET_BROKER_URL=f"redis://127.0.0.1:{redis_port}/0")
    for option, value in (("--host", "127.0.0.1"), ("--port", str(api_port))):
        if option in cmd:
            cmd[cmd.index(option) + 1] = value
    worker_command = compose_worker_command()
    say(f"image commands as {as_user.get('user', 'this user')}: worker {worker_command}, CMD {cmd}")
    logs = {name: work / f"{name}.log" for name in ("redis-server", "worker", "API")}
    redis = processes.start(
        "redis-server",
        [redis_server, "--bind", "127.0.0.1", "--port", str(redis_port)]
        + ["--save", "", "--appendonly", "no", "--dir", str(redis_dir)],
        env,
        logs["redis-server"],
        **as_user,
    )
    worker = processes.start("worker", worker_command, env, logs["worker"], cwd=workdir, **as_user)
    api = processes.start("API", cmd, env, logs["API"], cwd=workdir, **as_user)

    def alive():
        for name, process in (("redis-server", redis), ("the worker", worker), ("the API", api)):
            if process.poll() is not None:
                return f"{name} exited ({process.returncode})"
        return None

    base = f"http://127.0.0.1:{api_port}"
    seconds = wait_ready(base, alive, list(logs.values()))
    say(f"image commands: /readyz 200 after {seconds:.0f} s")
    detect_part(base)
    docs_assets(base)
    for name, process in (("API", api), ("worker", worker), ("redis-server", redis)):
        code = processes.stop(name, process)
        if code not in (0, -signal.SIGTERM):  # uvicorn re-raises the SIGTERM it handled
            raise SmokeFailure(f"the {name} exited {code} on SIGTERM:\n{tail(logs[name])}")
    say("image commands stopped cleanly")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("mode", choices=("readme", "dockerfile"))
    parser.add_argument("--keep", action="store_true", help="keep the temporary directory")
    args = parser.parse_args(argv)
    work = Path(tempfile.mkdtemp(prefix=f"mslnet-smoke-{args.mode}-"))
    processes = Processes(uuid.uuid4().hex)
    start = time.monotonic()
    say(f"{args.mode}: working in {work}")
    try:
        (smoke_readme if args.mode == "readme" else smoke_dockerfile)(work, processes)
    except SmokeFailure as failure:
        print(f"smoke: FAILED ({args.mode}): {failure}", file=sys.stderr, flush=True)
        return 1
    finally:
        processes.stop_all()
        if args.keep:
            say(f"kept {work}")
        else:
            shutil.rmtree(work, ignore_errors=True)
    say(f"{args.mode}: passed in {time.monotonic() - start:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
