"""Receive an upload: stream it to storage in chunks under a size cap, then validate the cloud.

Starlette does not cap request bodies, and ``UploadFile`` spools the whole body before a route
runs, so routes that take clouds read ``request.stream()`` themselves: a multipart body (field
``file``, other fields are parameters) or a raw body with a point-cloud content type.

Every read is bounded in time (the app's ``MSLNET_UPLOAD_IDLE_TIMEOUT`` between two chunks,
``MSLNET_UPLOAD_TIMEOUT`` for the whole body): a client that stalls mid-body (slowloris) is
answered 408 and its partial file deleted, instead of holding a connection and a file for ever.
One that disconnects mid-body gets 400 ``upload_aborted`` (never delivered: it is for the log
and the metrics, which would otherwise count the client's hang-up as the server's 500). A
multipart body that ends before its closing boundary is 400 ``bad_multipart``: the parser
takes one that just stops, and a text cloud cut there read as a smaller cloud, as if whole.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from pathlib import Path

from fastapi import Request
from python_multipart.multipart import MultipartParser, MultipartState, parse_options_header
from starlette.requests import ClientDisconnect

from mslcore import io
from mslcore.config import OUTPUT_MEDIA_TYPES
from mslcore.errors import ErrorCode
from service.errors import ApiCode, ApiError

#: the most bytes of the form's text fields, names and values, one field or all together: each
#: is held in memory until the body ends, so fields under ever new names must not grow for as
#: long as a client sends them
MAX_FIELD_BYTES = 64 * 1024
#: the query parameters an upload route reads for the upload itself, not the job's
UPLOAD_QUERY_KEYS = ("filename",)  # a raw body's name, whose extension tells its format
DRAIN_BYTES = 8 * 1024 * 1024  # read (and drop) this much past the cap so clients see the 413
# raw-body content types -> the file suffix that tells the reader the format ("" = sniff it)
RAW_TYPES = {
    "application/octet-stream": "",
    **{media: f".{fmt}" for fmt, media in OUTPUT_MEDIA_TYPES.items() if fmt in io.INPUT_FORMATS},
    "application/ply": ".ply",
    "model/ply": ".ply",
    "text/plain": "",
    "text/csv": ".csv",
    "application/x-xyz": ".xyz",
    "chemical/x-xyz": ".xyz",
    "application/x-npy": ".npy",
    "application/zip": ".npz",
    "model/obj": ".obj",
    "model/stl": ".stl",
    "application/x-off": ".off",
}


@dataclass
class Upload:
    path: Path
    filename: str
    suffix: str
    size: int
    fields: dict[str, str] = field(default_factory=dict)


class _TooLarge(Exception):
    pass


class _Timeouts:
    """The seconds an upload may go without a byte (``idle``) and take in all (``total``)."""

    def __init__(self, request: Request) -> None:
        settings = request.app.state.settings
        self.idle, self.total = settings.upload_idle_timeout, settings.upload_timeout
        self.deadline = time.monotonic() + self.total


def _timed_out(message: str) -> ApiError:
    # the body was not read to its end: the connection cannot carry another request
    return ApiError(ApiCode.UPLOAD_TIMEOUT, message, headers={"Connection": "close"})


async def _chunks(request: Request, timeouts: _Timeouts) -> AsyncIterator[bytes]:
    """``request.stream()``, each read bounded by the idle timeout and the upload's deadline."""
    stream = request.stream().__aiter__()
    while True:
        left = timeouts.deadline - time.monotonic()
        try:
            chunk = await asyncio.wait_for(stream.__anext__(), max(0.0, min(timeouts.idle, left)))
        except StopAsyncIteration:
            return
        except ClientDisconnect:  # the client's doing, not the server's: no 500, no traceback
            raise ApiError(
                ApiCode.UPLOAD_ABORTED,
                "the connection closed before the upload ended; the partial file was deleted: "
                "resend it",
                headers={"Connection": "close"},
            ) from None
        except asyncio.TimeoutError:  # TimeoutError from 3.11 on
            if left <= timeouts.idle:
                raise _timed_out(
                    f"the upload did not finish within {timeouts.total:g} s; resend it over a "
                    "faster link"
                ) from None
            raise _timed_out(
                f"no data arrived for {timeouts.idle:g} s; the upload was dropped: resend it"
            ) from None
        yield chunk


def _too_large(limit: int) -> ApiError:
    return ApiError(ErrorCode.TOO_LARGE, f"the upload exceeds the limit of {limit} bytes")


def _suffix_of(filename: str) -> str:
    suffix = Path(filename).suffix.lower()
    return suffix if suffix in io.EXTENSIONS else ""


class _MultipartSink:
    """Callbacks of the streaming multipart parser: the ``file`` part goes to disk, fields to memory."""

    def __init__(self, path: Path, limit: int) -> None:
        self.path, self.limit = path, limit
        self.file = None
        self.filename: str | None = None
        self.size = 0
        self.fields: dict[str, str] = {}
        self._header_field = b""
        self._header_value = b""
        self._headers: dict[bytes, bytes] = {}
        self._name: str | None = None
        self._value = bytearray()
        self._in_file = False
        self._in_other_file = False
        self._field_bytes = 0  # the names and values of the fields kept so far
        #: the field of a file part not named ``file`` (a client's misnamed upload), if any
        self.other_file: str | None = None

    def callbacks(self) -> dict:
        return {
            "on_part_begin": self.on_part_begin,
            "on_header_field": lambda d, s, e: setattr(
                self, "_header_field", self._header_field + d[s:e]
            ),
            "on_header_value": lambda d, s, e: setattr(
                self, "_header_value", self._header_value + d[s:e]
            ),
            "on_header_end": self.on_header_end,
            "on_headers_finished": self.on_headers_finished,
            "on_part_data": self.on_part_data,
            "on_part_end": self.on_part_end,
        }

    def on_part_begin(self) -> None:
        self._headers, self._name, self._value, self._in_file = {}, None, bytearray(), False
        self._in_other_file = False

    def on_header_end(self) -> None:
        self._headers[self._header_field.lower()] = self._header_value
        self._header_field, self._header_value = b"", b""

    def on_headers_finished(self) -> None:
        _, options = parse_options_header(self._headers.get(b"content-disposition", b""))
        self._name = options.get(b"name", b"").decode("utf-8", "replace")
        is_file = self._name == "file" or b"filename" in options
        if is_file and (self.file is not None or self.other_file is not None):
            raise ApiError(ApiCode.BAD_MULTIPART, "send one file per job (field 'file')")
        if is_file and self._name != "file":  # its bytes count against the upload's limit
            self.other_file, self._in_other_file = self._name, True
        elif self._name == "file":
            self.filename = options.get(b"filename", b"upload").decode("utf-8", "replace")
            self.file = open(self.path, "wb")  # noqa: SIM115 (closed in on_part_end / close)
            self._in_file = True

    def on_part_data(self, data: bytes, start: int, end: int) -> None:
        if self._in_file or self._in_other_file:
            self.size += end - start
            if self.size > self.limit:
                raise _TooLarge()
            if self._in_file:
                self.file.write(data[start:end])
        else:
            self._value += data[start:end]
            if len(self._value) > MAX_FIELD_BYTES:
                raise ApiError(ErrorCode.TOO_LARGE, f"form field {self._name!r} is too long")
            self._check_fields_size()

    def _check_fields_size(self) -> None:
        """Refuse the form once its fields, names and values, pass ``MAX_FIELD_BYTES`` together."""
        name = len((self._name or "").encode())
        if self._field_bytes + name + len(self._value) > MAX_FIELD_BYTES:
            raise ApiError(
                ErrorCode.TOO_LARGE,
                f"the form's fields together exceed {MAX_FIELD_BYTES} bytes; send only the "
                "parameters /docs lists, each once",
            )

    def on_part_end(self) -> None:
        if self._in_file:
            self.file.close()
            self._in_file = False
        elif self._in_other_file:
            self._in_other_file = False
        elif self._name:
            if self._name in self.fields:  # which of two values was meant cannot be told
                raise ApiError(
                    ApiCode.INVALID_PARAMETER,
                    f"form field {self._name!r} is given more than once; send it once",
                )
            self._check_fields_size()  # a field of a long name and no value counts too
            self._field_bytes += len(self._name.encode()) + len(self._value)
            self.fields[self._name] = self._value.decode("utf-8", "replace")

    def close(self) -> None:
        if self.file is not None and not self.file.closed:
            self.file.close()


async def _drain(request: Request, timeouts: _Timeouts) -> None:
    drained = 0
    with contextlib.suppress(Exception):
        async for chunk in _chunks(request, timeouts):
            drained += len(chunk)
            if drained > DRAIN_BYTES:
                break


async def receive_upload(request: Request, path: Path, limit: int) -> Upload:
    """Stream the request body's cloud to ``path`` (at most ``limit`` bytes); raises ApiError."""
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit + MAX_FIELD_BYTES:
        raise _too_large(limit)
    encoding = request.headers.get("content-encoding", "identity").strip().lower()
    if encoding not in ("", "identity"):  # its bytes are not the file's (RFC 9110: 415)
        raise ApiError(
            ApiCode.UNSUPPORTED_MEDIA_TYPE,
            f"Content-Encoding {encoding!r} is not taken: send the file's own bytes (a LAZ "
            "file is LAS compressed, if size matters)",
            # the codings it takes (RFC 7694): a client that compressed the body sends it again
            # as it is, where without this header it cannot tell the coding from the type
            headers={"Accept-Encoding": "identity"},
        )
    content_type, options = parse_options_header(request.headers.get("content-type", ""))
    content_type = content_type.decode("latin-1").lower()
    timeouts = _Timeouts(request)
    try:
        if content_type == "multipart/form-data":
            upload = await _receive_multipart(
                request, path, limit, options.get(b"boundary"), timeouts
            )
        elif content_type in RAW_TYPES:
            upload = await _receive_raw(request, path, limit, content_type, timeouts)
        else:
            shown = content_type or "none"
            raise ApiError(
                ApiCode.UNSUPPORTED_MEDIA_TYPE,
                f"content type {shown!r} is not a point cloud: send multipart/form-data with a "
                f"'file' field, or a raw body as one of {', '.join(sorted(RAW_TYPES))}",
            )
    except _TooLarge:
        path.unlink(missing_ok=True)
        await _drain(request, timeouts)
        raise _too_large(limit) from None
    except BaseException:
        path.unlink(missing_ok=True)
        raise
    if upload.size == 0:
        path.unlink(missing_ok=True)
        raise ApiError(ApiCode.EMPTY_BODY, "the upload is empty: send a point-cloud file")
    return upload


async def _receive_raw(
    request: Request, path: Path, limit: int, content_type: str, timeouts: _Timeouts
) -> Upload:
    filename = request.query_params.get("filename") or "upload"
    suffix = _suffix_of(filename) or RAW_TYPES[content_type]
    size = 0
    with open(path, "wb") as handle:
        async for chunk in _chunks(request, timeouts):
            size += len(chunk)
            if size > limit:
                raise _TooLarge()
            handle.write(chunk)
    return Upload(path, filename, suffix, size)


async def _receive_multipart(
    request: Request, path: Path, limit: int, boundary: bytes | None, timeouts: _Timeouts
) -> Upload:
    if not boundary:
        raise ApiError(ApiCode.BAD_MULTIPART, "multipart/form-data without a boundary")
    sink = _MultipartSink(path, limit)
    try:
        parser = MultipartParser(boundary, sink.callbacks())  # refuses a boundary over 256 bytes
        async for chunk in _chunks(request, timeouts):
            parser.write(chunk)
        parser.finalize()
        if parser.state != MultipartState.END:  # the parser takes a body that just stops
            raise ApiError(
                ApiCode.BAD_MULTIPART,
                f"the multipart body ends before its closing boundary "
                f"(--{boundary.decode('latin-1')}--): it was cut short; resend it whole",
            )
    except (ApiError, _TooLarge):
        raise
    except Exception as exc:  # the parser's own errors: a malformed body, a boundary it refuses
        raise ApiError(ApiCode.BAD_MULTIPART, f"malformed multipart body: {exc}") from exc
    finally:
        sink.close()
    if sink.file is None:
        if sink.other_file is not None:
            raise ApiError(
                ApiCode.MISSING_FILE,
                f"the multipart body has no 'file' field (its file came as field "
                f"{sink.other_file!r}; send it as 'file')",
            )
        if sink.fields or os.path.exists(path):
            raise ApiError(ApiCode.MISSING_FILE, "the multipart body has no 'file' field")
        raise ApiError(ApiCode.EMPTY_BODY, "the upload is empty: send a point-cloud file")
    return Upload(
        path, sink.filename or "upload", _suffix_of(sink.filename or ""), sink.size, sink.fields
    )
