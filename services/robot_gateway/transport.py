"""The one interface every controller transport implements, and the typed errors they raise.

Each transport (FTP, SFTP, RWS 1.0, RWS 2.0) maps its library's failures onto the errors below,
so the uploader decides retry-or-fail on the type alone: ``transient`` errors are retried with
backoff, the others fail the upload at once with the controller's message.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field
from types import TracebackType
from typing import ClassVar


class TransportError(Exception):
    """Base of every transport failure. ``kind`` is the short name stored in upload records."""

    kind: ClassVar[str] = "error"
    transient: ClassVar[bool] = False

    def __init__(self, message: str) -> None:
        super().__init__(message)
        self.message = message


class Unreachable(TransportError):  # noqa: N818 (names of the shared contract)
    """Connection refused, reset before the greeting, DNS failure or connect timeout."""

    kind = "unreachable"
    transient = True


class TimedOut(TransportError):  # noqa: N818 (names of the shared contract)
    """The controller stopped answering in the middle of an exchange."""

    kind = "timeout"
    transient = True


class ConnectionLost(TransportError):  # noqa: N818 (names of the shared contract)
    """The connection dropped in the middle of a transfer."""

    kind = "connection_lost"
    transient = True


class AuthFailed(TransportError):  # noqa: N818 (names of the shared contract)
    """The controller refused the credentials (never retried: retrying can lock accounts)."""

    kind = "auth_failed"


class Rejected(TransportError):  # noqa: N818 (names of the shared contract)
    """The controller refused the request; ``code`` and ``message`` are the controller's own."""

    kind = "rejected"

    def __init__(self, code: str | int, message: str) -> None:
        super().__init__(f"controller rejected the request ({code}): {message}")
        self.code = str(code)
        self.controller_message = message


class NoSpace(Rejected):
    """The controller's disk is full."""

    kind = "no_space"


class Busy(TransportError):  # noqa: N818 (names of the shared contract)
    """The controller cannot take the request now (program running, mastership held, 503)."""

    kind = "busy"
    transient = True


class Corrupted(TransportError):  # noqa: N818 (names of the shared contract)
    """The file read back differs from what was sent."""

    kind = "corrupted"
    transient = True


class NotSupported(TransportError):  # noqa: N818 (names of the shared contract)
    """The protocol cannot do this (e.g. load a module over FTP)."""

    kind = "not_supported"


#: ``kind`` of every transient error: worth another attempt (or a later delivery).
TRANSIENT_KINDS = frozenset(
    cls.kind for cls in (Unreachable, TimedOut, ConnectionLost, Busy, Corrupted)
)


@dataclass(frozen=True)
class TlsPolicy:
    """How a transport checks the controller's certificate (RWS 2.0, FTPS) or host key (SFTP).

    verify : check against the system CAs (or ``ca_file``); False = insecure, accept any.
    fingerprint_sha256 : hex SHA-256 of the certificate (DER) or SSH host key; when set it is
        the only identity accepted, whatever ``verify`` says.
    """

    verify: bool = True
    fingerprint_sha256: str | None = None
    ca_file: str | None = None


@dataclass(frozen=True)
class Endpoint:
    """Where and how to reach one controller. The password never appears in ``repr``."""

    host: str
    port: int
    username: str = ""
    password: str = field(default="", repr=False)
    connect_timeout_s: float = 5.0
    io_timeout_s: float = 30.0
    tls: TlsPolicy = field(default_factory=TlsPolicy)
    ftps: bool = False


@dataclass(frozen=True)
class RemoteEntry:
    name: str
    size: int
    is_dir: bool


@dataclass(frozen=True)
class ControllerStatus:
    """What ``aligner controllers test`` reports. Fields a protocol cannot see are None."""

    reachable: bool
    controller_state: str | None = None  # motoron, motoroff, ...
    execution_state: str | None = None  # running, stopped
    operation_mode: str | None = None  # AUTO, MANR, MANF


def normalise_fingerprint(value: str) -> str:
    """'AB:CD:..' or 'abcd..' -> 'abcd..' (lower-case hex, no separators)."""
    return value.replace(":", "").replace(" ", "").strip().lower()


class ControllerTransport(abc.ABC):
    """One connection to one controller. Use as a context manager: ``with t: t.put_file(...)``.

    Paths are in the transport's own namespace (an FTP path, an RWS file-service path such as
    ``$home/trim/JOB42.mod``), built by :mod:`services.common.paths`.
    """

    protocol: ClassVar[str]
    can_load: ClassVar[bool] = False

    def __init__(self, endpoint: Endpoint) -> None:
        self.endpoint = endpoint

    def __enter__(self) -> ControllerTransport:
        self.connect()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    @abc.abstractmethod
    def connect(self) -> None:
        """Open the connection and authenticate."""

    @abc.abstractmethod
    def close(self) -> None:
        """Close the connection; never raises."""

    @abc.abstractmethod
    def put_file(self, path: str, data: bytes) -> None:
        """Write ``data`` to ``path`` (overwrites)."""

    @abc.abstractmethod
    def read_file(self, path: str) -> bytes: ...

    @abc.abstractmethod
    def rename(self, path: str, new_name: str) -> None:
        """Rename ``path`` to ``new_name`` in the same directory (target must not exist)."""

    @abc.abstractmethod
    def delete(self, path: str) -> None: ...

    @abc.abstractmethod
    def list_dir(self, path: str) -> list[RemoteEntry]: ...

    @abc.abstractmethod
    def make_dir(self, path: str) -> None:
        """Create ``path`` and its parents; no error when it exists."""

    @abc.abstractmethod
    def status(self) -> ControllerStatus: ...

    # Module loading: only RWS transports (can_load = True) implement these.
    def execution_state(self) -> str:
        raise NotSupported(f"{self.protocol} cannot read the RAPID execution state")

    def request_mastership(self) -> None:
        raise NotSupported(f"{self.protocol} has no mastership")

    def release_mastership(self) -> None:
        raise NotSupported(f"{self.protocol} has no mastership")

    def load_module(self, module_path: str, task: str, replace: bool = True) -> str:
        """Load the module file into ``task``; returns the controller's answer (for the record)."""
        raise NotSupported(f"{self.protocol} cannot load modules")

    def unload_module(self, module: str, task: str) -> str:
        """Unload a module from ``task`` (mastership held); returns the controller's answer."""
        raise NotSupported(f"{self.protocol} cannot unload modules")

    def list_modules(self, task: str) -> list[str]:
        raise NotSupported(f"{self.protocol} cannot list modules")
