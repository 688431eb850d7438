"""The Dockerfile recipe, without a container engine: its ENV, its COPY sources in a fresh work
directory, each of its RUN commands in a fresh virtual environment (standing in for the image's
Python) as a non-root user, then what docker-compose.yml runs from the image, as that user: a
redis-server, the worker command and the image's CMD (bound to loopback). Standard library only.
"""

from __future__ import annotations

import json
import os
import pwd
import re
import shlex
import shutil
import signal
import subprocess
import sys
from pathlib import Path

from smoke.common import REPO, Processes, SmokeFailure, clean_env, free_port, run, say, tail
from smoke.http_checks import detect_part, docs_assets, wait_ready

SMOKE_USER = "mslnet-smoke"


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
