"""Content-addressed artifact store: bytes are kept under their SHA-256.

One small interface (:class:`ArtifactStore`) with a local-directory implementation. Bytes
arrive either whole (``put``) or streamed (``writer``: chunks are hashed as they are written, so
a 10 MB upload is read once, hashed once and written once). A blob becomes visible under its
hash only when it is complete and durable (``BlobWriter.commit``); until then it is a staged
temporary that ``discard`` removes.

For workers on several machines, an S3-compatible store implements the same interface:
``writer`` = a multipart upload (``CreateMultipartUpload``/``UploadPart`` under a temporary
key, hashing as it goes), ``commit`` = ``CompleteMultipartUpload`` then ``CopyObject`` to the
hash key (skipped when ``HeadObject`` finds it), ``discard`` = ``AbortMultipartUpload``;
``get`` = ``GetObject``, ``exists`` = ``HeadObject``, ``local_path`` downloads to a cache
directory. The database rows (``artifacts.storage_key``) do not change.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol


@dataclass(frozen=True)
class StoredBlob:
    key: str
    sha256: str
    size: int


class ArtifactNotFoundError(KeyError):
    """No bytes are stored under that key."""


class BlobTooLargeError(ValueError):
    """A streamed blob went over the writer's size limit (nothing was stored)."""

    def __init__(self, limit: int) -> None:
        super().__init__(f"larger than the limit of {limit} bytes")
        self.limit = limit


class BlobWriter(Protocol):
    """A blob being written: ``write`` chunks, then ``commit`` (or ``discard``)."""

    @property
    def size(self) -> int:
        """Bytes written so far."""
        ...

    @property
    def sha256(self) -> str:
        """Hex SHA-256 of the bytes written so far."""
        ...

    def write(self, chunk: bytes | memoryview) -> None:
        """Append ``chunk``; raises BlobTooLargeError past the limit (the blob is discarded)."""
        ...

    def commit(self) -> StoredBlob:
        """Make the bytes durable under their hash and return the blob (idempotent)."""
        ...

    def discard(self) -> None:
        """Forget the bytes (no-op after commit)."""
        ...


class ArtifactStore(Protocol):
    def writer(self, max_bytes: int | None = None) -> BlobWriter:
        """A new streamed blob, refused past ``max_bytes``."""
        ...

    def put(self, data: bytes) -> StoredBlob:
        """Store ``data`` whole."""
        ...

    def get(self, key: str) -> bytes: ...

    def exists(self, key: str) -> bool: ...

    def local_path(self, key: str) -> Path:
        """A local file holding the bytes (the engine reads files)."""
        ...


class LocalBlobWriter:
    """A temporary file in the store's ``.incoming`` directory (same file system, so commit is
    a rename), hashed as it is written."""

    def __init__(self, store: LocalArtifactStore, max_bytes: int | None) -> None:
        self._store = store
        self._max_bytes = max_bytes
        self._hash = hashlib.sha256()
        self._size = 0
        incoming = store.root / ".incoming"
        incoming.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=incoming, prefix=".tmp-")
        self._fd: int | None = fd
        self._tmp = Path(tmp)
        self._committed: StoredBlob | None = None

    @property
    def size(self) -> int:
        return self._size

    @property
    def sha256(self) -> str:
        return self._hash.hexdigest()

    def write(self, chunk: bytes | memoryview) -> None:
        if self._fd is None:
            raise ValueError("this blob is closed")
        if self._max_bytes is not None and self._size + len(chunk) > self._max_bytes:
            self.discard()
            raise BlobTooLargeError(self._max_bytes)
        self._hash.update(chunk)
        view = memoryview(chunk)
        while view:
            view = view[os.write(self._fd, view) :]
        self._size += len(chunk)

    def commit(self) -> StoredBlob:
        if self._committed is not None:
            return self._committed
        if self._fd is None:
            raise ValueError("this blob was discarded")
        digest = self.sha256
        path = self._store._path(digest)
        try:
            if path.exists():
                # Same bytes stored before (content addressing): keep the existing file.
                os.close(self._fd)
                self._tmp.unlink()
            else:
                os.fsync(self._fd)
                os.close(self._fd)
                path.parent.mkdir(parents=True, exist_ok=True)
                os.replace(self._tmp, path)
                _fsync_dir(path.parent)
        except BaseException:
            self._tmp.unlink(missing_ok=True)
            raise
        finally:
            self._fd = None
        self._committed = StoredBlob(key=digest, sha256=digest, size=self._size)
        return self._committed

    def discard(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
            self._tmp.unlink(missing_ok=True)


class LocalArtifactStore:
    """Blobs under ``root/ab/cd/<sha256>``; written to a temporary file, made durable, then
    renamed, so a reader never sees a half-written blob and a committed one survives a crash."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)

    def _path(self, key: str) -> Path:
        if len(key) != 64 or any(c not in "0123456789abcdef" for c in key):
            raise ArtifactNotFoundError(key)
        return self.root / key[:2] / key[2:4] / key

    def writer(self, max_bytes: int | None = None) -> LocalBlobWriter:
        return LocalBlobWriter(self, max_bytes)

    def put(self, data: bytes) -> StoredBlob:
        blob = self.writer()
        try:
            blob.write(data)
            return blob.commit()
        finally:
            blob.discard()

    def get(self, key: str) -> bytes:
        try:
            return self._path(key).read_bytes()
        except FileNotFoundError as exc:
            raise ArtifactNotFoundError(key) from exc

    def exists(self, key: str) -> bool:
        try:
            return self._path(key).is_file()
        except ArtifactNotFoundError:
            return False

    def local_path(self, key: str) -> Path:
        path = self._path(key)
        if not path.is_file():
            raise ArtifactNotFoundError(key)
        return path


def _fsync_dir(directory: Path) -> None:
    """Persist a rename: the directory entry must reach the disk too."""
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
