"""What both smoke recipes share to run things: install steps that fail loudly with their log's
tail, the processes they start (each marked in its environment, so ``Processes.stop_all`` also
finds what they started in turn), a free loopback port and an environment without the project's
settings. Standard library only.
"""

from __future__ import annotations

import contextlib
import os
import shlex
import signal
import socket
import subprocess
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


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


def clean_env(**changes: str) -> dict[str, str]:
    """The environment without the project's settings or an active virtual environment."""
    env = {
        k: v
        for k, v in os.environ.items()
        if not k.startswith(("MSLNET_", "PYTHON", "VIRTUAL_ENV", "CONDA"))
    }
    env.update(changes)
    return env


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
