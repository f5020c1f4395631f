"""Both storage backends pass the same checks (local dir; S3 on a real SeaweedFS)."""

from __future__ import annotations

import secrets

import httpx
import pytest

from core.storage import LocalStorage, NotFound, S3Storage, StorageError, TransientStorageError
from service.stack import free_port


@pytest.fixture(params=["local", "s3"])
def storage(request, tmp_path):
    if request.param == "local":
        return LocalStorage(tmp_path / "store")
    sw = request.getfixturevalue("seaweed")
    return S3Storage(
        bucket=f"st-{secrets.token_hex(4)}",
        endpoint_url=sw.endpoint,
        access_key=sw.access_key,
        secret_key=sw.secret_key,
        part_bytes=5 * 1024**2,
        create_bucket=True,
    )


def test_put_get_head_delete(storage, tmp_path):
    storage.put_bytes("a/b/c.json", b'{"x": 1}')
    assert storage.get_bytes("a/b/c.json") == b'{"x": 1}'
    assert storage.head("a/b/c.json").size == 8
    assert storage.head("a/b/missing") is None
    with pytest.raises(NotFound):
        storage.get_bytes("a/b/missing")
    with pytest.raises(NotFound):
        storage.iter_bytes("a/b/missing")
    storage.delete("a/b/c.json")
    storage.delete("a/b/c.json")  # twice is fine
    assert storage.head("a/b/c.json") is None


def test_files_stream_multipart(storage, tmp_path):
    """12 MiB crosses the 5 MiB multipart threshold on S3; bytes come back identical."""
    data = secrets.token_bytes(12 * 1024**2 + 123)
    src = tmp_path / "big.bin"
    src.write_bytes(data)
    assert storage.put_file("big/obj.bin", src) == len(data)
    out = tmp_path / "back.bin"
    assert storage.get_file("big/obj.bin", out) == len(data)
    assert out.read_bytes() == data
    chunks = list(storage.iter_bytes("big/obj.bin", chunk_size=1 << 20))
    assert b"".join(chunks) == data
    assert max(len(c) for c in chunks) <= 1 << 20


def test_list_dirs_and_cursor(storage):
    for d in ("ffa", "ffb", "ffc"):
        storage.put_bytes(f"jobs/t/{d}/job.json", b"{}")
        storage.put_bytes(f"jobs/t/{d}/mesh.ply", b"ply")
    storage.put_bytes("jobs/t2/zzz/job.json", b"{}")
    assert list(storage.list_dirs("jobs/t/")) == ["ffa/", "ffb/", "ffc/"]
    assert list(storage.list_dirs("jobs/t/", start_after="ffa/")) == ["ffb/", "ffc/"]
    assert [o.key for o in storage.list("jobs/t/ffb/")] == [
        "jobs/t/ffb/job.json",
        "jobs/t/ffb/mesh.ply",
    ]
    assert storage.delete_prefix("jobs/t/ffb/") == 2
    assert list(storage.list("jobs/t/ffb/")) == []
    # SeaweedFS keeps the emptied folder entry (callers skip folders without a record)
    assert {"ffa/", "ffc/"} <= set(storage.list_dirs("jobs/t/")) <= {"ffa/", "ffb/", "ffc/"}
    assert storage.check()["backend"] == storage.name


def test_keys_cannot_escape(storage):
    for bad in ("../x", "/abs", "a//b", "a/./b", ""):
        with pytest.raises(ValueError):
            storage.put_bytes(bad, b"x")


def test_presign_local_refuses(tmp_path):
    with pytest.raises(StorageError):
        LocalStorage(tmp_path).presign_get("a", expires_s=60)


def test_presigned_get_and_multipart_on_s3(seaweed):
    s = S3Storage(
        bucket=f"ps-{secrets.token_hex(4)}",
        endpoint_url=seaweed.endpoint,
        access_key=seaweed.access_key,
        secret_key=seaweed.secret_key,
        create_bucket=True,
    )
    s.put_bytes("x/y.txt", b"hello")
    url = s.presign_get("x/y.txt", expires_s=60)
    assert httpx.get(url).content == b"hello"
    tampered = url.replace("x/y.txt", "x/z.txt")
    assert httpx.get(tampered).status_code == 403
    upload = s.create_multipart("up/obj.bin")
    part1, part2 = secrets.token_bytes(5 * 1024**2), b"tail"
    for n, body in ((1, part1), (2, part2)):
        r = httpx.put(s.presign_part("up/obj.bin", upload, n, expires_s=60), content=body)
        assert r.status_code == 200, r.text
    assert s.complete_multipart("up/obj.bin", upload) == len(part1) + len(part2)
    assert s.get_bytes("up/obj.bin") == part1 + part2


def test_unreachable_s3_is_transient():
    """A closed port is the retryable kind of failure (the worker backs off and retries)."""
    s = S3Storage(
        bucket="nope",
        endpoint_url=f"http://127.0.0.1:{free_port()}",
        access_key="a",
        secret_key="b",
    )
    with pytest.raises(TransientStorageError):
        s.head("k")
    with pytest.raises(TransientStorageError):
        s.put_bytes("k", b"x")
