"""worker.blobs: the job files' store, as a local directory and on a real S3 server (moto, HTTP)."""

from __future__ import annotations

import os
import subprocess
import sys
import time
import uuid
from pathlib import Path

import httpx
import pytest

from tests.service_fixtures import MotoServer, free_port, wait_until
from worker.blobs import (
    BlobNotFound,
    Blobs,
    BlobStoreError,
    LocalBlobs,
    content_disposition,
    open_blobs,
)
from worker.s3_blobs import S3Blobs

BUCKET = "mslnet-test"
MiB = 1 << 20


@pytest.fixture(scope="module")
def moto(tmp_path_factory):
    server = MotoServer(tmp_path_factory.mktemp("moto") / "moto.log")
    server.start()
    server.create_bucket(BUCKET)
    yield server
    server.stop()


@pytest.fixture
def s3_env(moto, monkeypatch):
    for name, value in moto.env.items():
        monkeypatch.setenv(name, value)
    return moto.env


def s3_blobs(**options) -> S3Blobs:
    """A store on a fresh prefix of the test bucket (tests never see each other's keys)."""
    return S3Blobs(f"s3://{BUCKET}/t-{uuid.uuid4().hex[:12]}", **options)


@pytest.fixture(params=["local", "s3"])
def blobs(request, tmp_path) -> Blobs:
    if request.param == "local":
        return LocalBlobs(tmp_path / "store")
    request.getfixturevalue("s3_env")
    return s3_blobs()


def random_file(path: Path, size: int) -> bytes:
    data = os.urandom(size)
    path.write_bytes(data)
    return data


def test_put_get_round_trip(blobs, tmp_path):
    data = random_file(tmp_path / "in.bin", 3 * MiB + 17)
    blobs.put_file("jobs/j1/input.ply", tmp_path / "in.bin")
    assert blobs.size("jobs/j1/input.ply") == len(data)
    assert blobs.exists("jobs/j1/input.ply")

    out = tmp_path / "dl" / "out.bin"
    out.parent.mkdir()
    out.write_bytes(b"old contents")
    blobs.get_file("jobs/j1/input.ply", out)
    assert out.read_bytes() == data
    assert sorted(p.name for p in out.parent.iterdir()) == ["out.bin"]  # no temporary left

    # replace, and an empty blob
    (tmp_path / "small.bin").write_bytes(b"abc")
    blobs.put_file("jobs/j1/input.ply", tmp_path / "small.bin")
    blobs.get_file("jobs/j1/input.ply", out)
    assert out.read_bytes() == b"abc"
    (tmp_path / "empty.bin").write_bytes(b"")
    blobs.put_file("jobs/j1/empty", tmp_path / "empty.bin")
    assert blobs.size("jobs/j1/empty") == 0
    assert b"".join(blobs.iter_bytes("jobs/j1/empty")) == b""


def test_put_of_a_missing_local_file(blobs, tmp_path):
    with pytest.raises(FileNotFoundError):
        blobs.put_file("a/b", tmp_path / "nothing")
    assert blobs.size("a/b") is None


def test_multipart_upload_and_download(s3_env, tmp_path):
    blobs = s3_blobs(multipart_threshold=5 * MiB, multipart_chunksize=5 * MiB)
    data = random_file(tmp_path / "big.bin", 11 * MiB + 5)
    blobs.put_file("jobs/big/input.las", tmp_path / "big.bin")
    head = blobs.client.head_object(Bucket=BUCKET, Key=blobs.prefix + "jobs/big/input.las")
    assert head["ETag"].strip('"').endswith("-3")  # three parts: a multipart upload
    blobs.get_file("jobs/big/input.las", tmp_path / "back.bin")
    assert (tmp_path / "back.bin").read_bytes() == data
    assert blobs.read_range("jobs/big/input.las", 5 * MiB - 3, 7) == data[5 * MiB - 3 : 5 * MiB + 4]


def test_read_range(blobs, tmp_path):
    data = random_file(tmp_path / "in.bin", 100_000)
    blobs.put_file("k/data", tmp_path / "in.bin")
    assert blobs.read_range("k/data", 0, 10) == data[:10]
    assert blobs.read_range("k/data", 12_345, 50_000) == data[12_345:62_345]
    assert blobs.read_range("k/data", 99_990, 100) == data[99_990:]  # short at the end
    assert blobs.read_range("k/data", 100_000, 10) == b""
    assert blobs.read_range("k/data", 200_000, 10) == b""
    assert blobs.read_range("k/data", 5, 0) == b""
    with pytest.raises(ValueError):
        blobs.read_range("k/data", -1, 4)


def test_iter_bytes(blobs, tmp_path):
    data = random_file(tmp_path / "in.bin", 2 * MiB + 3)
    blobs.put_file("jobs/j/result.ply", tmp_path / "in.bin")
    pieces = list(blobs.iter_bytes("jobs/j/result.ply", chunk=256 * 1024))
    assert b"".join(pieces) == data
    assert max(len(p) for p in pieces) <= 256 * 1024 and len(pieces) >= 9
    stream = blobs.iter_bytes("jobs/j/result.ply")  # stopping early closes it
    assert next(stream) == data[: 1 << 20]
    stream.close()


def test_iter_bytes_of_a_span_reads_that_span_alone(blobs, tmp_path):
    """A download's Range is read from the store as a range (an S3 ranged GET), never as the
    whole blob: a 5 MiB result resumed at its last byte fetched all of it."""
    data = random_file(tmp_path / "in.bin", 3 * MiB + 5)
    blobs.put_file("jobs/j/result.ply", tmp_path / "in.bin")
    asked = []
    if isinstance(blobs, S3Blobs):
        blobs.client.meta.events.register(
            "before-send.s3.GetObject", lambda request, **_: asked.append(request.headers)
        )
    spans = [(0, 10), (MiB - 1, 2 * MiB + 1), (3 * MiB, None), (3 * MiB + 4, 9 * MiB)]
    for start, stop in spans:
        pieces = list(blobs.iter_bytes("jobs/j/result.ply", 1 << 18, start=start, stop=stop))
        assert b"".join(pieces) == data[start:stop], (start, stop)
        assert max(len(p) for p in pieces) <= 1 << 18
    assert list(blobs.iter_bytes("jobs/j/result.ply", start=4 * MiB)) == []  # past the end
    if asked:
        ranges = [h.get("Range") for h in asked]
        assert ranges[:2] == [b"bytes=0-9", f"bytes={MiB - 1}-{2 * MiB}".encode()], ranges
        assert ranges[2] == f"bytes={3 * MiB}-".encode()
    first = blobs.stat("jobs/j/result.ply")
    assert first.size == len(data) and first.etag.startswith('"') and first.etag.endswith('"')
    assert abs(first.modified - time.time()) < 120
    assert blobs.stat("jobs/j/result.ply") == first  # the same bytes: the same tag
    random_file(tmp_path / "other.bin", 3 * MiB + 5)
    blobs.put_file("jobs/j/result.ply", tmp_path / "other.bin")
    assert blobs.stat("jobs/j/result.ply").etag != first.etag  # other bytes: another tag
    assert blobs.stat("jobs/none/x") is None
    with pytest.raises(ValueError):
        blobs.iter_bytes("jobs/j/result.ply", start=5, stop=5)


def test_missing_key(blobs, tmp_path):
    assert blobs.size("jobs/none/x") is None
    assert not blobs.exists("jobs/none/x")
    with pytest.raises(BlobNotFound) as caught:
        blobs.get_file("jobs/none/x", tmp_path / "out")
    assert isinstance(caught.value, KeyError) and "jobs/none/x" in str(caught.value)
    assert list(tmp_path.iterdir()) == []  # neither the file nor a temporary
    with pytest.raises(BlobNotFound):
        blobs.read_range("jobs/none/x", 0, 10)
    with pytest.raises(BlobNotFound):
        blobs.read_range("jobs/none/x", 0, 0)
    with pytest.raises(BlobNotFound):
        blobs.iter_bytes("jobs/none/x")  # at the call, before the first piece
    blobs.delete_prefix("jobs/none/")  # nothing there: fine


def test_delete_prefix_deletes_only_that_folder(blobs, tmp_path):
    (tmp_path / "f").write_bytes(b"x")
    keys = ["jobs/a/input", "jobs/a/work/t0", "jobs/a/work/t1", "jobs/ab/input", "jobs/b/input"]
    for key in keys:
        blobs.put_file(key, tmp_path / "f")
    blobs.delete_prefix("jobs/a/")
    assert [k for k in keys if blobs.size(k) is not None] == ["jobs/ab/input", "jobs/b/input"]
    blobs.delete_prefix("jobs/b")  # the trailing "/" is implied
    assert [k for k in keys if blobs.size(k) is not None] == ["jobs/ab/input"]
    for bad in ("", "/", "jobs/../", "/jobs/"):
        with pytest.raises(ValueError):
            blobs.delete_prefix(bad)


def test_delete_prefix_aborts_the_upload_of_a_writer_killed_mid_way(s3_env, tmp_path):
    """A process killed -9 while it uploads a file above the multipart threshold (a worker
    sharing a large result, a tiled cloud, the API storing an upload) left its parts in the
    store: no object lists them, so deleting the job's folder (its end, expiry or DELETE)
    kept them, and the store billed them, for good. Another folder's upload stays."""
    blobs = s3_blobs()
    data = tmp_path / "big.bin"
    random_file(data, 40 * MiB)
    upload = (
        "import sys; from pathlib import Path; from worker.s3_blobs import S3Blobs; "
        "S3Blobs(sys.argv[1], multipart_threshold=5 << 20, multipart_chunksize=5 << 20, "
        "max_concurrency=1).put_file(sys.argv[2], Path(sys.argv[3]))"
    )
    client = blobs.client

    def uploads() -> list[str]:
        found = client.list_multipart_uploads(Bucket=BUCKET, Prefix=blobs.prefix)
        return sorted(u["Key"].removeprefix(blobs.prefix) for u in found.get("Uploads", []))

    for key in ("jobs/gone/result.ply", "jobs/other/input.ply"):
        writer = subprocess.Popen(
            [sys.executable, "-c", upload, blobs.url, key, str(data)], env=os.environ.copy()
        )
        try:
            wait_until(lambda key=key: key in uploads(), 30, interval=0.01, what="the upload")
        finally:
            writer.kill()
            writer.wait()
    blobs.delete_prefix("jobs/gone/")
    assert uploads() == ["jobs/other/input.ply"]
    blobs.delete_prefix("jobs/other/")
    assert uploads() == []


def test_delete_prefix_of_more_than_a_batch(s3_env):
    blobs = s3_blobs()
    client = blobs.client
    for i in range(1003):
        client.put_object(Bucket=BUCKET, Key=f"{blobs.prefix}jobs/many/work/{i:05d}", Body=b"")
    client.put_object(Bucket=BUCKET, Key=f"{blobs.prefix}jobs/other", Body=b"")
    blobs.delete_prefix("jobs/many/")
    left = client.list_objects_v2(Bucket=BUCKET, Prefix=blobs.prefix)
    assert [item["Key"] for item in left["Contents"]] == [f"{blobs.prefix}jobs/other"]


@pytest.mark.parametrize("key", ["../x", "/abs", "a//b", "a/../b", "./a", "a/", "", "a\\b"])
def test_keys_are_validated(blobs, tmp_path, key):
    (tmp_path / "f").write_bytes(b"x")
    calls = [
        lambda: blobs.put_file(key, tmp_path / "f"),
        lambda: blobs.get_file(key, tmp_path / "out"),
        lambda: blobs.read_range(key, 0, 1),
        lambda: blobs.size(key),
        lambda: blobs.iter_bytes(key),
        lambda: blobs.presigned_url(key, filename="x"),
    ]
    if isinstance(blobs, LocalBlobs):
        calls.append(lambda: blobs.path(key))
    for call in calls:
        with pytest.raises(ValueError, match="invalid blob key"):
            call()
    assert not (tmp_path / "x").exists() and not (tmp_path / "out").exists()


def test_presigned_url(blobs, tmp_path):
    data = random_file(tmp_path / "r.ply", 300_000)
    blobs.put_file("jobs/j/result.ply", tmp_path / "r.ply")
    url = blobs.presigned_url("jobs/j/result.ply", filename="scan 1_labels.ply", expires=60)
    if isinstance(blobs, LocalBlobs):
        assert url is None
        return
    assert "AWSAccessKeyId" in url or "X-Amz-Credential" in url
    answer = httpx.get(url, timeout=10)  # no credentials: the URL is the permission
    assert answer.status_code == 200
    assert answer.content == data
    assert answer.headers["content-disposition"] == content_disposition("scan 1_labels.ply")
    assert 'filename="scan 1_labels.ply"' in answer.headers["content-disposition"]


def test_content_disposition_is_safe():
    value = content_disposition('a"b\\c/d\r\nÉ.ply')
    assert value == "attachment; filename=\"abcd_.ply\"; filename*=UTF-8''abcd%C3%89.ply"


def test_writable(blobs, tmp_path):
    assert blobs.writable()
    (tmp_path / "a-file").write_bytes(b"")
    assert not LocalBlobs(tmp_path / "a-file" / "store").writable()


def test_unreachable_store_fails_fast(monkeypatch, tmp_path):
    secret = "s3cr3t-never-shown"
    monkeypatch.setenv("AWS_ENDPOINT_URL", f"http://127.0.0.1:{free_port()}")  # nothing listens
    monkeypatch.setenv("AWS_ACCESS_KEY_ID", "AKIDNEVERSHOWN")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", secret)
    monkeypatch.setenv("AWS_REGION", "us-east-1")
    monkeypatch.setenv("AWS_EC2_METADATA_DISABLED", "true")
    blobs = S3Blobs("s3://bucket/prefix")
    (tmp_path / "f").write_bytes(b"x")
    started = time.monotonic()
    assert not blobs.writable()
    for call in (
        lambda: blobs.put_file("a/b", tmp_path / "f"),
        lambda: blobs.size("a/b"),
        lambda: blobs.get_file("a/b", tmp_path / "out"),
    ):
        with pytest.raises(BlobStoreError) as caught:
            call()
        message = str(caught.value)
        assert "cannot connect" in message and "\n" not in message
        assert secret not in message and "AKIDNEVERSHOWN" not in message
    assert time.monotonic() - started < 15
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f"]


def test_stopped_server_and_missing_bucket(tmp_path, monkeypatch):
    server = MotoServer()
    server.start()
    for name, value in server.env.items():
        monkeypatch.setenv(name, value)
    blobs = S3Blobs("s3://no-such-bucket/p")
    assert not blobs.writable()
    with pytest.raises(BlobStoreError, match="no such bucket 'no-such-bucket'"):
        blobs.size("a")  # HEAD's 404 has no body: the store tells by a listing
    with pytest.raises(BlobStoreError, match="no such bucket"):
        blobs.get_file("a", tmp_path / "out")
    with pytest.raises(BlobStoreError, match="no such bucket"):
        blobs.read_range("a", 0, 4)
    server.create_bucket("there")
    blobs = S3Blobs("s3://there/p")
    assert blobs.writable()

    # from now on moto checks credentials: ours name no IAM user it knows
    httpx.post(f"{server.endpoint}/moto-api/reset-auth", content=b"0").raise_for_status()
    assert not blobs.writable()
    with pytest.raises(
        BlobStoreError, match=r"credentials refused \(InvalidAccessKeyId\)"
    ) as caught:
        blobs.read_range("a", 0, 4)
    assert "test" not in str(caught.value)  # the key id and the secret are both "test"
    server.stop()
    started = time.monotonic()
    assert not blobs.writable()
    with pytest.raises(BlobStoreError, match="cannot connect"):
        blobs.read_range("a", 0, 4)
    assert time.monotonic() - started < 15


def test_open_blobs(tmp_path):
    local = open_blobs(tmp_path)
    assert isinstance(local, LocalBlobs) and local.root == tmp_path
    assert open_blobs(str(tmp_path)).root == tmp_path
    assert open_blobs(f"file://{tmp_path}").root == tmp_path
    s3 = open_blobs("s3://bucket/some/prefix/")
    assert isinstance(s3, S3Blobs) and (s3.bucket, s3.prefix) == ("bucket", "some/prefix/")
    assert open_blobs("s3://bucket").prefix == ""
    for bad in ("gs://bucket/x", "s3://bucket/../x", "s3:///x"):
        with pytest.raises(ValueError):
            open_blobs(bad)


def test_local_layout(tmp_path):
    blobs = LocalBlobs(tmp_path)
    assert blobs.path("jobs/j/input.ply") == tmp_path / "jobs" / "j" / "input.ply"
    blobs.path("jobs/j/input.ply").parent.mkdir(parents=True)
    blobs.path("jobs/j/input.ply").write_bytes(b"in place")
    blobs.put_file("jobs/j/input.ply", blobs.path("jobs/j/input.ply"))  # the same file: no-op
    assert blobs.path("jobs/j/input.ply").read_bytes() == b"in place"
    blobs.get_file("jobs/j/input.ply", blobs.path("jobs/j/input.ply"))
    assert blobs.path("jobs/j/input.ply").read_bytes() == b"in place"
