from __future__ import annotations

import hashlib
from pathlib import Path

import pytest

from services.common.storage import ArtifactNotFoundError, LocalArtifactStore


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
