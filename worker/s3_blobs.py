"""The S3-compatible object store behind ``MSLNET_STORAGE_URL=s3://bucket/prefix`` (AWS S3,
MinIO, ...), through boto3: ``worker.blobs.Blobs`` on objects under a bucket prefix.

``worker.blobs`` declares the interface, the key rules and the local directory store;
``open_blobs`` gives this one for an ``s3://`` URL. Transfers are streamed (multipart above a
threshold), every request has a bounded timeout and retries, and each failure of the store
becomes one ``BlobStoreError`` line that names no secret (a missing key: ``BlobNotFound``).
"""

from __future__ import annotations

import contextlib
import os
import tempfile
import threading
import uuid
from collections.abc import Iterator
from pathlib import Path
from urllib.parse import urlsplit

from worker.blobs import (
    BlobInfo,
    BlobNotFound,
    Blobs,
    BlobStoreError,
    MiB,
    _check_prefix,
    _check_range,
    _check_span,
    check_key,
    content_disposition,
)

__all__ = ["S3Blobs"]


class S3Blobs(Blobs):
    """Blobs as objects under ``s3://bucket/prefix`` of an S3-compatible store (via boto3).

    Parameters
    ----------
    url
        ``s3://bucket`` or ``s3://bucket/prefix``; key ``a/b`` is the object ``prefix/a/b``.
    multipart_threshold, multipart_chunksize, max_concurrency
        Files above the threshold are uploaded and downloaded in parts of ``multipart_chunksize``
        bytes, ``max_concurrency`` at a time (memory held: about their product).
    connect_timeout, read_timeout, max_attempts
        Seconds to open a connection and to wait for data; tries per request (standard retries),
        so an unreachable store fails in bounded time instead of hanging.
    presign_endpoint
        The endpoint URL that presigned URLs name, where clients reach the store by another
        address than the workers do (e.g. ``http://minio:9000`` inside, a public name outside).
        Default: the endpoint the store is used with.

    The endpoint, credentials and region come from boto3's usual sources: ``AWS_ENDPOINT_URL``,
    ``AWS_ACCESS_KEY_ID``, ``AWS_SECRET_ACCESS_KEY``, ``AWS_REGION`` / ``AWS_DEFAULT_REGION``,
    profiles, instance roles.
    """

    def __init__(
        self,
        url: str,
        *,
        multipart_threshold: int = 64 * MiB,
        multipart_chunksize: int = 16 * MiB,
        max_concurrency: int = 4,
        connect_timeout: float = 5,
        read_timeout: float = 60,
        max_attempts: int = 3,
        presign_endpoint: str | None = None,
    ) -> None:
        parts = urlsplit(str(url))
        if parts.scheme.lower() != "s3" or not parts.netloc or parts.query or parts.fragment:
            raise ValueError(f"not an s3://bucket/prefix URL: {url!r}")
        self.bucket = parts.netloc
        prefix = parts.path.strip("/")
        self.prefix = check_key(prefix) + "/" if prefix else ""
        self.url = f"s3://{self.bucket}/{self.prefix}"
        self._options = dict(
            connect_timeout=connect_timeout, read_timeout=read_timeout, max_attempts=max_attempts
        )
        self._presign_endpoint = presign_endpoint
        self._transfer_options = dict(
            multipart_threshold=multipart_threshold,
            multipart_chunksize=multipart_chunksize,
            max_concurrency=max_concurrency,
        )
        self._lock = threading.Lock()
        self._clients: tuple[int, object, object] | None = None

    def __repr__(self) -> str:
        return f"S3Blobs({self.url!r})"

    # -- boto3 --------------------------------------------------------------------------------
    def _make_clients(self):
        import boto3
        from botocore.config import Config

        config = Config(
            connect_timeout=self._options["connect_timeout"],
            read_timeout=self._options["read_timeout"],
            retries={"mode": "standard", "max_attempts": self._options["max_attempts"]},
        )
        session = boto3.session.Session()
        # botocore reads AWS_DEFAULT_REGION; AWS_REGION is what the other AWS SDKs read.
        region = session.region_name or os.environ.get("AWS_REGION") or None
        client = session.client("s3", region_name=region, config=config)
        signer = client
        if self._presign_endpoint:
            signer = session.client(
                "s3", region_name=region, config=config, endpoint_url=self._presign_endpoint
            )
        return client, signer

    def _client_pair(self):
        # One client per process: a client (its connection pool) must not cross a fork, such as
        # that of a Celery prefork pool.
        with self._lock:
            if self._clients is None or self._clients[0] != os.getpid():
                try:
                    client, signer = self._make_clients()
                except Exception as exc:
                    raise self._error("create a client", None, exc) from exc
                self._clients = (os.getpid(), client, signer)
            return self._clients[1], self._clients[2]

    @property
    def client(self):
        """The boto3 S3 client of this process."""
        return self._client_pair()[0]

    def _transfer_config(self):
        from boto3.s3.transfer import TransferConfig

        return TransferConfig(**self._transfer_options)

    def _key(self, key: str) -> str:
        return self.prefix + check_key(key)

    @staticmethod
    def _code(exc: BaseException) -> str | None:
        """The S3 error code of a botocore ``ClientError`` (also wrapped by boto3), or None."""
        seen = set()
        while exc is not None and id(exc) not in seen:
            seen.add(id(exc))
            response = getattr(exc, "response", None)
            if isinstance(response, dict):
                error = response.get("Error", {})
                code = error.get("Code")
                status = response.get("ResponseMetadata", {}).get("HTTPStatusCode")
                return str(code or status or "")
            exc = exc.__cause__ or exc.__context__
        return None

    def _missing(self, exc: BaseException) -> bool:
        return self._code(exc) in ("404", "NoSuchKey", "NotFound")

    def _check_bucket(self, name: str) -> None:
        """After a bodiless 404 (HEAD): raise if it meant no bucket rather than no key.

        A listing of the key's own name needs no more rights than :meth:`delete_prefix` does.
        """
        self.client.list_objects_v2(Bucket=self.bucket, Prefix=name, MaxKeys=1)

    def _error(self, action: str, key: str | None, exc: BaseException) -> BlobStoreError:
        """A one-line BlobStoreError for ``exc``, naming the store, never a credential."""
        from botocore import exceptions as bx

        code = self._code(exc)
        if code == "NoSuchBucket":
            reason = f"no such bucket {self.bucket!r}"
        elif code in ("InvalidAccessKeyId", "SignatureDoesNotMatch", "AccessDenied", "403"):
            reason = f"credentials refused ({code})"
        elif code:
            reason = f"the store answered {code}"
        elif isinstance(exc, bx.NoCredentialsError | bx.PartialCredentialsError):
            reason = "no credentials (set AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY)"
        elif isinstance(exc, bx.EndpointConnectionError | bx.ConnectTimeoutError):
            reason = "cannot connect to the endpoint (AWS_ENDPOINT_URL)"
        elif isinstance(exc, bx.ReadTimeoutError):
            reason = "the endpoint did not answer in time"
        elif isinstance(exc, bx.NoRegionError):
            reason = "no region (set AWS_REGION)"
        else:
            reason = type(exc).__name__
        what = f" {key!r}" if key is not None else ""
        return BlobStoreError(f"{self.url}: cannot {action}{what}: {reason}")

    @contextlib.contextmanager
    def _calls(self, action: str, key: str | None, *, missing: bool = False):
        """Map the exceptions of boto3 calls: BlobNotFound (with ``missing``), BlobStoreError."""
        from botocore.exceptions import BotoCoreError

        try:
            yield
        except (BlobNotFound, BlobStoreError, ValueError):
            raise
        except OSError as exc:  # a local file; botocore's timeouts are OSErrors too
            if not isinstance(exc, BotoCoreError):
                raise
            raise self._error(action, key, exc) from exc
        except Exception as exc:
            if missing and self._missing(exc):
                raise BlobNotFound(key) from exc
            raise self._error(action, key, exc) from exc

    # -- Blobs --------------------------------------------------------------------------------
    def put_file(self, key: str, path: Path) -> None:
        name = self._key(key)
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(path)
        with self._calls("upload", key):
            self.client.upload_file(str(path), self.bucket, name, Config=self._transfer_config())

    def get_file(self, key: str, path: Path) -> None:
        name = self._key(key)
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        os.close(fd)
        try:
            with self._calls("download", key, missing=True):
                try:
                    self.client.download_file(
                        self.bucket, name, tmp, Config=self._transfer_config()
                    )
                except Exception as exc:
                    if self._missing(exc):
                        self._check_bucket(name)
                    raise
            os.replace(tmp, path)
        except BaseException:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            raise

    def read_range(self, key: str, start: int, length: int) -> bytes:
        name = self._key(key)
        _check_range(start, length)
        if length == 0:
            if self.size(key) is None:
                raise BlobNotFound(key)
            return b""
        with self._calls("read", key, missing=True):
            try:
                response = self.client.get_object(
                    Bucket=self.bucket, Key=name, Range=f"bytes={start}-{start + length - 1}"
                )
            except Exception as exc:
                if self._code(exc) in ("InvalidRange", "416"):
                    return b""  # start at or past the end
                raise
            with contextlib.closing(response["Body"]) as body:
                return body.read()

    def size(self, key: str) -> int | None:
        found = self.stat(key)
        return None if found is None else found.size

    def stat(self, key: str) -> BlobInfo | None:
        name = self._key(key)
        with self._calls("stat", key):
            try:
                head = self.client.head_object(Bucket=self.bucket, Key=name)
            except Exception as exc:
                if self._missing(exc):
                    self._check_bucket(name)
                    return None
                raise
        # the store's ETag is quoted already (S3 sends it as HTTP does); one that is not, is
        etag = str(head.get("ETag") or "").strip()
        etag = etag if etag.startswith('"') else f'"{etag}"'
        return BlobInfo(int(head["ContentLength"]), etag, head["LastModified"].timestamp())

    def delete_prefix(self, prefix: str) -> None:
        folder = self.prefix + _check_prefix(prefix)
        with self._calls("delete", prefix):
            client = self.client
            pages = client.get_paginator("list_objects_v2").paginate(
                Bucket=self.bucket, Prefix=folder, PaginationConfig={"PageSize": 1000}
            )
            for page in pages:
                objects = [{"Key": item["Key"]} for item in page.get("Contents", [])]
                for i in range(0, len(objects), 1000):
                    answer = client.delete_objects(
                        Bucket=self.bucket, Delete={"Objects": objects[i : i + 1000], "Quiet": True}
                    )
                    if errors := answer.get("Errors"):
                        codes = sorted({str(e.get("Code")) for e in errors})
                        raise BlobStoreError(
                            f"{self.url}: cannot delete {len(errors)} blobs under {prefix!r}: "
                            + ", ".join(codes)
                        )
            # a process killed mid-``put_file`` of a file above the multipart threshold (a
            # worker sharing a large result or a tiled cloud, the API storing an upload) left
            # its parts: no object lists them, and the store keeps (and bills) them until they
            # are aborted
            uploads = client.get_paginator("list_multipart_uploads").paginate(
                Bucket=self.bucket, Prefix=folder
            )
            for page in uploads:
                for upload in page.get("Uploads", []):
                    with contextlib.suppress(client.exceptions.NoSuchUpload):  # ended meanwhile
                        client.abort_multipart_upload(
                            Bucket=self.bucket, Key=upload["Key"], UploadId=upload["UploadId"]
                        )

    def iter_bytes(
        self, key: str, chunk: int = 1 << 20, *, start: int = 0, stop: int | None = None
    ) -> Iterator[bytes]:
        name = self._key(key)
        _check_span(start, stop)
        span = {}
        if start or stop is not None:  # a ranged GET: the store sends those bytes alone
            span["Range"] = f"bytes={start}-{'' if stop is None else stop - 1}"
        with self._calls("read", key, missing=True):
            try:
                body = self.client.get_object(Bucket=self.bucket, Key=name, **span)["Body"]
            except Exception as exc:
                if self._code(exc) not in ("InvalidRange", "416"):
                    raise
                body = None  # start at or past the end: nothing to read

        def pieces() -> Iterator[bytes]:
            if body is None:
                return
            with contextlib.closing(body), self._calls("read", key):
                yield from body.iter_chunks(chunk)

        return pieces()

    def presigned_url(self, key: str, *, filename: str, expires: int = 3600) -> str | None:
        name = self._key(key)
        with self._calls("sign a URL for", key):
            signer = self._client_pair()[1]
            return signer.generate_presigned_url(
                "get_object",
                Params={
                    "Bucket": self.bucket,
                    "Key": name,
                    "ResponseContentDisposition": content_disposition(filename),
                },
                ExpiresIn=int(expires),
            )

    def writable(self) -> bool:
        name = self.prefix + f".writable-{uuid.uuid4().hex}"
        try:
            client = self.client
            with self._calls("write", name):
                client.put_object(Bucket=self.bucket, Key=name, Body=b"probe")
                client.delete_object(Bucket=self.bucket, Key=name)
            return True
        except Exception:
            return False
