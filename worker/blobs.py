"""Where the files of jobs live: a local directory or an S3-compatible object store.

A job's files (the uploaded cloud, its results, a tiled job's work files) are stored wherever
``MSLNET_STORAGE_URL`` says: a local directory (the default, the layout of one host) or
``s3://bucket/prefix`` on any S3-compatible store (AWS S3, MinIO, ...), so that workers on other
machines, which share nothing with the API but the queue and the store, can read an upload and
write a result. The small mutable state of jobs (records, locks, counters) does not live here: an
object store has no atomic read-modify-write, so that state stays in Redis / the job records.

Files are addressed by keys, ``/``-separated relative names such as ``jobs/<id>/input.ply``. A key
is validated before use (no empty parts, no ``.`` or ``..``, no leading ``/``), so that no key can
escape the root directory or the bucket prefix. Big files are moved in a streamed way: nothing
reads a whole file into memory.

For S3 the endpoint, credentials and region come from the standard ``AWS_ENDPOINT_URL``,
``AWS_ACCESS_KEY_ID``, ``AWS_SECRET_ACCESS_KEY`` and ``AWS_REGION`` variables (or any other source
boto3 knows, such as a profile or an instance role). Every failure of the store (no such bucket,
bad credentials, an unreachable endpoint) raises :class:`BlobStoreError` with a one-line message
that names no secret; a missing key raises :class:`BlobNotFound`.

This module declares the interface (``Blobs``), the key rules and the local directory store;
the S3 store is ``worker.s3_blobs.S3Blobs``, which ``open_blobs`` gives for an ``s3://`` URL.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import shutil
import tempfile
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import NamedTuple
from urllib.parse import quote, urlsplit

__all__ = [
    "BlobFile",
    "BlobInfo",
    "BlobNotFound",
    "BlobStoreError",
    "Blobs",
    "LocalBlobs",
    "check_key",
    "content_disposition",
    "open_blobs",
]

MiB = 1 << 20


class BlobStoreError(RuntimeError):
    """The store failed (unreachable, no such bucket, refused credentials, a full disk, ...)."""


class BlobNotFound(KeyError):
    """No blob has this key."""

    def __str__(self) -> str:  # KeyError's str is the repr of its argument
        return str(self.args[0]) if self.args else "blob not found"


class BlobInfo(NamedTuple):
    """What a download says of a blob before its bytes: its size, a strong entity tag (quoted,
    as HTTP sends it; another tag means other bytes) and when it was written (POSIX seconds).
    """

    size: int
    etag: str
    modified: float


class BlobFile(NamedTuple):
    """A blob to send: what it is (``info``, read once) and its bytes, read when asked."""

    blobs: Blobs
    key: str
    info: BlobInfo

    def read(self, start: int = 0, stop: int | None = None) -> Iterator[bytes]:
        """Its bytes ``[start, stop)`` (``Blobs.iter_bytes``): the whole blob by default."""
        return self.blobs.iter_bytes(self.key, start=start, stop=stop)


def check_key(key: str) -> str:
    """Return ``key`` if it is a valid key, else raise ``ValueError``.

    A key is a non-empty ``/``-separated relative name whose parts are non-empty and neither
    ``.`` nor ``..``, with no backslash or NUL: it can never name anything outside the store's
    root directory or prefix.
    """
    if not isinstance(key, str) or not key:
        raise ValueError(f"invalid blob key {key!r}: empty")
    if key.startswith("/"):
        raise ValueError(f"invalid blob key {key!r}: absolute")
    if "\\" in key or "\x00" in key:
        raise ValueError(f"invalid blob key {key!r}: backslash or NUL")
    for part in key.split("/"):
        if part in ("", ".", ".."):
            raise ValueError(f"invalid blob key {key!r}: empty, '.' or '..' part")
    return key


def _check_prefix(prefix: str) -> str:
    """``prefix`` as a folder of keys: validated, with exactly one trailing ``/``."""
    if not isinstance(prefix, str):
        raise ValueError(f"invalid blob prefix {prefix!r}")
    return check_key(prefix[:-1] if prefix.endswith("/") else prefix) + "/"


def _check_range(start: int, length: int) -> None:
    if start < 0 or length < 0:
        raise ValueError(f"invalid range: start {start}, length {length}")


def _check_span(start: int, stop: int | None) -> None:
    if start < 0 or (stop is not None and stop <= start):
        raise ValueError(f"invalid span: start {start}, stop {stop}")


def content_disposition(filename: str) -> str:
    """A ``Content-Disposition: attachment`` value naming ``filename`` (RFC 6266).

    Quotes, backslashes, control characters and path separators are dropped from the plain
    ``filename`` parameter (ASCII); ``filename*`` carries the UTF-8 name.
    """
    name = "".join(c for c in filename if c.isprintable() and c not in '"\\/') or "download"
    ascii_name = name.encode("ascii", "replace").decode().replace("?", "_")
    return f"attachment; filename=\"{ascii_name}\"; filename*=UTF-8''{quote(name, safe='')}"


class Blobs:
    """The files of jobs (inputs, results, a tiled job's work files), addressed by key.

    Subclasses: :class:`LocalBlobs` (a directory) and :class:`S3Blobs` (an S3 bucket prefix).
    All methods validate their key (``ValueError`` for an invalid one).
    """

    def put_file(self, key: str, path: Path) -> None:
        """Store the local file ``path`` under ``key`` (replacing any blob there).

        Streamed: the file is never read whole into memory (multipart upload for big files).
        Readers never see a partly written blob.
        """
        raise NotImplementedError

    def get_file(self, key: str, path: Path) -> None:
        """Download the blob ``key`` to the local file ``path``, atomically.

        The bytes go to a temporary file next to ``path`` that then replaces it, so ``path`` is
        either the old file or the whole blob. Raises :class:`BlobNotFound` if absent.
        """
        raise NotImplementedError

    def read_range(self, key: str, start: int, length: int) -> bytes:
        """Bytes ``[start, start + length)`` of the blob ``key``.

        Shorter at the end of the blob (empty from ``start >= size``). Raises
        :class:`BlobNotFound` if absent.
        """
        raise NotImplementedError

    def size(self, key: str) -> int | None:
        """The size of the blob ``key`` in bytes, or ``None`` when absent."""
        raise NotImplementedError

    def stat(self, key: str) -> BlobInfo | None:
        """The size, entity tag and date of the blob ``key`` (what a download answers with, so
        a client can resume it or keep its copy), or ``None`` when absent."""
        raise NotImplementedError

    def delete_prefix(self, prefix: str) -> None:
        """Delete every blob under the folder ``prefix`` (e.g. ``"jobs/<id>/"``).

        ``prefix`` names a folder of keys: a trailing ``/`` is implied, so ``"jobs/ab"`` deletes
        ``jobs/ab/...`` but never ``jobs/abc/...``. Nothing there is not an error. What a
        writer killed mid-upload left there (an object store's unfinished multipart upload)
        goes too.
        """
        raise NotImplementedError

    def iter_bytes(
        self, key: str, chunk: int = 1 << 20, *, start: int = 0, stop: int | None = None
    ) -> Iterator[bytes]:
        """Stream the blob ``key``, or its bytes ``[start, stop)`` (a download's Range: read from
        the store as a range, never the whole blob), in pieces of at most ``chunk`` bytes.

        Raises :class:`BlobNotFound` at the call, not at the first ``next``, so a caller can
        answer 404 before it starts a response. Close the iterator to stop early. A span past
        the end is cut there (empty from ``start >= size``); a negative ``start``, or ``stop <=
        start``, is a ``ValueError``.
        """
        raise NotImplementedError

    def presigned_url(self, key: str, *, filename: str, expires: int = 3600) -> str | None:
        """A URL that downloads ``key`` as ``filename`` for ``expires`` seconds, without keys.

        ``None`` where the store has no such URLs (a local directory): serve it yourself. The URL
        is signed locally; it does not check that the blob exists.
        """
        raise NotImplementedError

    def writable(self) -> bool:
        """Whether a probe blob can be written and deleted now (never raises)."""
        raise NotImplementedError

    def exists(self, key: str) -> bool:
        """Whether a blob has this key."""
        return self.size(key) is not None


class LocalBlobs(Blobs):
    """Blobs as files under a root directory: key ``a/b`` is the file ``root/a/b``.

    The default store and today's layout of the data directory.
    """

    def __init__(self, root: Path) -> None:
        self.root = Path(root)

    def __repr__(self) -> str:
        return f"LocalBlobs({str(self.root)!r})"

    def path(self, key: str) -> Path:
        """The local file of ``key`` (local stores only: mslcore reads paths)."""
        return self.root.joinpath(*check_key(key).split("/"))

    @staticmethod
    def _copy_atomically(source: Path, target: Path) -> None:
        with contextlib.suppress(OSError):
            if os.path.samefile(source, target):
                return
        target.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as out, open(source, "rb") as src:
                shutil.copyfileobj(src, out, 4 * MiB)
            os.replace(tmp, target)
        except BaseException:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            raise

    def put_file(self, key: str, path: Path) -> None:
        try:
            self._copy_atomically(Path(path), self.path(key))
        except FileNotFoundError:
            raise
        except OSError as exc:
            raise BlobStoreError(f"{self!r}: cannot store {key!r}: {exc.strerror}") from exc

    def get_file(self, key: str, path: Path) -> None:
        source = self.path(key)
        if not source.is_file():
            raise BlobNotFound(key)
        try:
            self._copy_atomically(source, Path(path))
        except FileNotFoundError as exc:
            if not source.is_file():
                raise BlobNotFound(key) from exc
            raise

    def _open(self, key: str):
        try:
            return open(self.path(key), "rb")  # noqa: SIM115
        except (FileNotFoundError, NotADirectoryError, IsADirectoryError) as exc:
            raise BlobNotFound(key) from exc

    def read_range(self, key: str, start: int, length: int) -> bytes:
        _check_range(start, length)
        with self._open(key) as handle:
            handle.seek(start)
            return handle.read(length)

    def size(self, key: str) -> int | None:
        path = self.path(key)
        try:
            return path.stat().st_size if path.is_file() else None
        except OSError:
            return None

    def stat(self, key: str) -> BlobInfo | None:
        path = self.path(key)
        try:
            found = path.stat() if path.is_file() else None
        except OSError:
            found = None
        if found is None:
            return None
        version = f"{found.st_mtime_ns}-{found.st_size}-{found.st_ino}".encode()
        etag = f'"{hashlib.md5(version, usedforsecurity=False).hexdigest()}"'
        return BlobInfo(found.st_size, etag, found.st_mtime)

    def delete_prefix(self, prefix: str) -> None:
        folder = self.root.joinpath(*_check_prefix(prefix).rstrip("/").split("/"))
        if folder.is_symlink() or folder.is_file():
            folder.unlink()
        elif folder.is_dir():
            shutil.rmtree(folder)

    def iter_bytes(
        self, key: str, chunk: int = 1 << 20, *, start: int = 0, stop: int | None = None
    ) -> Iterator[bytes]:
        _check_span(start, stop)
        handle = self._open(key)
        handle.seek(start)

        def pieces() -> Iterator[bytes]:
            left = float("inf") if stop is None else stop - start
            with handle:
                while left > 0 and (piece := handle.read(int(min(chunk, left)))):
                    left -= len(piece)
                    yield piece

        return pieces()

    def presigned_url(self, key: str, *, filename: str, expires: int = 3600) -> str | None:
        check_key(key)
        return None

    def writable(self) -> bool:
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            probe = self.root / f".writable-{uuid.uuid4().hex}"
            probe.write_bytes(b"probe")
            probe.unlink()
            return True
        except OSError:
            return False


def open_blobs(url_or_path: str | Path) -> Blobs:
    """The store that ``url_or_path`` (``MSLNET_STORAGE_URL``) names.

    ``s3://bucket/prefix`` gives ``worker.s3_blobs.S3Blobs``; ``file:///dir`` or a plain path gives
    :class:`LocalBlobs`. Any other ``scheme://`` is refused (``ValueError``) rather than taken
    for a local directory of that odd name.
    """
    if isinstance(url_or_path, Path):
        return LocalBlobs(url_or_path)
    text = str(url_or_path)
    scheme, sep, rest = text.partition("://")
    if not sep or "/" in scheme:
        return LocalBlobs(Path(text))
    if scheme.lower() == "s3":
        from worker.s3_blobs import S3Blobs  # boto3's world only where a store is S3

        return S3Blobs(text)
    if scheme.lower() == "file":
        return LocalBlobs(Path(urlsplit(text).path))
    raise ValueError(f"unsupported storage URL scheme {scheme!r}: use s3://bucket/prefix or a path")
