"""A multipart/form-data body streamed straight into the artifact store.

Starlette's form parser spools each file to a temporary file that the route then reads back,
hashes and writes again. Here python-multipart's push parser feeds the file parts to store
writers as the body arrives: every byte is read once, hashed once and written once. The pieces
are as large as the server's reads (~64 KB), so hashing and writing one in the event loop takes
about 0.1 ms, less than handing it to a thread would (measured: 12 % less CPU per upload); the
one slow step, making the blob durable, happens at commit, in the thread that commits the job.
A file's name is checked when its part headers arrive, before its bytes are read; a file over
the limit stops the upload at the limit, and its points are counted as they pass
(:class:`aligner_engine.io.PointCounter`) so a model or curve over its point limit is refused
when its part ends. Whatever goes wrong, staged bytes are discarded: nothing half-written
remains.

Strict on purpose (a form is a contract with the MES, not a guess): each field may come once,
text is UTF-8 (a ``charset`` other than UTF-8 or ASCII, on the body or on a part, is refused),
and a file name with control or invisible formatting characters (NUL, bidi overrides) is
refused rather than repaired; its directory part, if a client sends one, is dropped. Other
characters are kept as sent (``<`` and ``&`` are legal in a file name): whatever shows a name
escapes it.
"""

from __future__ import annotations

import codecs
import unicodedata
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

from python_multipart.exceptions import FormParserError
from python_multipart.multipart import MultipartParser, parse_options_header
from starlette.concurrency import run_in_threadpool
from starlette.requests import Request

from aligner_engine.errors import InputTooLargeError
from aligner_engine.io import InputLimits, PointCounter, check_point_count
from services.api.problems import ProblemError
from services.common.storage import ArtifactStore, BlobTooLargeError, BlobWriter
from services.jobs.submission import InputFile

MAX_FIELD_BYTES = 64 * 1024
MAX_FIELDS = 64
MAX_FILENAME_CHARS = 255  # the jobs table's column
TEXT_CHARSETS = ("utf-8", "ascii")  # codecs' names of what a form's text may be sent in
_PART_HEADERS = (b"content-disposition", b"content-type")  # the part headers read
# Multipart overhead allowed on top of the files when checking Content-Length.
MULTIPART_SLACK = 1024 * 1024

# A file part's name check: returns its media type, or raises ProblemError (415).
FileCheck = Callable[[str, str], str]


@dataclass
class ReceivedForm:
    """The text fields and the staged files of one body."""

    fields: dict[str, str] = field(default_factory=dict)
    files: dict[str, InputFile] = field(default_factory=dict)

    def discard(self) -> None:
        """Drop every staged file that was not committed (no-op for committed ones)."""
        for staged in self.files.values():
            staged.blob.discard()


@dataclass
class _Part:
    name: str = ""
    blob: BlobWriter | None = None
    counter: PointCounter | None = None
    text: bytearray = field(default_factory=bytearray)


def _charset(value: bytes, where: str) -> None:
    """Refuse (415) a declared charset other than UTF-8 or ASCII: a value decoded in a charset
    the client picks (UTF-7) could mean what a UTF-8 check never sees."""
    name = value.decode("latin-1").strip().strip('"')
    try:
        known = codecs.lookup(name).name
    except LookupError:
        known = ""
    if known not in TEXT_CHARSETS:
        raise ProblemError(
            415, "unsupported-charset", f"{where}: charset {name!r} is not supported; send UTF-8"
        )


def display_filename(raw: str, field: str) -> str:
    """The name to keep for a file part: its last path component, or a 422 naming ``field``
    when it is empty, too long, or holds control or invisible formatting characters."""
    name = raw.replace("\\", "/").rsplit("/", 1)[-1].strip()
    bad = next((ch for ch in name if unicodedata.category(ch) in ("Cc", "Cf")), None)
    if bad is not None:
        what = "control" if unicodedata.category(bad) == "Cc" else "invisible formatting"
        raise ProblemError(
            422,
            "invalid-filename",
            f"{field} file name holds the {what} character U+{ord(bad):04X}; rename the file",
        )
    if not name:
        raise ProblemError(422, "invalid-filename", f"{field} file has no name")
    if len(name) > MAX_FILENAME_CHARS:
        raise ProblemError(
            422,
            "invalid-filename",
            f"{field} file name is longer than {MAX_FILENAME_CHARS} characters",
        )
    return name


class _Receiver:
    def __init__(
        self,
        store: ArtifactStore,
        file_fields: dict[str, FileCheck],
        max_file_bytes: int,
        point_kinds: Mapping[str, str],
        limits: InputLimits,
    ) -> None:
        self.store = store
        self.file_fields = file_fields
        self.max_file_bytes = max_file_bytes
        self.point_kinds = point_kinds
        self.limits = limits
        self.form = ReceivedForm()
        self.part = _Part()
        self.header_name = bytearray()
        self.header_value = bytearray()
        self.headers: dict[bytes, bytes] = {}
        self.seen: set[str] = set()
        self.ended = False
        self.field_count = 0

    # python-multipart callbacks (synchronous, called from ``parser.write``).

    def on_part_begin(self) -> None:
        self.part = _Part()
        self.headers = {}

    def on_header_field(self, data: bytes, start: int, end: int) -> None:
        self.header_name += data[start:end]

    def on_header_value(self, data: bytes, start: int, end: int) -> None:
        self.header_value += data[start:end]

    def on_header_end(self) -> None:
        name = bytes(self.header_name).lower()
        if name in _PART_HEADERS:
            self.headers[name] = bytes(self.header_value)
        self.header_name.clear()
        self.header_value.clear()

    def on_headers_finished(self) -> None:
        _, options = parse_options_header(self.headers.get(b"content-disposition", b""))
        if b"name" not in options:
            raise ProblemError(400, "malformed-multipart", "a part has no Content-Disposition name")
        name = self._decode(options[b"name"])
        self.part.name = name
        self.field_count += 1
        if self.field_count > MAX_FIELDS:
            raise ProblemError(422, "too-many-fields", f"more than {MAX_FIELDS} form fields")
        repeated = name in self.seen
        self.seen.add(name)
        if b"filename" not in options:
            if name in self.file_fields:
                raise ProblemError(422, "not-a-file", f"{name} must be sent as a file")
            if repeated:
                raise ProblemError(
                    422, "duplicate-field", f"{name} given twice; send each field once"
                )
            _, params = parse_options_header(self.headers.get(b"content-type", b""))
            if b"charset" in params:
                _charset(params[b"charset"], f"field {name}")
            return
        check = self.file_fields.get(name)
        if check is None:
            expected = " and ".join(self.file_fields)
            raise ProblemError(
                422, "unexpected-file", f"unexpected file field {name!r}; the files are {expected}"
            )
        if repeated:
            raise ProblemError(422, "duplicate-file", f"{name} file given twice")
        filename = display_filename(self._decode(options[b"filename"]), name)
        media_type = check(name, filename)
        self.part.blob = self.store.writer(max_bytes=self.max_file_bytes)
        if name in self.point_kinds:
            self.part.counter = PointCounter(filename)
        self.form.files[name] = InputFile(filename, media_type, self.part.blob)

    def on_part_data(self, data: bytes, start: int, end: int) -> None:
        part = self.part
        if part.blob is None:
            if len(part.text) + end - start > MAX_FIELD_BYTES:
                raise ProblemError(
                    413, "field-too-large", f"{part.name} is longer than {MAX_FIELD_BYTES} bytes"
                )
            part.text += data[start:end]
            return
        piece = memoryview(data)[start:end]  # a view: no copy
        if part.counter is not None:
            part.counter.feed(piece)
        try:
            part.blob.write(piece)
        except BlobTooLargeError as exc:
            raise ProblemError(
                413,
                "upload-too-large",
                f"{part.name} file is larger than the limit of {exc.limit} bytes",
            ) from exc

    def on_part_end(self) -> None:
        part = self.part
        if part.blob is None:
            # An empty value means "not given", as FastAPI's form fields read it.
            value = self._decode(bytes(part.text))
            if value != "":
                self.form.fields[part.name] = value
            return
        counter = part.counter
        count = counter.count if counter is not None else None
        if counter is None or count is None:
            return
        try:
            check_point_count(count, counter.name, self.point_kinds[part.name], self.limits)
        except InputTooLargeError as exc:
            raise ProblemError(
                422,
                "too-many-points",
                f"{part.name} file {exc}",
                errors=[{"field": part.name, "message": str(exc), "type": "too_many_points"}],
            ) from exc

    def on_end(self) -> None:
        self.ended = True

    # helpers

    def _decode(self, raw: bytes) -> str:
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise ProblemError(422, "invalid-encoding", "a form value is not valid UTF-8") from exc


async def receive_form(
    request: Request,
    store: ArtifactStore,
    *,
    file_fields: dict[str, FileCheck],
    max_file_bytes: int,
    point_kinds: Mapping[str, str] | None = None,
    limits: InputLimits | None = None,
) -> ReceivedForm:
    """Parse ``request``'s multipart body: text fields into ``fields``, the files named in
    ``file_fields`` staged in ``store`` (uncommitted; the caller commits or discards them).
    ``point_kinds`` names the file fields whose points are counted against ``limits``
    (field -> "model" or "curve").

    Raises ProblemError: 415 not multipart or a charset other than UTF-8, 400 malformed or
    truncated, 413 a body whose Content-Length exceeds what the files may total (before
    reading it), a file over ``max_file_bytes`` or an oversize field, 415/422 from the file
    checks, 422 an empty file, a file over its point limit, a field given twice or a file name
    refused by :func:`display_filename`.
    """
    max_body = len(file_fields) * max_file_bytes + MULTIPART_SLACK
    length = request.headers.get("content-length", "")
    if length.isdigit() and int(length) > max_body:
        raise ProblemError(
            413, "upload-too-large", f"request body is larger than the limit of {max_body} bytes"
        )
    content_type, params = parse_options_header(request.headers.get("content-type"))
    if content_type != b"multipart/form-data" or not params.get(b"boundary"):
        raise ProblemError(
            415, "unsupported-media-type", "the body must be multipart/form-data with a boundary"
        )
    if b"charset" in params:
        _charset(params[b"charset"], "the body")
    receiver = _Receiver(
        store, file_fields, max_file_bytes, point_kinds or {}, limits or InputLimits()
    )
    parser = MultipartParser(
        params[b"boundary"],
        {
            "on_part_begin": receiver.on_part_begin,
            "on_part_data": receiver.on_part_data,
            "on_part_end": receiver.on_part_end,
            "on_header_field": receiver.on_header_field,
            "on_header_value": receiver.on_header_value,
            "on_header_end": receiver.on_header_end,
            "on_headers_finished": receiver.on_headers_finished,
            "on_end": receiver.on_end,
        },
    )
    try:
        async for chunk in request.stream():
            if store.remote:  # a part going up to S3 must not stall the event loop
                await run_in_threadpool(parser.write, chunk)
            else:
                parser.write(chunk)
        if not receiver.ended:
            raise ProblemError(
                400, "malformed-multipart", "the body ended before the closing multipart boundary"
            )
        for name, staged in receiver.form.files.items():
            if staged.blob.size == 0:
                raise ProblemError(422, "empty-file", f"{name} file is empty")
    except FormParserError as exc:
        receiver.form.discard()
        raise ProblemError(
            400, "malformed-multipart", f"the multipart body is malformed: {exc}"
        ) from exc
    except BaseException:
        receiver.form.discard()
        raise
    return receiver.form
