"""Content-addressed artifact store: bytes are kept under their SHA-256.

One small interface (:class:`ArtifactStore`) with two implementations: a local directory
(:class:`LocalArtifactStore`, one machine) and an S3-compatible bucket
(:class:`S3ArtifactStore`, workers on several machines; AWS S3, MinIO, Ceph RGW...). Bytes
arrive either whole (``put``) or streamed (``writer``: chunks are hashed as they are written, so
a 10 MB upload is read once, hashed once and written once). A blob becomes visible under its
hash only when it is complete and durable (``BlobWriter.commit``); until then it is a staged
temporary that ``discard`` removes. Keys are the same in both (``artifacts.storage_key``), so
the database does not care which store holds the bytes. ``open_store(settings)`` picks one.

A stage's artifacts are written together as one blob (``put_many``): each artifact's key then
names its slice of that blob (``<sha256>:<offset>:<size>``), which ``get`` and ``chunks`` read
like a whole blob. With S3 that is one request per stage instead of one per artifact, and on a
host that did not write it the first read fetches the stage's blob into the cache, where the
job's other artifacts then are. A job's two inputs, streamed in by two writers, are committed
together the same way (``commit_together``) when both fit in memory: one request to store
them, and one for a worker on another host to fetch them.
"""

from __future__ import annotations

import base64
import contextlib
import hashlib
import os
import re
import tempfile
import threading
import time
import uuid
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol
from urllib.parse import urlparse

if TYPE_CHECKING:
    from services.common.settings import BaseServiceSettings

# Reads are streamed in pieces of this size (an artifact served by the API, a download).
CHUNK_BYTES = 1 << 20
# Connections an S3 client keeps: one per thread of the API's pool and of a worker's fetches.
S3_CONNECTIONS = 16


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
    @property
    def remote(self) -> bool:
        """True when writes and reads go over the network (S3): an async caller must not run
        them on its event loop."""
        ...

    def writer(self, max_bytes: int | None = None) -> BlobWriter:
        """A new streamed blob, refused past ``max_bytes``."""
        ...

    def put(self, data: bytes) -> StoredBlob:
        """Store ``data`` whole."""
        ...

    def put_many(self, items: Sequence[bytes]) -> list[StoredBlob]:
        """Store ``items`` together as one blob; per item (in order) a StoredBlob whose key
        reads that item back (its slice of the blob) and whose sha256 is the item's own."""
        ...

    def commit_together(self, blobs: Sequence[BlobWriter]) -> list[StoredBlob]:
        """Commit ``blobs`` (this store's writers, still open), returning per writer (in
        order) a StoredBlob with the writer's own sha256 and size. Its key may name a slice of
        one blob that holds them all, as ``put_many``'s do: the S3 store stores writers whose
        bytes are all still in memory as one object (one request, not one each)."""
        ...

    def get(self, key: str) -> bytes:
        """The bytes of a blob or of a slice key."""
        ...

    def chunks(self, key: str) -> Iterator[bytes]:
        """The bytes (of a blob or a slice key) in pieces of at most CHUNK_BYTES (a large
        artifact is never held whole). Raises ArtifactNotFoundError before the first piece
        when the key is unknown."""
        ...

    def exists(self, key: str) -> bool:
        """Whether the blob (whole-blob keys only) is stored."""
        ...

    def check(self) -> None:
        """Raise OSError (or the client's error) when the store cannot be used (readiness)."""
        ...

    def local_path(self, key: str) -> Path:
        """A local file holding the bytes of a whole blob (the engine reads files)."""
        ...


def put_whole(blob: BlobWriter, data: bytes) -> StoredBlob:
    """``data`` through a store's writer: the one way both stores store bytes they hold whole."""
    try:
        blob.write(data)
        return blob.commit()
    finally:
        blob.discard()


def put_together(store: ArtifactStore, items: Sequence[bytes]) -> list[StoredBlob]:
    """``put_many`` of both stores: the items concatenated into one blob (one S3 request, one
    fsync), each returned as its slice of it. One item is stored as a blob of its own."""
    if len(items) <= 1:
        return [store.put(data) for data in items]
    whole = store.put(b"".join(items))
    return _slices(whole, [(len(data), hashlib.sha256(data).hexdigest()) for data in items])


def _slices(whole: StoredBlob, parts: Sequence[tuple[int, str]]) -> list[StoredBlob]:
    """Each part, given as (size, sha256) in the order they were joined, as its slice of
    ``whole``."""
    slices, offset = [], 0
    for size, digest in parts:
        slices.append(StoredBlob(key=slice_key(whole.key, offset, size), sha256=digest, size=size))
        offset += size
    return slices


def is_blob_key(key: str) -> bool:
    """A SHA-256 hex digest: the only blob names either store accepts (no path games)."""
    return len(key) == 64 and all(c in "0123456789abcdef" for c in key)


@dataclass(frozen=True)
class BlobSlice:
    """Where a key's bytes are: ``size`` bytes (None: to the end) from ``offset`` of blob
    ``blob``. A whole-blob key is the slice from 0 to the end."""

    blob: str
    offset: int = 0
    size: int | None = None


def slice_key(blob: str, offset: int, size: int) -> str:
    """The key of ``size`` bytes from ``offset`` of blob ``blob``."""
    return f"{blob}:{offset}:{size}"


def parse_key(key: str) -> BlobSlice:
    """A whole-blob key or a slice key; ArtifactNotFoundError for anything else."""
    blob, _, rest = key.partition(":")
    if not is_blob_key(blob):
        raise ArtifactNotFoundError(key)
    if not rest:
        return BlobSlice(blob)
    offset, _, size = rest.partition(":")
    if not (offset.isdigit() and size.isdigit() and offset.isascii() and size.isascii()):
        raise ArtifactNotFoundError(key)
    return BlobSlice(blob, int(offset), int(size))


def _open_slice(path: Path, where: BlobSlice, key: str) -> Iterator[bytes]:
    """The slice's bytes from the blob's file, in pieces of at most CHUNK_BYTES; the file is
    opened (and the slice checked to lie within it) before this returns."""
    try:
        handle = path.open("rb")
    except FileNotFoundError as exc:
        raise ArtifactNotFoundError(key) from exc
    if where.size is None:
        return _read_chunks(handle)
    if where.offset + where.size > os.fstat(handle.fileno()).st_size:
        handle.close()
        raise ArtifactNotFoundError(key)
    handle.seek(where.offset)
    return _read_chunks(handle, where.size)


def blob_relpath(key: str) -> str:
    """``ab/cd/<key>``: where a blob lives under a store's root (both stores)."""
    if not is_blob_key(key):
        raise ArtifactNotFoundError(key)
    return f"{key[:2]}/{key[2:4]}/{key}"


class _HashingWriter:
    """What both stores' writers share: the running SHA-256 and size, and the size limit
    (past it the blob is discarded and BlobTooLargeError raised)."""

    def __init__(self, max_bytes: int | None) -> None:
        self._max_bytes = max_bytes
        self._hash = hashlib.sha256()
        self._size = 0

    @property
    def size(self) -> int:
        return self._size

    @property
    def sha256(self) -> str:
        return self._hash.hexdigest()

    def discard(self) -> None:
        raise NotImplementedError

    def _count(self, chunk: bytes | memoryview) -> None:
        if self._max_bytes is not None and self._size + len(chunk) > self._max_bytes:
            self.discard()
            raise BlobTooLargeError(self._max_bytes)
        self._hash.update(chunk)
        self._size += len(chunk)


class LocalBlobWriter(_HashingWriter):
    """A temporary file in the store's ``.incoming`` directory (same file system, so commit is
    a rename), hashed as it is written."""

    def __init__(self, store: LocalArtifactStore, max_bytes: int | None) -> None:
        super().__init__(max_bytes)
        self._store = store
        incoming = store.root / ".incoming"
        incoming.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=incoming, prefix=".tmp-")
        self._fd: int | None = fd
        self._tmp = Path(tmp)
        self._committed: StoredBlob | None = None

    def write(self, chunk: bytes | memoryview) -> None:
        if self._fd is None:
            raise ValueError("this blob is closed")
        self._count(chunk)
        view = memoryview(chunk)
        while view:
            view = view[os.write(self._fd, view) :]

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

    remote = False

    def __init__(self, root: Path) -> None:
        self.root = Path(root)

    def _path(self, key: str) -> Path:
        return self.root / blob_relpath(key)

    def writer(self, max_bytes: int | None = None) -> LocalBlobWriter:
        return LocalBlobWriter(self, max_bytes)

    def put(self, data: bytes) -> StoredBlob:
        return put_whole(self.writer(), data)

    def put_many(self, items: Sequence[bytes]) -> list[StoredBlob]:
        return put_together(self, items)

    def commit_together(self, blobs: Sequence[BlobWriter]) -> list[StoredBlob]:
        # Each is a file streamed to disk already: joining them would copy every byte again.
        return [blob.commit() for blob in blobs]

    def get(self, key: str) -> bytes:
        return b"".join(self.chunks(key))

    def chunks(self, key: str) -> Iterator[bytes]:
        where = parse_key(key)
        return _open_slice(self._path(where.blob), where, key)

    def exists(self, key: str) -> bool:
        try:
            return self._path(key).is_file()
        except ArtifactNotFoundError:
            return False

    def check(self) -> None:
        self.root.mkdir(parents=True, exist_ok=True)
        if not os.access(self.root, os.W_OK):
            raise PermissionError(f"{self.root} is not writable")

    def local_path(self, key: str) -> Path:
        path = self._path(key)
        if not path.is_file():
            raise ArtifactNotFoundError(key)
        return path


def _read_chunks(handle: Any, size: int | None = None) -> Iterator[bytes]:
    """``handle``'s bytes (``size`` of them, None: to the end) in pieces; closes it."""
    with handle:
        left = size
        while left is None or left > 0:
            piece = handle.read(CHUNK_BYTES if left is None else min(left, CHUNK_BYTES))
            if not piece:
                break
            if left is not None:
                left -= len(piece)
            yield piece


def _fsync_dir(directory: Path) -> None:
    """Persist a rename: the directory entry must reach the disk too."""
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


# --- S3-compatible ---------------------------------------------------------------------------

_BUCKET = re.compile(r"[a-z0-9][a-z0-9.\-]{1,61}[a-z0-9]")

# S3 refuses parts under 5 MiB (but the last); 8 MiB is boto3's own default part size. A writer
# holds at most one part in memory.
S3_PART_BYTES = 8 * 1024 * 1024
# The host's cache of S3 blobs: a few thousand jobs' inputs and results by default. A file used
# in the last ten minutes stays (a stage reads its inputs within seconds of linking them).
S3_CACHE_MAX_BYTES = 2 * 1024**3
CACHE_KEEP_S = 600.0
# A conditional PutObject that meets a concurrent write of the same key gets 409: tried again.
PUT_CONFLICT_TRIES = 3


class S3BlobWriter(_HashingWriter):
    """A blob streamed into S3 while it arrives.

    Until a whole part has arrived the bytes stay in memory; a blob that ends within one part
    (trim lines, models, modules, pictures) is stored by one conditional PutObject straight
    under its hash, which leaves a key that already exists as it is. A larger blob becomes a
    multipart upload under a staging key (``<prefix>.incoming/<uuid>``): ``commit`` completes
    it, copies it to the hash key on the server (unless the hash is already stored) and deletes
    the staging object; ``discard`` (or any failure) aborts the multipart upload, so an
    interrupted upload leaves no object.
    """

    def __init__(self, store: S3ArtifactStore, max_bytes: int | None) -> None:
        super().__init__(max_bytes)
        self._store = store
        self._buffer = bytearray()
        self._staging_key: str | None = None
        self._upload_id: str | None = None
        self._parts: list[dict[str, Any]] = []
        self._closed = False
        self._committed: StoredBlob | None = None

    def write(self, chunk: bytes | memoryview) -> None:
        if self._closed:
            raise ValueError("this blob is closed")
        self._count(chunk)
        self._buffer += chunk
        part = self._store.part_bytes
        try:
            while len(self._buffer) >= part:
                self._upload_part(bytes(self._buffer[:part]))
                del self._buffer[:part]
        except BaseException:
            self.discard()
            raise

    def _upload_part(self, data: bytes) -> None:
        client, bucket = self._store.client, self._store.bucket
        if self._upload_id is None:
            self._staging_key = f"{self._store.prefix}.incoming/{uuid.uuid4().hex}"
            created = client.create_multipart_upload(Bucket=bucket, Key=self._staging_key)
            self._upload_id = created["UploadId"]
        number = len(self._parts) + 1
        answer = client.upload_part(
            Bucket=bucket,
            Key=self._staging_key,
            UploadId=self._upload_id,
            PartNumber=number,
            Body=data,
        )
        self._parts.append({"ETag": answer["ETag"], "PartNumber": number})

    def commit(self) -> StoredBlob:
        if self._committed is not None:
            return self._committed
        if self._closed:
            raise ValueError("this blob was discarded")
        digest = self.sha256
        key = self._store.object_key(digest)
        client, bucket = self._store.client, self._store.bucket
        try:
            if self._upload_id is None:
                self._put_if_absent(key, digest)
            elif self._store.exists(digest):
                # Same bytes stored before (content addressing): nothing new becomes visible.
                self.discard()
            else:
                if self._buffer:
                    self._upload_part(bytes(self._buffer))
                client.complete_multipart_upload(
                    Bucket=bucket,
                    Key=self._staging_key,
                    UploadId=self._upload_id,
                    MultipartUpload={"Parts": self._parts},
                )
                self._upload_id = None
                try:
                    client.copy_object(
                        Bucket=bucket,
                        Key=key,
                        CopySource={"Bucket": bucket, "Key": self._staging_key},
                    )
                finally:
                    client.delete_object(Bucket=bucket, Key=self._staging_key)
        except BaseException:
            self.discard()
            raise
        self._closed = True
        self._buffer = bytearray()
        self._committed = StoredBlob(key=digest, sha256=digest, size=self._size)
        return self._committed

    @property
    def held(self) -> bytes | None:
        """The blob's bytes while it is open and all of them are in memory (no part
        uploaded), else None."""
        if self._closed or self._upload_id is not None:
            return None
        return bytes(self._buffer)

    def stored_as(self, blob: StoredBlob) -> None:
        """The store committed this writer's bytes as ``blob`` (with other writers' bytes, as
        one object): closed, and ``commit`` returns it."""
        self._closed = True
        self._buffer = bytearray()
        self._committed = blob

    def _put_if_absent(self, key: str, digest: str) -> None:
        """One conditional PutObject (``If-None-Match: *``) instead of a HeadObject and then a
        PutObject: a 412 answer means the same bytes are stored already (content addressing),
        a 409 that another writer is storing them right now (try again)."""
        from botocore.exceptions import ClientError

        for attempt in range(PUT_CONFLICT_TRIES):
            try:
                self._store.client.put_object(
                    Bucket=self._store.bucket,
                    Key=key,
                    Body=bytes(self._buffer),
                    ChecksumSHA256=base64.b64encode(bytes.fromhex(digest)).decode("ascii"),
                    IfNoneMatch="*",
                )
                return
            except ClientError as exc:
                status = exc.response.get("ResponseMetadata", {}).get("HTTPStatusCode")
                if status == 412:
                    return
                if status != 409 or attempt + 1 == PUT_CONFLICT_TRIES:
                    raise

    def discard(self) -> None:
        if self._committed is not None:
            return
        self._closed = True
        self._buffer = bytearray()
        if self._upload_id is not None:
            upload_id, self._upload_id = self._upload_id, None
            self._store.client.abort_multipart_upload(
                Bucket=self._store.bucket, Key=self._staging_key, UploadId=upload_id
            )


class S3ArtifactStore:
    """Blobs under ``s3://bucket/<prefix>ab/cd/<sha256>``, the local store's layout.

    client : a boto3 S3 client (thread-safe; one per process). Credentials come from boto3's
    own chain (the standard AWS environment variables, a profile, an instance role), never
    from the database.

    This host keeps a cache of blobs in ``cache_dir`` (content-addressed, so a cached file
    never goes stale): ``local_path`` downloads into it, ``put`` keeps what it stored there
    (the next stage of a job on this host reads its inputs and the previous stage's results
    without a request), and ``get`` and ``chunks`` read from it first. Every file is written to
    a temporary name, checked against its hash and renamed, so a reader never sees half a file.
    The cache is bounded: beyond ``cache_max_bytes`` the least recently used files are removed
    (down to three quarters of the bound), never one used in the last ``CACHE_KEEP_S`` seconds
    (a running job's inputs are links into it).
    """

    remote = True

    def __init__(
        self,
        client: Any,
        bucket: str,
        prefix: str = "",
        *,
        cache_dir: Path,
        cache_max_bytes: int = S3_CACHE_MAX_BYTES,
        part_bytes: int = S3_PART_BYTES,
    ) -> None:
        if part_bytes < 5 * 1024 * 1024:
            raise ValueError("S3 multipart parts must be at least 5 MiB")
        self.client = client
        self.bucket = bucket
        self.prefix = prefix.strip("/") + "/" if prefix.strip("/") else ""
        self.cache_dir = Path(cache_dir)
        self.cache_max_bytes = cache_max_bytes
        self.part_bytes = part_bytes
        # Bytes added to the cache since its size was last counted: the directory is walked
        # only when this could have taken it past the bound.
        self._cache_added = cache_max_bytes
        self._cache_lock = threading.Lock()

    def object_key(self, key: str) -> str:
        return self.prefix + blob_relpath(key)

    def writer(self, max_bytes: int | None = None) -> S3BlobWriter:
        return S3BlobWriter(self, max_bytes)

    def put(self, data: bytes) -> StoredBlob:
        stored = put_whole(self.writer(), data)
        path = self._cached(stored.key)
        if path is None:
            self._cache_write(stored.key, [data])
        return stored

    def put_many(self, items: Sequence[bytes]) -> list[StoredBlob]:
        return put_together(self, items)

    def commit_together(self, blobs: Sequence[BlobWriter]) -> list[StoredBlob]:
        writers = [b for b in blobs if isinstance(b, S3BlobWriter) and b._store is self]
        held = [writer.held for writer in writers]
        if len(blobs) < 2 or len(writers) < len(blobs) or None in held:
            return [blob.commit() for blob in blobs]
        whole = self.put(b"".join(data for data in held if data is not None))
        stored = _slices(whole, [(writer.size, writer.sha256) for writer in writers])
        for writer, blob in zip(writers, stored, strict=True):
            writer.stored_as(blob)
        return stored

    def _cached(self, key: str) -> Path | None:
        """The cached file of ``key`` (its time of use renewed), or None."""
        path = self.cache_dir / blob_relpath(key)
        try:
            os.utime(path)
        except FileNotFoundError:
            return None
        return path

    def _cache_write(self, key: str, pieces: Iterable[bytes]) -> Path:
        """``pieces`` into the cache as ``key``'s file: written to a temporary name, checked
        against the key and renamed into place (OSError when the bytes do not hash to it)."""
        path = self.cache_dir / blob_relpath(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-")
        digest, size = hashlib.sha256(), 0
        try:
            with os.fdopen(fd, "wb") as out:
                for piece in pieces:
                    digest.update(piece)
                    out.write(piece)
                    size += len(piece)
            if digest.hexdigest() != key:
                raise OSError(
                    f"s3://{self.bucket}/{self.object_key(key)}: content does not hash to its key"
                )
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        self._bound_cache(size)
        return path

    def _bound_cache(self, added: int) -> None:
        with self._cache_lock:
            self._cache_added += added
            if self._cache_added < self.cache_max_bytes // 4:
                return
            self._cache_added = 0
            files = []
            for path in self.cache_dir.glob("??/??/*"):
                with contextlib.suppress(FileNotFoundError):
                    st = path.stat()
                    files.append((st.st_mtime, st.st_size, path))
            total = sum(size for _, size, _ in files)
            if total <= self.cache_max_bytes:
                self._cache_added = total - self.cache_max_bytes * 3 // 4
                return
            recent = time.time() - CACHE_KEEP_S
            for mtime, size, path in sorted(files, key=lambda f: f[0]):
                if total <= self.cache_max_bytes * 3 // 4 or mtime > recent:
                    break
                path.unlink(missing_ok=True)
                total -= size
            self._cache_added = max(total - self.cache_max_bytes * 3 // 4, 0)

    def _get_object(self, key: str) -> Any:
        object_key = self.object_key(key)
        try:
            return self.client.get_object(Bucket=self.bucket, Key=object_key)
        except self.client.exceptions.NoSuchKey as exc:
            raise ArtifactNotFoundError(key) from exc

    def get(self, key: str) -> bytes:
        where = parse_key(key)
        if where.size is not None:
            return b"".join(self.chunks(key))
        cached = self._cached(key)
        if cached is not None:
            with contextlib.suppress(FileNotFoundError):  # removed by the bound meanwhile
                return cached.read_bytes()
        body = self._get_object(key)["Body"]
        with body:
            data: bytes = body.read()
        return data

    def chunks(self, key: str) -> Iterator[bytes]:
        where = parse_key(key)
        if where.size is not None:
            # A slice: its whole blob (a stage's artifacts) into the cache, where the job's
            # other artifacts are then read without a request (and which the bound spares, as
            # local_path has just used it).
            return _open_slice(self.local_path(where.blob), where, key)
        cached = self._cached(key)
        if cached is not None:
            with contextlib.suppress(FileNotFoundError):
                return _read_chunks(cached.open("rb"))
        return _read_chunks(self._get_object(key)["Body"])

    def exists(self, key: str) -> bool:
        if not is_blob_key(key):
            return False
        from botocore.exceptions import ClientError

        try:
            self.client.head_object(Bucket=self.bucket, Key=self.object_key(key))
        except ClientError as exc:
            if exc.response.get("Error", {}).get("Code") in ("404", "NoSuchKey", "NotFound"):
                return False
            raise
        return True

    def check(self) -> None:
        self.client.head_bucket(Bucket=self.bucket)

    def local_path(self, key: str) -> Path:
        cached = self._cached(key) if is_blob_key(key) else None
        if cached is not None:
            return cached
        body = self._get_object(key)["Body"]
        with body:
            return self._cache_write(key, _read_chunks(body))


def s3_client(endpoint_url: str | None = None, region: str | None = None) -> Any:
    """A boto3 S3 client. ``endpoint_url`` points at MinIO/Ceph/another S3-compatible server;
    path-style addressing works with all of them. Retries in boto3's standard mode."""
    import boto3
    from botocore.config import Config

    config = Config(
        s3={"addressing_style": "path"},
        retries={"mode": "standard", "max_attempts": 5},
        # Only when the server asks: MinIO and older S3-compatible servers reject the newer
        # default CRC checksums on every request.
        request_checksum_calculation="when_required",
        response_checksum_validation="when_required",
        max_pool_connections=S3_CONNECTIONS,
    )
    return boto3.client("s3", endpoint_url=endpoint_url, region_name=region, config=config)


def preload_s3_client() -> None:
    """Import boto3 and load its S3 service description (over a second of CPU) in a process
    about to fork: each child then makes its own client (``open_store``) in milliseconds. The
    client made here sends nothing, so no connection crosses the fork."""
    s3_client()


def parse_store_url(url: str) -> tuple[str, str]:
    """``s3://bucket/prefix`` -> (bucket, prefix); ValueError naming what is wrong."""
    parsed = urlparse(url)
    if parsed.scheme != "s3" or not _BUCKET.fullmatch(parsed.netloc):
        raise ValueError(
            f"{url!r} is not s3://BUCKET[/PREFIX] (a bucket name: 3-63 of a-z 0-9 . -)"
        )
    if parsed.query or parsed.fragment or parsed.params:
        raise ValueError(f"{url!r}: no query or fragment in an artifact store URL")
    return parsed.netloc, parsed.path.lstrip("/")


def open_store(settings: BaseServiceSettings) -> LocalArtifactStore | S3ArtifactStore:
    """The store the settings name: ``artifact_store = s3://bucket/prefix`` or the local
    ``artifact_dir`` (default: ``data_dir/artifacts``)."""
    url = settings.artifact_store
    if url is None:
        return LocalArtifactStore(settings.artifacts_path)
    bucket, prefix = parse_store_url(url)
    client = s3_client(settings.s3_endpoint_url, settings.s3_region)
    return S3ArtifactStore(
        client,
        bucket,
        prefix,
        cache_dir=settings.data_dir / "s3-cache",
        cache_max_bytes=settings.s3_cache_max_bytes,
    )
