"""A job's file as the answer to a download, from either store, with one set of HTTP rules:
``ETag`` and ``Last-Modified``, 304 to a client whose copy is current, ``Range`` (206 with
``Content-Range``; several ranges as ``multipart/byteranges``), ``If-Range``, and a Range it
cannot serve as a problem document (400, 416).

A local file is Starlette's ``FileResponse``; a blob of the object store is answered by the
same class's Range rules (``FileResponse._parse_range_header``, the parser the local files go
through, so both stores read a Range alike), its bytes read from the store by ranged GETs and
streamed, never held whole."""

from __future__ import annotations

import contextlib
import os
import secrets
from collections.abc import AsyncIterator
from email.utils import formatdate, parsedate_to_datetime
from pathlib import Path

import anyio
from fastapi import Response
from fastapi.responses import FileResponse, PlainTextResponse, StreamingResponse
from starlette.concurrency import iterate_in_threadpool, run_in_threadpool
from starlette.datastructures import Headers
from starlette.responses import MalformedRangeHeader, RangeNotSatisfiable

from service.errors import ApiError, ProblemFileResponse, RangeProblems
from service.jobs import JobFile
from worker.blobs import BlobFile, BlobNotFound, content_disposition
from worker.storage import Storage


def none_match(if_none_match: str | None, etag: str) -> bool:
    """Whether ``If-None-Match`` lists ``etag`` (weak comparison, RFC 9110) or is ``*``."""
    tags = [t.strip().removeprefix("W/") for t in (if_none_match or "").split(",")]
    return "*" in tags or etag in tags


def not_modified(request: Headers, etag: str, last_modified: str) -> bool:
    """Whether a GET with ``request``'s headers is answered 304 (RFC 9110, 13.2.2): its
    ``If-None-Match`` lists ``etag``, or, without one, its ``If-Modified-Since`` is no earlier
    than ``last_modified``. A date that cannot be read is no condition."""
    if (if_none_match := request.get("if-none-match")) is not None:
        return none_match(if_none_match, etag)
    try:
        since = parsedate_to_datetime(request.get("if-modified-since", ""))
        return parsedate_to_datetime(last_modified) <= since
    except (TypeError, ValueError):  # absent, malformed, or a date without a zone
        return False


def download(storage: Storage, file: JobFile, headers: dict | None = None):
    """A job's file as the answer: a local file, or the object store's bytes streamed through.

    A file deleted after the route's checks found it (a DELETE, the expiry sweep) is answered
    as the gone job it now is (``JobFile.gone``, 410), not with a 500. Either says its
    ``Content-Length`` (a HEAD too): a client can show how much is left and tell a download
    cut short from a whole one.
    """
    try:
        source = storage.download(file.key)
    except BlobNotFound:
        raise file.gone() from None
    # the name as ASCII ``filename`` and UTF-8 ``filename*`` (RFC 6266, 4.3), as a presigned URL
    # names it: Starlette's named a file of a non-ASCII name by ``filename*`` alone, which
    # ``curl -OJ`` does not read (it saved ``result``)
    headers = {"Content-Disposition": content_disposition(file.filename), **(headers or {})}
    if isinstance(source, Path):
        if storage.size(file.key) is None:
            raise file.gone()
        return _JobFileResponse(source, file.gone(), media_type=file.media_type, headers=headers)
    return _StoredFileResponse(source, file.gone(), media_type=file.media_type, headers=headers)


async def _answered_unchanged(response: Response, scope, receive, send) -> bool:
    """Answer 304 with no body where a GET's copy is current (``not_modified``: its
    ``If-None-Match`` names the file's ETag, or its ``If-Modified-Since`` the file's date);
    whether it did. Starlette's ``FileResponse`` sent the whole file again whatever the request
    said, though it answers the ETag and Last-Modified that a cache or a client checks with."""
    etag, modified = response.headers.get("etag"), response.headers.get("last-modified")
    read = scope["method"] in ("GET", "HEAD")  # not POST /v1/detect's answer
    if not (read and etag and modified and not_modified(Headers(scope=scope), etag, modified)):
        return False
    # what a 200 would carry of the headers a 304 must repeat (RFC 9110, 15.4.5)
    kept = {k: v for k, v in response.headers.items() if k in ("etag", "last-modified", "vary")}
    await Response(status_code=304, headers=kept)(scope, receive, send)
    return True


class _JobFileResponse(ProblemFileResponse):
    """A ``FileResponse`` of a job's file that answers ``gone`` (the app's handler renders it)
    when the file is no longer there as it is opened, before any byte is sent; Starlette's own
    raises ``RuntimeError`` there, a 500. Once open, the file is read whole whatever happens to
    its path. A Range it cannot serve is answered as a problem document, as every error is."""

    def __init__(self, path: Path, gone: ApiError, **options) -> None:
        super().__init__(path, **options)
        self.gone = gone

    async def __call__(self, scope, receive, send) -> None:
        with contextlib.suppress(OSError):  # a vanished file: answered below as ``gone``
            self.stat_result = await anyio.to_thread.run_sync(os.stat, self.path)
            self.set_stat_headers(self.stat_result)
        if await _answered_unchanged(self, scope, receive, send):
            return
        started = False

        async def sending(message) -> None:
            nonlocal started
            started = True
            await send(message)

        try:
            await super().__call__(scope, receive, sending)
        except RuntimeError:
            if started or Path(self.path).is_file():
                raise
            raise self.gone from None


class _StoredFileResponse(FileResponse):
    """A blob of the object store answered as ``_JobFileResponse`` answers a local file: the
    store's ETag and date, 304, Range and If-Range by ``FileResponse``'s own rules, one ranged
    GET of the store for each range sent. A blob gone before its first byte is ``gone``."""

    def __init__(self, source: BlobFile, gone: ApiError, **options) -> None:
        super().__init__(source.key, **options)  # the path is never opened
        self.source, self.gone = source, gone
        self.headers["etag"] = source.info.etag
        self.headers["last-modified"] = formatdate(source.info.modified, usegmt=True)
        self.headers["content-length"] = str(source.info.size)

    async def __call__(self, scope, receive, send) -> None:
        if not await _answered_unchanged(self, scope, receive, send):
            await RangeProblems(self._answer)(scope, receive, send)

    def _spans(self, scope) -> list[tuple[int, int]] | None:
        """The ``[start, stop)`` spans a GET asks for by Range; None for the whole blob (no
        Range, another method, or an ``If-Range`` that names another version)."""
        asked = Headers(scope=scope)
        http_range, if_range = asked.get("range"), asked.get("if-range")
        if http_range is None or scope["method"] not in ("GET", "HEAD"):
            return None
        if if_range is not None and not self._should_use_range(if_range):
            return None
        return self._parse_range_header(http_range, self.source.info.size) or None

    async def _answer(self, scope, receive, send) -> None:
        size = self.source.info.size
        try:
            spans = self._spans(scope)
        except MalformedRangeHeader as exc:  # RangeProblems renders both as problems
            return await PlainTextResponse(exc.content, status_code=400)(scope, receive, send)
        except RangeNotSatisfiable:
            refused = PlainTextResponse(
                status_code=416, headers={"Content-Range": f"bytes */{size}"}
            )
            return await refused(scope, receive, send)
        headers = dict(self.headers)
        if spans is None:
            status, body = 200, self._pieces([(0, size)])
        elif len(spans) == 1:
            (start, stop) = spans[0]
            headers["content-range"] = f"bytes {start}-{stop - 1}/{size}"
            headers["content-length"] = str(stop - start)
            status, body = 206, self._pieces(spans)
        else:
            boundary = secrets.token_hex(13)
            length, part_head = self.generate_multipart(
                spans, boundary, size, self.headers["content-type"]
            )
            headers["content-type"] = f"multipart/byteranges; boundary={boundary}"
            headers["content-length"] = str(length)
            status, body = 206, self._pieces(spans, boundary, part_head)
        try:  # the first GET before any byte is sent: a blob gone now is ``gone``, not a 500
            first = await anext(body)
        except StopAsyncIteration:
            first = b""
        except BlobNotFound:
            raise self.gone from None

        async def rest() -> AsyncIterator[bytes]:
            try:
                yield first
                async for piece in body:
                    yield piece
            finally:  # a client gone mid-way: the store's stream closed now, not when collected
                await body.aclose()

        await StreamingResponse(rest(), status_code=status, headers=headers)(scope, receive, send)

    async def _pieces(self, spans, boundary=None, part_head=None) -> AsyncIterator[bytes]:
        """The bytes of ``spans``, each read from the store by its own ranged GET; with a
        ``boundary``, as the parts of a ``multipart/byteranges`` body."""
        for start, stop in spans:
            whole = (start, stop) == (0, self.source.info.size)  # a plain GET: no Range
            span = () if whole else (start, stop)
            reader = await run_in_threadpool(self.source.read, *span)  # before a part's head
            with contextlib.closing(reader):
                if boundary is not None:
                    yield part_head(start, stop)
                async for piece in iterate_in_threadpool(reader):
                    yield piece
            if boundary is not None:
                yield b"\r\n"
        if boundary is not None:
            yield f"--{boundary}--".encode("latin-1")
