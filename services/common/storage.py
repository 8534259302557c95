"""Content-addressed artifact store: bytes are kept under their SHA-256.

One small interface (:class:`ArtifactStore`) with a local-directory implementation. For workers
on several machines, an S3-compatible store implements the same four methods (``put`` =
``PutObject`` under the hash, ``get`` = ``GetObject``, ``exists`` = ``HeadObject``, ``open_path``
downloads to a temporary file); the database rows (``artifacts.storage_key``) do not change.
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


class ArtifactStore(Protocol):
    def put(self, data: bytes, sha256: str | None = None) -> StoredBlob:
        """Store ``data`` (``sha256``: its digest when the caller computed it already)."""
        ...

    def get(self, key: str) -> bytes: ...

    def exists(self, key: str) -> bool: ...

    def local_path(self, key: str) -> Path:
        """A local file holding the bytes (the engine reads files)."""
        ...


class LocalArtifactStore:
    """Blobs under ``root/ab/cd/<sha256>``; written to a temporary file, then renamed, so a
    reader never sees a half-written blob."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)

    def _path(self, key: str) -> Path:
        if len(key) != 64 or any(c not in "0123456789abcdef" for c in key):
            raise ArtifactNotFoundError(key)
        return self.root / key[:2] / key[2:4] / key

    def put(self, data: bytes, sha256: str | None = None) -> StoredBlob:
        digest = sha256 or hashlib.sha256(data).hexdigest()
        path = self._path(digest)
        if not path.exists():
            path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-")
            try:
                with os.fdopen(fd, "wb") as handle:
                    handle.write(data)
                    handle.flush()
                    os.fsync(handle.fileno())
                os.replace(tmp, path)
            except BaseException:
                Path(tmp).unlink(missing_ok=True)
                raise
        return StoredBlob(key=digest, sha256=digest, size=len(data))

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
