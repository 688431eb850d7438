"""``mslnet submit``: clouds sent to an mslnet server as jobs, followed to their end, their
results written here: one command where a scanning pipeline would loop over curl.

Each file goes up as ``POST /v1/jobs`` under an Idempotency-Key of its own, so that a retry (a
connection dropped, a server busy: 429 or 503 after its Retry-After, a 502/504 of a proxy)
names the same job, never a second one. The job is polled (``If-None-Match``: a 304 while it
is unchanged) with its stage and tiles on the progress bar; its result, and with ``--curves``
its curves, are downloaded whole or not at all (``io.write_atomically``; a download cut short
goes on from where it stopped, by ``Range``). Outputs are named as ``mslnet detect`` names them.

Exit status as ``mslnet detect``'s: 0 every file done, 2 one the server refused or whose job
failed on its data (the server's one-line reason), 1 a job that failed otherwise or a server
that could not be reached; the job of a file whose wait was interrupted goes on on the server.
"""

from __future__ import annotations

import argparse
import os
import time
import uuid
from pathlib import Path
from typing import TYPE_CHECKING

from mslcore.cli.common import EXIT_BAD_INPUT, EXIT_FAILED, EXIT_OK, fail
from mslcore.cli.detect import add_outputs, output_path, output_refusal
from mslcore.curves_io import CURVE_FORMATS
from mslcore.errors import ErrorCode
from service.commands import within
from worker.states import TERMINAL_STATES, JobState

if TYPE_CHECKING:
    import httpx  # imported when a command runs: every mslnet command loads this module

__all__ = ["register", "submit"]

#: answers worth the same request again, after the server's Retry-After (else a backoff)
RETRIED_STATUSES = frozenset({429, 502, 503, 504})
BACKOFF_MAX = 30.0  # seconds between two tries at most
POLL_INTERVAL = 1.0  # seconds between two looks at a running job
#: the failure codes a job's data caused (exit 2, as ``mslnet detect`` on the same file)
INPUT_CODES = frozenset(code.value for code in ErrorCode)


class Refused(Exception):
    """The server's answer that ends one file: its one line, and the exit status it makes."""

    def __init__(self, message: str, status: int) -> None:
        super().__init__(message)
        self.status = status


def _reason(response: httpx.Response) -> str:
    """A refusal's one line: the problem document's detail and code, else the status."""
    try:
        problem = response.json()
        reason = f"{problem['detail']} ({problem['code']}, HTTP {response.status_code})"
    except (ValueError, KeyError, TypeError):
        reason = f"HTTP {response.status_code} {response.reason_phrase}"
    if response.status_code in (401, 403):
        reason += "; give the server's key with --api-key or MSLNET_API_KEY"
    return reason


def _wait_before(attempt: int, response: httpx.Response | None) -> float:
    """Seconds before try ``attempt`` + 1: the answer's Retry-After, else 1, 2, 4, ... s."""
    if response is not None:
        try:
            return min(max(float(response.headers.get("retry-after", "")), 0.0), BACKOFF_MAX)
        except ValueError:
            pass
    return min(2.0**attempt, BACKOFF_MAX)


class _Session:
    """One server, its key and the retry policy; ``request`` answers the first answer that is not
    worth a retry, or raises ``Refused`` once ``retries`` are spent."""

    def __init__(self, server: str, api_key: str | None, retries: int) -> None:
        import httpx

        headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        timeout = httpx.Timeout(60.0, connect=10.0)
        self.http = httpx.Client(base_url=server, headers=headers, timeout=timeout)
        self.server, self.retries = server, retries
        self.reached = False  # a server that never answered is not there: no retries for it

    def request(self, method: str, path: str, *, rewind=None, **options) -> httpx.Response:
        import httpx

        for attempt in range(self.retries + 1):
            if rewind is not None:
                rewind()
            response = None
            try:
                response = self.http.request(method, path, **options)
                self.reached = True
                if response.status_code not in RETRIED_STATUSES:
                    return response
                why = _reason(response)
            except httpx.ConnectError as exc:
                if not self.reached:
                    raise Refused(
                        f"cannot reach {self.server} ({exc}): is mslnet serve running there? "
                        "(--server, MSLNET_SERVER)",
                        EXIT_FAILED,
                    ) from None
                why = f"ConnectError: {exc}"
            except httpx.TransportError as exc:
                why = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
            if attempt == self.retries:
                raise Refused(
                    f"{self.server}: {why}; gave up after {attempt + 1} tries", EXIT_FAILED
                )
            time.sleep(_wait_before(attempt, response))
        raise AssertionError("unreachable")

    def checked(self, method: str, path: str, *, refused=EXIT_BAD_INPUT, **options):
        """``request``, an answer of 400 or more raised as ``Refused``: exit ``refused`` for a
        4xx, 1 for the server's fault."""
        response = self.request(method, path, **options)
        if response.status_code >= 400:
            status = refused if response.status_code < 500 else EXIT_FAILED
            raise Refused(_reason(response), status)
        return response


class _Counted:
    """A file read by the upload, each read counted on ``bar``."""

    def __init__(self, stream, bar) -> None:
        self.stream, self.bar = stream, bar

    def read(self, size: int = -1) -> bytes:
        data = self.stream.read(size)
        self.bar.update(len(data))
        return data

    def rewind(self) -> None:
        self.stream.seek(0)
        self.bar.reset()

    def fileno(self) -> int:  # httpx sizes a file upload by its descriptor
        return self.stream.fileno()


def _bar(total: float | None, description: str, unit: str, quiet: bool):
    from tqdm import tqdm

    scale = unit == "B"
    return tqdm(  # disable=None: drawn on a terminal only, not into a log
        total=total,
        desc=description,
        unit=unit,
        unit_scale=scale,
        disable=True if quiet else None,
        leave=False,
    )


def _upload(session: _Session, source: Path, fields: dict, quiet: bool) -> dict:
    key = uuid.uuid4().hex  # one job whatever the retries
    with (
        open(source, "rb") as stream,
        _bar(os.fstat(stream.fileno()).st_size, "upload", "B", quiet) as bar,
    ):
        counted = _Counted(stream, bar)
        response = session.checked(
            "POST",
            "/v1/jobs",
            files={"file": (source.name, counted)},
            data=fields,
            headers={"Idempotency-Key": key},
            rewind=counted.rewind,
        )
    return response.json()


def _follow(session: _Session, job: dict, quiet: bool) -> dict:
    """The job's record once it has ended, its progress on a bar meanwhile."""
    etag = None
    with _bar(100, "queued", "%", quiet) as bar:
        while job["state"] not in TERMINAL_STATES:
            time.sleep(POLL_INTERVAL)
            headers = {"If-None-Match": etag} if etag else {}
            path = f"/v1/jobs/{job['id']}"  # deleted or expired meanwhile: the job's end
            response = session.checked("GET", path, headers=headers, refused=EXIT_FAILED)
            if response.status_code == 304:
                continue
            job, etag = response.json(), response.headers.get("etag")
            tiles = job.get("tiles")
            stage = job.get("stage") or job["state"]
            if tiles and stage == "tiles":
                stage = f"tiles {tiles['done']} of {tiles['total']}"
            bar.set_description(stage, refresh=False)
            bar.update(round(100 * job["progress"]) - bar.n)
    return job


def _download(session: _Session, path: str, target: Path, quiet: bool) -> None:
    """``path``'s body into ``target``, whole or not at all; a cut goes on by ``Range``."""
    import httpx

    from mslcore import io

    def write(stream) -> None:
        got, version = 0, None
        with _bar(None, target.name, "B", quiet) as bar:
            for attempt in range(session.retries + 1):
                headers = {"Accept-Encoding": "identity"}  # Range counts the file's bytes
                if got and version:
                    # the rest of the version begun, or (If-Range) the whole of another one
                    headers.update({"Range": f"bytes={got}-", "If-Range": version})
                try:
                    with session.http.stream("GET", path, headers=headers) as response:
                        if response.status_code >= 400:
                            response.read()
                            raise Refused(_reason(response), EXIT_FAILED)
                        if response.status_code != 206:  # the whole body, from its start
                            stream.seek(0)
                            stream.truncate()
                            got = 0
                            version = response.headers.get("etag")
                            bar.reset(total=int(response.headers.get("content-length", 0)) or None)
                        for chunk in response.iter_bytes():  # as they come
                            stream.write(chunk)
                            got += len(chunk)
                            bar.update(len(chunk))
                        return
                except httpx.TransportError as exc:
                    if attempt == session.retries:
                        raise Refused(
                            f"{session.server}: {exc}; gave up after {attempt + 1} tries",
                            EXIT_FAILED,
                        ) from None
                    time.sleep(_wait_before(attempt, None))

    io.write_atomically(target, write)


def submit(args) -> int:
    """Run ``mslnet submit`` (its parsed ``args``); returns the exit status."""
    from mslcore import io

    if refusal := output_refusal(args):
        return fail(refusal, EXIT_BAD_INPUT)
    session = _Session(args.server, args.api_key, args.retries)
    status = EXIT_OK
    for source in args.inputs:
        target = output_path(args, source)
        try:
            if not source.is_file():
                raise Refused("no such file", EXIT_BAD_INPUT)
            fmt = args.format or io.output_format_for(target)
            fields = dict(args.set or [])
            if fmt in io.LAS_FORMATS:
                fields["output_format"] = fmt  # a job writes LAS/LAZ only when asked
            if args.curves:
                fields["curves"] = "true"
            job = _upload(session, source, fields, args.quiet)
            try:
                job = _follow(session, job, args.quiet)
            except KeyboardInterrupt:
                where = f"{session.server}/v1/jobs/{job['id']}"
                return fail(f"{source}: interrupted; its job goes on on the server: {where}", 130)
            if job["state"] != JobState.SUCCEEDED:
                error = job.get("error") or {}
                code = error.get("code", job["state"])
                raise Refused(
                    f"job {job['id']} {job['state']}: {error.get('message', '')} ({code})",
                    EXIT_BAD_INPUT if code in INPUT_CODES else EXIT_FAILED,
                )
            _download(session, f"/v1/jobs/{job['id']}/result?format={fmt}", target, args.quiet)
            written = [target]
            if args.curves:
                from mslcore.curves_io import curves_path

                beside = curves_path(target, args.curves)
                _download(
                    session, f"/v1/jobs/{job['id']}/curves?format={args.curves}", beside, args.quiet
                )
                written.append(beside)
            if not args.quiet:
                sharp = f"{job['n_sharp']:,} of {job['n_points']:,} points sharp"
                print(f"{source}: {sharp} (job {job['id']}) -> {', '.join(map(str, written))}")
        except Refused as refused:
            fail(f"{source}: {refused}", refused.status)
            status = max(status, refused.status)
        except (OSError, ValueError) as exc:  # an unwritable target, an unknown -o extension
            fail(f"{source}: {exc}", EXIT_BAD_INPUT)
            status = max(status, EXIT_BAD_INPUT)
    return status


def _server(text: str) -> str:
    """argparse ``type``: the server's http(s) URL, without a trailing slash."""
    if not text.startswith(("http://", "https://")):
        raise argparse.ArgumentTypeError(f"expected an http:// or https:// URL, got {text!r}")
    return text.rstrip("/")


def _field(text: str) -> tuple[str, str]:
    name, equals, value = text.partition("=")
    if not equals or not name:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE (a job parameter), got {text!r}")
    return name, value


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "submit",
        help="send clouds to an mslnet server as jobs and fetch their results",
        description="Upload each input to an mslnet server as a job (retried under one "
        "Idempotency-Key: never two jobs), follow it to its end and write its result as mslnet "
        "detect would. The server: --server or MSLNET_SERVER; its key: --api-key or "
        "MSLNET_API_KEY.",
    )
    add_outputs(parser)
    parser.add_argument(
        "--curves",
        choices=CURVE_FORMATS,
        help="also trace the curves on the server and write them beside each output",
    )
    parser.add_argument(
        "--set",
        action="append",
        type=_field,
        metavar="NAME=VALUE",
        help="a job parameter (threshold=0.6, band=thin, ...: the API's /docs lists them)",
    )
    parser.add_argument(
        "--server",
        type=_server,
        default=os.environ.get("MSLNET_SERVER", "http://127.0.0.1:8000"),
        help="the server's URL (default: MSLNET_SERVER, else http://127.0.0.1:8000)",
    )
    parser.add_argument(
        "--api-key", default=os.environ.get("MSLNET_API_KEY"), help="default: MSLNET_API_KEY"
    )
    parser.add_argument(
        "--retries",
        type=within(0, 100, "a count"),
        default=5,
        help="tries again after a dropped connection or a busy server (default 5)",
    )
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress bars or summary")
    parser.set_defaults(func=submit)
