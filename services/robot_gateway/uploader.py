"""The safe upload protocol: nothing half-written on a controller, every attempt recorded.

One attempt:
  1. connect (authenticate), make sure the remote directory exists;
  2. write the module under a temporary name (``NAME.tmp``);
  3. read it back and compare SHA-256; on a mismatch delete it and report ``corrupted``;
  4. delete an older ``NAME.mod`` if there is one, rename the temporary file into place,
     read the final file back and compare again;
  5. with loading enabled (RWS): check RAPID execution is stopped (never load over a running
     program: ``busy``), take mastership, ``loadmod`` with replace, release mastership always.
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
import time
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager
from dataclasses import dataclass, field

from services.robot_gateway import paths
from services.robot_gateway.transport import (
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
    """Where a module goes on one controller (from its record)."""

    controller: str
    protocol: str
    remote_dir: str
    rapid_task: str = "T_ROB1"
    load: bool = False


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


def prepare(module_name: str, text: str, target: UploadTarget) -> tuple[str, str, bytes]:
    """Checks done before anything is sent: (final path, temp path, bytes).

    Raises UnsafePathError for a module name that is not a RAPID identifier, a text whose
    MODULE header names another module, or a remote directory that could escape.
    """
    paths.check_rapid_identifier(module_name)
    declared = paths.module_name_of(text)
    if declared != module_name:
        raise paths.UnsafePathError(
            f"the module text declares MODULE {declared!r}, not {module_name!r}"
        )
    paths.check_rapid_identifier(target.rapid_task, what="RAPID task")
    final_path, temp_path = paths.module_paths(target.remote_dir, module_name)
    return final_path, temp_path, text.encode("utf-8")


def _one_attempt(
    transport: ControllerTransport,
    target: UploadTarget,
    final_path: str,
    temp_path: str,
    data: bytes,
    digest: str,
) -> str | None:
    """Steps 1-5 on an open transport; returns the controller's load answer (or None)."""
    remote_dir = paths.check_remote_dir(target.remote_dir)
    final_name = final_path.rsplit("/", 1)[-1]
    if remote_dir not in ("", "/"):
        transport.make_dir(remote_dir)
    try:
        transport.put_file(temp_path, data)
        if sha256_hex(transport.read_file(temp_path)) != digest:
            raise Corrupted(f"read-back of {temp_path} differs from the module sent")
        listing_dir = remote_dir or "."
        if any(e.name == final_name for e in transport.list_dir(listing_dir)):
            transport.delete(final_path)
        transport.rename(temp_path, final_name)
    except TransportError:
        with contextlib.suppress(TransportError):
            transport.delete(temp_path)
        raise
    if sha256_hex(transport.read_file(final_path)) != digest:
        with contextlib.suppress(TransportError):
            transport.delete(final_path)
        raise Corrupted(f"read-back of {final_path} after the rename differs")
    if not target.load:
        return None
    if not transport.can_load:
        raise NotSupported(f"{transport.protocol} cannot load modules; turn loading off")
    state = transport.execution_state()
    if state != "stopped":
        raise Busy(f"RAPID execution is {state}; not loading over a running program")
    transport.request_mastership()
    try:
        return transport.load_module(final_path, target.rapid_task, replace=True)
    finally:
        with contextlib.suppress(TransportError):
            transport.release_mastership()


def upload_module(
    connect: Callable[[], ControllerTransport],
    target: UploadTarget,
    module_name: str,
    text: str,
    *,
    policy: RetryPolicy | None = None,
    lock: Callable[[], AbstractContextManager[object]] = no_lock,
    on_attempt: Callable[[AttemptRecord], None] | None = None,
    sleep: Callable[[float], None] = time.sleep,
    rng: random.Random | None = None,
) -> UploadOutcome:
    """Upload (and load) one module, retrying transient failures. Never raises a
    TransportError: the outcome and its attempt records say what happened. Raises
    UnsafePathError before anything is sent when the names are unsafe."""
    policy = policy or RetryPolicy()
    rng = rng or random.Random()
    final_path, temp_path, data = prepare(module_name, text, target)
    digest = sha256_hex(data)
    outcome = UploadOutcome(ok=False, remote_path=final_path, sha256=digest)
    for attempt in range(1, policy.max_attempts + 1):
        record = AttemptRecord(
            attempt=attempt,
            protocol=target.protocol,
            remote_path=final_path,
            sha256=digest,
            bytes=len(data),
            started_at=dt.datetime.now(dt.UTC),
        )
        start = time.perf_counter()
        error: TransportError | None = None
        try:
            with lock():
                transport = connect()
                with transport:
                    record.controller_answer = _one_attempt(
                        transport, target, final_path, temp_path, data, digest
                    )
        except TransportError as exc:
            error = exc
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
            _remove_temp(connect, temp_path)
            return outcome
        sleep(policy.delay(attempt, rng))
    return outcome


def _remove_temp(connect: Callable[[], ControllerTransport], temp_path: str) -> None:
    """After the last failed attempt: delete a partial temporary file a dropped connection may
    have left (best effort; the next upload of this module overwrites it anyway)."""
    with contextlib.suppress(TransportError):
        transport = connect()
        with transport:
            transport.delete(temp_path)
