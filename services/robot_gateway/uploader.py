"""The safe upload protocol: nothing half-written on a controller, every attempt recorded.

One attempt:
  1. connect (authenticate), make sure the remote directory exists;
  2. write the module under a temporary name (``NAME.tmp``);
  3. read it back and compare SHA-256; on a mismatch delete it and report ``corrupted``;
  4. delete an older ``NAME.mod`` if there is one, rename the temporary file into place,
     read the final file back and compare again;
  5. with loading enabled (RWS): check RAPID execution is stopped (never load over a running
     program: ``busy``), read the task's module list, take mastership, ``unloadmod`` the
     modules this gateway loaded there for other jobs (each job's module has its own global
     ``PROC main``: two in one task clash), ``loadmod`` with replace, release mastership always.
On any failure the temporary file is deleted when the connection still allows it; a later
attempt overwrites it in any case, so the final name only ever holds a verified module.

Transient errors (``TransportError.transient``) are retried with exponential backoff and
jitter; auth failures and rejections fail at once with the controller's message.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import hashlib
import random
import re
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from typing import Any

from services.common import paths
from services.robot_gateway.transport import (
    AuthFailed,
    Busy,
    ControllerTransport,
    Corrupted,
    NotSupported,
    TransportError,
)


@dataclass(frozen=True)
class RetryPolicy:
    """Backoff for transient failures: delay n = min(max, base * 2**(n-1)), jittered.

    max_attempts : attempts in all, the first included.
    jitter : fraction of the delay drawn at random (0.5 = between 50 % and 100 %), so many
        uploads failing together do not retry in lockstep.
    """

    max_attempts: int = 5
    base_delay_s: float = 1.0
    max_delay_s: float = 30.0
    jitter: float = 0.5

    def delay(self, attempt: int, rng: random.Random) -> float:
        capped = min(self.max_delay_s, self.base_delay_s * 2 ** (attempt - 1))
        return capped * (1.0 - self.jitter * rng.random())


@dataclass(frozen=True)
class UploadTarget:
    """Where a module goes on one controller (from its record).

    owned_module_prefix, owned_modules : which modules loaded in the task are this gateway's
        own, to unload before loading another job's module (see :func:`is_gateway_module`);
        an empty prefix unloads nothing.
    """

    controller: str
    protocol: str
    remote_dir: str
    rapid_task: str = "T_ROB1"
    load: bool = False
    owned_module_prefix: str = ""
    owned_modules: frozenset[str] = frozenset()


_PART_SUFFIX = re.compile(r"_P\d\d")  # the RAPID writer's part modules: <main>_P01, ...


def is_gateway_module(name: str, prefix: str, owned_mains: Iterable[str]) -> bool:
    """True for a loaded module this gateway may unload: its name starts with ``prefix`` AND
    it is one of ``owned_mains`` (main modules the gateway loaded, from its upload records) or
    a part ``<main>_Pnn`` of one (the main loads its parts itself and may have been stopped
    before unloading them). Anything else (system modules, a person's module, even one named
    with the prefix) is never touched. RAPID names are case-insensitive."""
    upper = name.upper()
    if not prefix or not upper.startswith(prefix.upper()):
        return False
    mains = {main.upper() for main in owned_mains}
    if upper in mains:
        return True
    return _PART_SUFFIX.fullmatch(upper[-4:]) is not None and upper[:-4] in mains


@dataclass
class AttemptRecord:
    """One attempt, as stored in the ``uploads`` table."""

    attempt: int
    protocol: str
    remote_path: str
    sha256: str
    bytes: int
    started_at: dt.datetime
    duration_s: float = 0.0
    result: str = "ok"  # ok | retrying | failed
    error_kind: str | None = None
    error: str | None = None
    controller_answer: str | None = None


@dataclass
class UploadOutcome:
    ok: bool
    remote_path: str
    sha256: str
    attempts: list[AttemptRecord] = field(default_factory=list)
    error_kind: str | None = None
    error: str | None = None
    loaded: bool = False


def sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


@contextlib.contextmanager
def no_lock() -> Iterator[None]:
    yield


@dataclass(frozen=True)
class PreparedFile:
    name: str
    final_path: str
    temp_path: str
    data: bytes
    sha256: str


def prepare(modules: Sequence[tuple[str, str]], target: UploadTarget) -> list[PreparedFile]:
    """Checks done before anything is sent; ``modules`` = (module name, text), main first.

    Raises UnsafePathError for a module name that is not a RAPID identifier, a text whose
    MODULE header names another module, a bad task name or a remote directory that could
    escape.
    """
    if not modules:
        raise paths.UnsafePathError("no module to upload")
    paths.check_rapid_identifier(target.rapid_task, what="RAPID task")
    prepared = []
    for name, text in modules:
        paths.check_rapid_identifier(name)
        declared = paths.module_name_of(text)
        if declared != name:
            raise paths.UnsafePathError(
                f"the module text declares MODULE {declared!r}, not {name!r}"
            )
        final_path, temp_path = paths.module_paths(target.remote_dir, name)
        data = text.encode("utf-8")
        prepared.append(PreparedFile(name, final_path, temp_path, data, sha256_hex(data)))
    return prepared


def _put_verified(transport: ControllerTransport, remote_dir: str, file: PreparedFile) -> None:
    """Steps 2-4 for one file."""
    final_name = file.final_path.rsplit("/", 1)[-1]
    try:
        transport.put_file(file.temp_path, file.data)
        if sha256_hex(transport.read_file(file.temp_path)) != file.sha256:
            raise Corrupted(f"read-back of {file.temp_path} differs from the module sent")
        if any(e.name == final_name for e in transport.list_dir(remote_dir or ".")):
            transport.delete(file.final_path)
        transport.rename(file.temp_path, final_name)
    except TransportError:
        with contextlib.suppress(TransportError):
            transport.delete(file.temp_path)
        raise
    if sha256_hex(transport.read_file(file.final_path)) != file.sha256:
        with contextlib.suppress(TransportError):
            transport.delete(file.final_path)
        raise Corrupted(f"read-back of {file.final_path} after the rename differs")


def _one_attempt(
    transport: ControllerTransport,
    target: UploadTarget,
    files: Sequence[PreparedFile],
    answers: list[str],
) -> None:
    """Steps 1-5 on an open transport; the controller's unload/load answers go to ``answers``
    (also when a later step fails, so the record says what was unloaded).

    Part modules go first and the main module last, so the main never names a part that is
    not there yet; only the main is loaded (it loads its parts itself).
    """
    remote_dir = paths.check_remote_dir(target.remote_dir)
    if remote_dir not in ("", "/"):
        transport.make_dir(remote_dir)
    for file in [*files[1:], files[0]]:
        _put_verified(transport, remote_dir, file)
    if not target.load:
        return
    if not transport.can_load:
        raise NotSupported(f"{transport.protocol} cannot load modules; turn loading off")
    state = transport.execution_state()
    if state != "stopped":
        raise Busy(f"RAPID execution is {state}; not loading over a running program")
    main = files[0].name
    stale = []
    if target.owned_module_prefix:
        # The module being loaded is replaced by loadmod itself; only other jobs' go.
        stale = [
            name
            for name in transport.list_modules(target.rapid_task)
            if name.upper() != main.upper()
            and is_gateway_module(name, target.owned_module_prefix, {*target.owned_modules, main})
        ]
    transport.request_mastership()
    try:
        for name in stale:
            answers.append(transport.unload_module(name, target.rapid_task))
        answers.append(transport.load_module(files[0].final_path, target.rapid_task, replace=True))
    finally:
        with contextlib.suppress(TransportError):
            transport.release_mastership()


def upload_module(
    connect: Callable[[], ControllerTransport],
    target: UploadTarget,
    module_name: str,
    text: str,
    **kwargs: Any,
) -> UploadOutcome:
    """:func:`upload_modules` for a program of one module."""
    return upload_modules(connect, target, [(module_name, text)], **kwargs)


def upload_modules(
    connect: Callable[[], ControllerTransport],
    target: UploadTarget,
    modules: Sequence[tuple[str, str]],
    *,
    policy: RetryPolicy | None = None,
    lock: Callable[[], AbstractContextManager[object]] = no_lock,
    on_attempt: Callable[[AttemptRecord], None] | None = None,
    sleep: Callable[[float], None] = time.sleep,
    rng: random.Random | None = None,
) -> UploadOutcome:
    """Upload (and load) a program: (name, text) pairs, main module first. Retries
    transient failures. Never raises a TransportError: the outcome and its attempt records
    say what happened. Raises UnsafePathError before anything is sent for unsafe names."""
    policy = policy or RetryPolicy()
    rng = rng or random.Random()
    files = prepare(modules, target)
    main = files[0]
    total = sum(len(f.data) for f in files)
    outcome = UploadOutcome(ok=False, remote_path=main.final_path, sha256=main.sha256)
    for attempt in range(1, policy.max_attempts + 1):
        record = AttemptRecord(
            attempt=attempt,
            protocol=target.protocol,
            remote_path=main.final_path,
            sha256=main.sha256,
            bytes=total,
            started_at=dt.datetime.now(dt.UTC),
        )
        start = time.perf_counter()
        error: TransportError | None = None
        answers: list[str] = []
        try:
            with lock():
                transport = connect()
                with transport:
                    _one_attempt(transport, target, files, answers)
        except TransportError as exc:
            error = exc
        record.controller_answer = "; ".join(answers) or None
        record.duration_s = time.perf_counter() - start
        if error is None:
            record.result = "ok"
            outcome.ok, outcome.loaded = True, target.load
            outcome.error_kind = outcome.error = None
        else:
            retry = error.transient and attempt < policy.max_attempts
            record.result = "retrying" if retry else "failed"
            record.error_kind, record.error = error.kind, str(error)
            outcome.error_kind, outcome.error = error.kind, str(error)
        outcome.attempts.append(record)
        if on_attempt is not None:
            on_attempt(record)
        if error is None:
            return outcome
        if record.result == "failed":
            if not isinstance(error, AuthFailed):  # with bad credentials nothing was written
                _remove_temps(connect, [f.temp_path for f in files])
            return outcome
        sleep(policy.delay(attempt, rng))
    return outcome


def _remove_temps(connect: Callable[[], ControllerTransport], temp_paths: list[str]) -> None:
    """After the last failed attempt: delete partial temporary files a dropped connection may
    have left (best effort; the next upload of the module overwrites them anyway)."""
    with contextlib.suppress(TransportError):
        transport = connect()
        with transport:
            for temp_path in temp_paths:
                with contextlib.suppress(TransportError):
                    transport.delete(temp_path)
