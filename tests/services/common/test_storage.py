from __future__ import annotations

import hashlib
from pathlib import Path

import pytest

from services.common.storage import ArtifactNotFoundError, BlobTooLargeError, LocalArtifactStore


def test_put_is_content_addressed_and_idempotent(tmp_path: Path) -> None:
    store = LocalArtifactStore(tmp_path)
    blob = store.put(b"MODULE T1\nENDMODULE\n")
    assert blob.key == blob.sha256 == hashlib.sha256(b"MODULE T1\nENDMODULE\n").hexdigest()
    assert store.put(b"MODULE T1\nENDMODULE\n") == blob
    assert store.get(blob.key) == b"MODULE T1\nENDMODULE\n"
    assert store.local_path(blob.key).read_bytes() == b"MODULE T1\nENDMODULE\n"
    assert not [p for p in tmp_path.rglob(".tmp-*")]  # no temporary file left behind


@pytest.mark.parametrize("key", ["0" * 64, "../../etc/passwd", "ABC", ""])
def test_missing_or_malformed_keys_raise_not_found(tmp_path: Path, key: str) -> None:
    store = LocalArtifactStore(tmp_path)
    assert not store.exists(key)
    with pytest.raises(ArtifactNotFoundError):
        store.get(key)


def test_a_streamed_blob_is_hashed_as_written_and_visible_only_after_commit(
    tmp_path: Path,
) -> None:
    store = LocalArtifactStore(tmp_path)
    data = bytes(range(256)) * 1000
    blob = store.writer()
    for start in range(0, len(data), 4096):
        blob.write(memoryview(data)[start : start + 4096])
    assert blob.size == len(data) and blob.sha256 == hashlib.sha256(data).hexdigest()
    assert not store.exists(blob.sha256)  # staged, not yet stored
    stored = blob.commit()
    assert blob.commit() == stored  # idempotent
    assert store.get(stored.key) == data
    blob.discard()  # after commit: a no-op, the blob stays
    assert store.exists(stored.key)
    assert list((tmp_path / ".incoming").iterdir()) == []


def test_a_discarded_or_oversize_blob_leaves_nothing(tmp_path: Path) -> None:
    store = LocalArtifactStore(tmp_path)
    blob = store.writer()
    blob.write(b"abc")
    blob.discard()
    with pytest.raises(ValueError, match="discarded"):
        blob.commit()
    limited = store.writer(max_bytes=10)
    limited.write(b"0123456789")
    with pytest.raises(BlobTooLargeError, match="larger than the limit of 10 bytes"):
        limited.write(b"x")
    assert list((tmp_path / ".incoming").iterdir()) == []
    assert [p for p in tmp_path.rglob("*") if p.is_file()] == []


def test_committing_bytes_already_stored_keeps_one_copy(tmp_path: Path) -> None:
    store = LocalArtifactStore(tmp_path)
    first = store.put(b"same bytes")
    again = store.writer()
    again.write(b"same bytes")
    assert again.commit() == first
    files = [p for p in tmp_path.rglob("*") if p.is_file()]
    assert files == [store.local_path(first.key)]
