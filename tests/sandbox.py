"""Run ``io.read_cloud`` / ``io.inspect_cloud`` on hostile files in a child process, measured.

The child (``python -m tests.sandbox``) imports the readers once, then caps its address space
(``RLIMIT_AS``: what it holds after the imports plus ``HEADROOM``) so a reader that believes a
header cannot take the machine down, and answers one JSON line per request: the outcome, the
seconds it took and how far its peak resident memory rose (``VmHWM``, reset before each call
through ``/proc/self/clear_refs``). The parent side (``Sandbox``) gives each call a deadline and
replaces a child that missed it, so a reader that hangs fails a test instead of the suite.
"""

from __future__ import annotations

import json
import resource
import select
import subprocess
import sys
import time
from pathlib import Path

HEADROOM = 1 << 30  # bytes of address space the child may add to what its imports took
REPO = Path(__file__).resolve().parents[1]
# the fallback message read_cloud gives when an allocation fails: a header check came too late
MEMORY_ERROR_TEXT = "too large to read into memory"


def _status(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) * 1024
    return 0


def serve() -> None:  # the child
    from mslcore import io
    from mslcore.errors import InputError

    limit = _status("VmSize") + HEADROOM
    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    print("ready", flush=True)
    for line in sys.stdin:
        request = json.loads(line)
        Path("/proc/self/clear_refs").write_text("5")  # peak RSS := current RSS
        before = _status("VmRSS")
        start = time.perf_counter()
        answer: dict = {"outcome": "ok"}
        try:
            if request["mode"] == "inspect":
                info = io.inspect_cloud(request["path"])
                answer["n_points"] = info.n_points
            else:
                answer["n_points"] = io.read_cloud(request["path"]).n_points
        except InputError as error:
            answer = {"outcome": "input_error", "code": error.code, "message": str(error)}
        except BaseException as error:  # anything else is a bug the test reports
            answer = {"outcome": "crash", "message": f"{type(error).__name__}: {error}"[:500]}
        answer["seconds"] = time.perf_counter() - start
        answer["peak_growth"] = max(0, _status("VmHWM") - before)
        print(json.dumps(answer), flush=True)


class Sandbox:
    """The parent's handle: ``call(path, mode)`` -> the child's answer, or ``{"outcome": "hung"}``."""

    def __init__(self) -> None:
        self.process: subprocess.Popen | None = None

    def start(self) -> None:
        self.process = subprocess.Popen(
            [sys.executable, "-m", "tests.sandbox"],
            cwd=REPO,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        assert self.process.stdout.readline().strip() == "ready"

    def call(self, path, mode: str = "read", timeout: float = 10.0) -> dict:
        if self.process is None or self.process.poll() is not None:
            self.start()
        self.process.stdin.write(json.dumps({"path": str(path), "mode": mode}) + "\n")
        self.process.stdin.flush()
        ready, _, _ = select.select([self.process.stdout], [], [], timeout)
        if not ready:
            self.stop()
            return {"outcome": "hung", "seconds": timeout}
        line = self.process.stdout.readline()
        if not line:  # the child died (a native abort, the address-space cap)
            code = self.process.wait(5)
            self.process = None
            return {"outcome": "died", "message": f"exit status {code}"}
        return json.loads(line)

    def stop(self) -> None:
        if self.process is not None:
            self.process.kill()
            self.process.wait(5)
            self.process = None


if __name__ == "__main__":
    serve()
