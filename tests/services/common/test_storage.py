"""One contract for every artifact store: the local directory and S3 (a real S3 API server on
loopback, spoken to over HTTP by the production client code)."""

from __future__ import annotations

import hashlib
import os
import time
import uuid
from pathlib import Path
from typing import Any

import pytest

from services.common.storage import (
    CACHE_KEEP_S,
    CHUNK_BYTES,
    ArtifactNotFoundError,
    ArtifactStore,
    BlobTooLargeError,
    LocalArtifactStore,
    S3ArtifactStore,
    s3_client,
)

PART = 5 * 1024 * 1024  # the smallest part S3 takes: multipart paths run on small data


@pytest.fixture
def s3_store(s3_endpoint: str, tmp_path: Path) -> S3ArtifactStore:
    client = s3_client(s3_endpoint)
    bucket = f"aligner-{uuid.uuid4().hex[:12]}"
    client.create_bucket(Bucket=bucket)
    return S3ArtifactStore(client, bucket, "jobs/", cache_dir=tmp_path / "cache", part_bytes=PART)


@pytest.fixture(params=["local", "s3"])
def store(request: pytest.FixtureRequest, tmp_path: Path) -> ArtifactStore:
    if request.param == "local":
        return LocalArtifactStore(tmp_path / "store")
    s3: S3ArtifactStore = request.getfixturevalue("s3_store")
    return s3


def stored_files(store: ArtifactStore) -> list[str]:
    """Everything the store holds, staging included (a left-over temporary shows here)."""
    if isinstance(store, LocalArtifactStore):
        return sorted(str(p.relative_to(store.root)) for p in store.root.rglob("*") if p.is_file())
    assert isinstance(store, S3ArtifactStore)
    listed = store.client.list_objects_v2(Bucket=store.bucket)
    return sorted(o["Key"].removeprefix(store.prefix) for o in listed.get("Contents", []))


def open_uploads(store: ArtifactStore) -> list[Any]:
    if isinstance(store, LocalArtifactStore):
        incoming = store.root / ".incoming"
        return list(incoming.iterdir()) if incoming.exists() else []
    assert isinstance(store, S3ArtifactStore)
    return list(store.client.list_multipart_uploads(Bucket=store.bucket).get("Uploads", []))


def relpath(key: str) -> str:
    return f"{key[:2]}/{key[2:4]}/{key}"


def test_put_is_content_addressed_and_idempotent(store: ArtifactStore) -> None:
    blob = store.put(b"MODULE T1\nENDMODULE\n")
    assert blob.key == blob.sha256 == hashlib.sha256(b"MODULE T1\nENDMODULE\n").hexdigest()
    assert store.put(b"MODULE T1\nENDMODULE\n") == blob
    assert store.get(blob.key) == b"MODULE T1\nENDMODULE\n"
    assert store.local_path(blob.key).read_bytes() == b"MODULE T1\nENDMODULE\n"
    assert stored_files(store) == [relpath(blob.key)]  # one copy, no temporary left behind
    assert open_uploads(store) == []


@pytest.mark.parametrize("key", ["0" * 64, "../../etc/passwd", "ABC", ""])
def test_missing_or_malformed_keys_raise_not_found(store: ArtifactStore, key: str) -> None:
    assert not store.exists(key)
    with pytest.raises(ArtifactNotFoundError):
        store.get(key)
    with pytest.raises(ArtifactNotFoundError):
        store.chunks(key)
    with pytest.raises(ArtifactNotFoundError):
        store.local_path(key)


@pytest.mark.parametrize("size", [256_000, 2 * PART + 12_345], ids=["one-part", "multipart"])
def test_a_streamed_blob_is_hashed_as_written_and_visible_only_after_commit(
    store: ArtifactStore, size: int
) -> None:
    data = (bytes(range(256)) * (size // 256 + 1))[:size]
    blob = store.writer()
    for start in range(0, len(data), 65536):
        blob.write(memoryview(data)[start : start + 65536])
    assert blob.size == len(data) and blob.sha256 == hashlib.sha256(data).hexdigest()
    assert not store.exists(blob.sha256)  # staged, not yet stored
    stored = blob.commit()
    assert blob.commit() == stored  # idempotent
    assert store.get(stored.key) == data
    pieces = list(store.chunks(stored.key))
    assert b"".join(pieces) == data and max(len(p) for p in pieces) <= CHUNK_BYTES
    blob.discard()  # after commit: a no-op, the blob stays
    assert store.exists(stored.key)
    assert stored_files(store) == [relpath(stored.key)]
    assert open_uploads(store) == []
    assert hashlib.sha256(store.local_path(stored.key).read_bytes()).hexdigest() == stored.key


@pytest.mark.parametrize("size", [3, PART + 7], ids=["one-part", "multipart"])
def test_a_discarded_or_oversize_blob_leaves_nothing(store: ArtifactStore, size: int) -> None:
    blob = store.writer()
    blob.write(b"a" * size)
    blob.discard()
    with pytest.raises(ValueError, match="discarded"):
        blob.commit()
    limited = store.writer(max_bytes=size)
    limited.write(b"b" * size)
    with pytest.raises(BlobTooLargeError, match=f"larger than the limit of {size} bytes"):
        limited.write(b"x")
    assert open_uploads(store) == []
    assert stored_files(store) == []


def test_committing_bytes_already_stored_keeps_one_copy(store: ArtifactStore) -> None:
    big = b"z" * (PART + 99)
    first, first_big = store.put(b"same bytes"), store.put(big)
    for data in (b"same bytes", big):
        again = store.writer()
        again.write(data)
        assert again.commit() in (first, first_big)
    assert stored_files(store) == sorted([relpath(first.key), relpath(first_big.key)])
    assert open_uploads(store) == []


def test_a_part_that_fails_to_upload_aborts_the_multipart_upload(
    s3_store: S3ArtifactStore, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The connection drops while the second part goes up: the caller sees the error, nothing
    is visible under any key and no multipart upload is left open on the server."""
    store = s3_store
    real = store.client.upload_part
    calls = {"n": 0}

    def fail_second_part(**kwargs: Any) -> Any:
        calls["n"] += 1
        if calls["n"] == 2:
            raise ConnectionResetError("connection reset by peer")
        return real(**kwargs)

    monkeypatch.setattr(store.client, "upload_part", fail_second_part)
    blob = store.writer()
    with pytest.raises(ConnectionResetError):
        for _ in range(3):
            blob.write(b"q" * PART)
    with pytest.raises(ValueError, match=r"closed|discarded"):
        blob.commit()
    assert stored_files(store) == []
    assert open_uploads(store) == []


def test_a_download_that_does_not_match_its_hash_is_refused(s3_store: S3ArtifactStore) -> None:
    store = s3_store
    key = hashlib.sha256(b"real").hexdigest()
    store.client.put_object(Bucket=store.bucket, Key=store.object_key(key), Body=b"forged")
    with pytest.raises(OSError, match="does not hash to its key"):
        store.local_path(key)
    assert (
        not list(store.cache_dir.rglob("*.tmp-*")) and not (store.cache_dir / relpath(key)).exists()
    )


def test_put_many_stores_a_stages_artifacts_as_one_blob_read_back_per_item(
    store: ArtifactStore,
) -> None:
    """A stage's artifacts, written at once as one blob: per item (in order) a key that reads
    that item back, whole or in pieces, and the item's own hash and size; nothing staged left
    behind. One item is a blob of its own."""
    items = [f"artifact {i}\n".encode() * (i + 1) for i in range(11)] + [b"", b"artifact 0\n"]
    blobs = store.put_many(items)
    assert [b.sha256 for b in blobs] == [hashlib.sha256(data).hexdigest() for data in items]
    assert [b.size for b in blobs] == [len(data) for data in items]
    assert all(store.get(b.key) == data for b, data in zip(blobs, items, strict=True))
    assert all(b"".join(store.chunks(b.key)) == d for b, d in zip(blobs, items, strict=True))
    whole = hashlib.sha256(b"".join(items)).hexdigest()
    assert stored_files(store) == [relpath(whole)]
    assert open_uploads(store) == []
    assert store.put_many([]) == []
    (single,) = store.put_many([b"one module\n"])
    assert single.key == single.sha256 == hashlib.sha256(b"one module\n").hexdigest()


def test_a_slice_larger_than_a_read_piece_streams_in_pieces(store: ArtifactStore) -> None:
    big = os.urandom(CHUNK_BYTES + 123)
    _, blob, _ = store.put_many([b"head", big, b"tail"])
    pieces = list(store.chunks(blob.key))
    assert [len(p) for p in pieces] == [CHUNK_BYTES, 123] and b"".join(pieces) == big


def test_a_slice_key_that_does_not_fit_its_blob_is_not_found(store: ArtifactStore) -> None:
    """Malformed slice keys and slices beyond the blob's end are refused, not read short; a
    slice is no file of its own (the engine reads whole blobs only)."""
    first, _ = store.put_many([b"0123456789", b"abc"])
    blob = first.key.split(":")[0]
    for key in (f"{blob}:5:100", f"{blob}:-1:3", f"{blob}:1", f"{blob}:a:3", f"{blob}:1:2:3",
                f"{'0' * 64}:0:1", f"{blob}:\u0661:1"):  # fmt: skip
        with pytest.raises(ArtifactNotFoundError):
            store.get(key)
        with pytest.raises(ArtifactNotFoundError):
            store.chunks(key)
    with pytest.raises(ArtifactNotFoundError):
        store.local_path(first.key)
    assert store.get(f"{blob}:10:3") == b"abc" and store.get(f"{blob}:0:0") == b""


def test_put_many_raises_when_its_blob_cannot_be_stored(
    s3_store: S3ArtifactStore, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A write that fails reaches the caller (the stage does not record rows for bytes that
    are not stored)."""

    def fail(**kwargs: Any) -> Any:
        raise ConnectionResetError("connection reset by peer")

    monkeypatch.setattr(s3_store.client, "put_object", fail)
    with pytest.raises(ConnectionResetError):
        s3_store.put_many([b"one", b"two", b"three"])


def test_a_stage_is_one_request_and_another_host_fetches_it_once(
    s3_store: S3ArtifactStore, tmp_path: Path
) -> None:
    """A stage's artifacts cost one PutObject; another host (a cache of its own) fetches the
    stage's blob on the first read of one of them and reads the others from its cache."""
    sent = requests_sent(s3_store)
    blobs = s3_store.put_many([b"module\n", b"path\n", b"picture\n"])
    assert sent == ["PutObject"]
    other = S3ArtifactStore(
        s3_store.client, s3_store.bucket, "jobs/", cache_dir=tmp_path / "other", part_bytes=PART
    )
    sent.clear()
    assert [other.get(b.key) for b in blobs] == [b"module\n", b"path\n", b"picture\n"]
    assert b"".join(other.chunks(blobs[1].key)) == b"path\n"
    assert sent == ["GetObject"]


def streamed(store: ArtifactStore, *items: bytes) -> list[Any]:
    """A writer of ``store`` per item, each item written in pieces and none committed."""
    writers = []
    for data in items:
        writer = store.writer()
        for at in range(0, len(data), 100_000):
            writer.write(data[at : at + 100_000])
        writers.append(writer)
    return writers


def test_committed_together_each_writer_reads_back_with_its_own_hash(
    store: ArtifactStore,
) -> None:
    """A job's two inputs, committed together: per writer (in order) a key that reads its
    bytes back and the writer's own hash and size; ``commit`` then answers the same; nothing
    staged is left; committing the same bytes again stores nothing new."""
    model, curve = os.urandom(300_000), b"1.0 2.0 3.0\n" * 50
    writers = streamed(store, model, curve)
    blobs = store.commit_together(writers)
    assert [b.sha256 for b in blobs] == [hashlib.sha256(model).hexdigest(),
                                         hashlib.sha256(curve).hexdigest()]  # fmt: skip
    assert [b.size for b in blobs] == [len(model), len(curve)]
    assert [store.get(b.key) for b in blobs] == [model, curve]
    assert [w.commit() for w in writers] == blobs
    for writer in writers:
        writer.discard()  # after commit: nothing happens
    files = stored_files(store)
    assert open_uploads(store) == []
    again = store.commit_together(streamed(store, model, curve))
    assert [store.get(b.key) for b in again] == [model, curve]
    assert stored_files(store) == files


def test_inputs_in_memory_are_one_object_and_another_host_fetches_them_once(
    s3_store: S3ArtifactStore, tmp_path: Path
) -> None:
    """Two writers whose bytes are still in memory are one PutObject, and a worker on another
    host fetches both with one GetObject."""
    sent = requests_sent(s3_store)
    model, curve = streamed(s3_store, b"ply model\n" * 1000, b"curve\n" * 100)
    blobs = s3_store.commit_together([model, curve])
    assert sent == ["PutObject"]
    assert len(stored_files(s3_store)) == 1
    worker_host = S3ArtifactStore(
        s3_store.client, s3_store.bucket, "jobs/", cache_dir=tmp_path / "worker", part_bytes=PART
    )
    sent.clear()
    assert [b"".join(worker_host.chunks(b.key)) for b in blobs] == [
        b"ply model\n" * 1000,
        b"curve\n" * 100,
    ]
    assert sent == ["GetObject"]


def test_a_writer_already_uploading_parts_is_committed_on_its_own(
    s3_store: S3ArtifactStore,
) -> None:
    """A model larger than a part streamed out as a multipart upload while it arrived: it
    becomes its own object, and the small curve another (neither is buffered to be joined)."""
    big, small = os.urandom(PART + 1234), b"curve\n" * 10
    writers = streamed(s3_store, big, small)
    blobs = s3_store.commit_together(writers)
    assert [b.key for b in blobs] == [hashlib.sha256(big).hexdigest(),
                                      hashlib.sha256(small).hexdigest()]  # fmt: skip
    assert stored_files(s3_store) == sorted(relpath(b.key) for b in blobs)
    assert [s3_store.get(b.key) for b in blobs] == [big, small]
    assert open_uploads(s3_store) == []


def test_inputs_that_cannot_be_stored_leave_nothing(
    s3_store: S3ArtifactStore, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A failed PutObject reaches the caller; the writers can still be discarded and nothing
    is stored (the submission stores no job row either)."""

    def fail(**kwargs: Any) -> Any:
        raise ConnectionResetError("connection reset by peer")

    writers = streamed(s3_store, b"model\n" * 100, b"curve\n" * 10)
    monkeypatch.setattr(s3_store.client, "put_object", fail)
    with pytest.raises(ConnectionResetError):
        s3_store.commit_together(writers)
    monkeypatch.undo()
    for writer in writers:
        writer.discard()
    assert stored_files(s3_store) == [] and open_uploads(s3_store) == []


def requests_sent(store: S3ArtifactStore) -> list[str]:
    """The S3 operations the store's client sends from now on (botocore's own event hook)."""
    sent: list[str] = []

    def record(model: Any, **_: Any) -> None:
        sent.append(model.name)

    store.client.meta.events.register("before-call.s3", record)
    return sent


def test_a_small_blob_is_one_conditional_put_that_keeps_what_is_stored(
    s3_store: S3ArtifactStore,
) -> None:
    """One request per blob, new or not (no HeadObject first); a key that already exists is
    not written again: here its object holds other bytes, and they stay."""
    store = s3_store
    sent = requests_sent(store)
    blob = store.put(b"new module\n")
    assert sent == ["PutObject"]
    occupied = hashlib.sha256(b"stored before").hexdigest()
    store.client.put_object(Bucket=store.bucket, Key=store.object_key(occupied), Body=b"kept")
    sent.clear()
    again = store.writer()
    again.write(b"stored before")
    assert again.commit().key == occupied
    assert sent == ["PutObject"]
    assert store.get(occupied) == b"kept"  # the conditional put left the object as it was
    assert store.get(blob.key) == b"new module\n"


def test_what_a_host_stored_or_fetched_it_reads_again_without_a_request(
    s3_store: S3ArtifactStore, tmp_path: Path
) -> None:
    """A job's next stage on the same host reads the previous stage's results and its inputs
    from the host's cache; another host (a cache of its own) fetches them from the bucket."""
    store = s3_store
    stored = store.put(b"registration result\n")
    sent = requests_sent(store)
    assert store.get(stored.key) == b"registration result\n"
    assert b"".join(store.chunks(stored.key)) == b"registration result\n"
    assert store.local_path(stored.key).read_bytes() == b"registration result\n"
    assert sent == []
    other_host = S3ArtifactStore(
        store.client, store.bucket, store.prefix, cache_dir=tmp_path / "other-host"
    )
    assert other_host.local_path(stored.key).read_bytes() == b"registration result\n"
    assert sent == ["GetObject"]
    assert other_host.get(stored.key) == b"registration result\n"
    assert sent == ["GetObject"]


def test_the_host_cache_is_bounded_least_recently_used_first_sparing_files_in_use(
    s3_endpoint: str, tmp_path: Path
) -> None:
    client = s3_client(s3_endpoint)
    bucket = f"aligner-{uuid.uuid4().hex[:12]}"
    client.create_bucket(Bucket=bucket)
    store = S3ArtifactStore(client, bucket, cache_dir=tmp_path / "cache", cache_max_bytes=4000)
    blobs = [store.put(bytes([k]) * 1000) for k in range(3)]
    cached = [store.cache_dir / relpath(b.key) for b in blobs]
    assert all(p.is_file() for p in cached)
    # used long ago, in this order (the second most recently): beyond the bound they go first
    old = time.time() - 2 * CACHE_KEEP_S
    for age, path in zip((30, 10, 20), cached, strict=True):
        os.utime(path, (old - age, old - age))
    store.put(b"x" * 1000)  # 4000 bytes: at the bound, nothing removed
    assert all(p.is_file() for p in cached)
    store.put(b"y" * 1000)  # beyond it: down to 3000, the oldest two go
    assert [p.is_file() for p in cached] == [False, True, False]
    # more: the last old file goes, then the bound waits rather than remove what a running
    # job may be reading (six recent files, 6000 bytes)
    for k in range(4):
        store.put(bytes([100 + k]) * 1000)
    assert not cached[1].is_file()
    assert len(list(store.cache_dir.glob("??/??/*"))) == 6
    # what was removed is fetched again when asked for
    assert store.get(blobs[0].key) == bytes([0]) * 1000
