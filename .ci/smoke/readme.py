"""The README recipe: a fresh virtual environment, the README's install command and nothing else
(no extras, so the test extras cannot hide a missing dependency), then ``mslnet serve`` with
redis-server on PATH, on a free loopback port. Standard library only.
"""

from __future__ import annotations

import os
import re
import shutil
import sys
from pathlib import Path

from smoke.common import REPO, Processes, SmokeFailure, clean_env, free_port, run, say, tail
from smoke.http_checks import detect_part, docs_assets, wait_ready


def readme_install_command() -> str:
    """The install command of the README's "Two commands" block (``pip install ... && mslnet serve``)."""
    text = (REPO / "README.md").read_text()
    found = re.search(r"^(pip install [^\n&]+?) && mslnet serve\s*$", text, re.MULTILINE)
    if found is None:
        raise SmokeFailure("README.md has no `pip install ... && mslnet serve` line")
    return found.group(1)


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
