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

This is the entry point ``.ci/run`` calls; the shared parts and the two recipes are in
``.ci/smoke/`` (``common``, ``http_checks``, ``readme``, ``dockerfile``).
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
import uuid
from pathlib import Path

from smoke.common import Processes, SmokeFailure, say
from smoke.dockerfile import smoke_dockerfile
from smoke.readme import smoke_readme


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
