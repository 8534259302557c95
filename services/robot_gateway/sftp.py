"""SFTP transport (paramiko), for cell PCs or controllers that offer it.

The host key is checked before the password is sent: against a pinned SHA-256 fingerprint
(``TlsPolicy.fingerprint_sha256``, hex of the key blob), or accepted as-is only when the
record says insecure (``verify=False``). There is no known_hosts file on a gateway.
"""

from __future__ import annotations

import contextlib
import errno
import functools
import hashlib
import io
import posixpath
import socket
import stat
from collections.abc import Callable
from typing import TypeVar

import paramiko

from services.robot_gateway.transport import (
    AuthFailed,
    ConnectionLost,
    ControllerStatus,
    ControllerTransport,
    Endpoint,
    NoSpace,
    Rejected,
    RemoteEntry,
    TimedOut,
    TransportError,
    Unreachable,
    normalise_fingerprint,
)

T = TypeVar("T")


def host_key_fingerprint(key: paramiko.PKey) -> str:
    return hashlib.sha256(key.asbytes()).hexdigest()


def map_sftp_error(exc: BaseException, during: str) -> TransportError:
    if isinstance(exc, TransportError):
        return exc
    if isinstance(exc, paramiko.AuthenticationException):
        return AuthFailed(f"SFTP login refused during {during}")
    if isinstance(exc, socket.timeout | TimeoutError):
        return TimedOut(f"SFTP timed out during {during}")
    if isinstance(exc, FileNotFoundError):
        return Rejected("no_such_file", f"{during}: {exc.strerror or exc}")
    if isinstance(exc, PermissionError):
        return Rejected("permission_denied", f"{during}: {exc.strerror or exc}")
    if isinstance(exc, OSError) and exc.errno == errno.ENOSPC:
        return NoSpace("no_space", f"{during}: no space left on the device")
    if isinstance(exc, paramiko.SSHException | EOFError | ConnectionResetError):
        return ConnectionLost(f"SFTP connection lost during {during}: {exc}")
    if isinstance(exc, OSError) and exc.errno is None:
        # SSH_FX_FAILURE: paramiko gives no errno. A failed write on a connected session is
        # what a full disk looks like on OpenSSH and on our mock.
        if during == "upload":
            return NoSpace("failure", f"{during}: {exc}")
        return Rejected("failure", f"{during}: {exc}")
    if isinstance(exc, OSError):
        return Unreachable(f"SFTP connection failed during {during}: {exc}")
    return ConnectionLost(f"SFTP failure during {during}: {exc!r}")


class SftpTransport(ControllerTransport):
    protocol = "sftp"

    def __init__(self, endpoint: Endpoint) -> None:
        super().__init__(endpoint)
        self._transport: paramiko.Transport | None = None
        self._sftp: paramiko.SFTPClient | None = None

    @property
    def sftp(self) -> paramiko.SFTPClient:
        if self._sftp is None:
            raise ConnectionLost("SFTP transport is not connected")
        return self._sftp

    def _call(self, during: str, fn: Callable[[], T]) -> T:
        try:
            return fn()
        except (OSError, EOFError, paramiko.SSHException) as exc:
            # paramiko reports a dead session as an errno-less OSError ("Socket is closed"),
            # the same shape as a server's SSH_FX_FAILURE: the transport tells them apart.
            if self._transport is None or not self._transport.is_active():
                raise ConnectionLost(f"SFTP connection lost during {during}: {exc}") from exc
            raise map_sftp_error(exc, during) from exc

    def connect(self) -> None:
        ep = self.endpoint
        try:
            sock = socket.create_connection((ep.host, ep.port), timeout=ep.connect_timeout_s)
        except OSError as exc:
            raise Unreachable(f"SFTP connection to {ep.host}:{ep.port} failed: {exc}") from exc
        transport = paramiko.Transport(sock)
        self._transport = transport
        try:
            transport.start_client(timeout=ep.connect_timeout_s)
            key = transport.get_remote_server_key()
            fingerprint = host_key_fingerprint(key)
            pinned = ep.tls.fingerprint_sha256
            if pinned and fingerprint != normalise_fingerprint(pinned):
                raise Rejected(
                    "host_key", f"SSH host key SHA-256 {fingerprint} is not the pinned one"
                )
            if not pinned and ep.tls.verify:
                raise Rejected(
                    "host_key",
                    f"SSH host key SHA-256 {fingerprint} is not pinned; pin it or allow insecure",
                )
            transport.auth_password(ep.username, ep.password)
            self._sftp = paramiko.SFTPClient.from_transport(transport)
            if self._sftp is not None:
                self._sftp.get_channel().settimeout(ep.io_timeout_s)
        except (OSError, EOFError, paramiko.SSHException) as exc:
            self.close()
            err = map_sftp_error(exc, "connect")
            if isinstance(err, ConnectionLost):
                err = Unreachable(err.message)
            raise err from exc
        except TransportError:
            self.close()
            raise

    def close(self) -> None:
        sftp, self._sftp = self._sftp, None
        transport, self._transport = self._transport, None
        for closable in (sftp, transport):
            if closable is not None:
                with contextlib.suppress(Exception):
                    closable.close()

    def put_file(self, path: str, data: bytes) -> None:
        self._call("upload", lambda: self.sftp.putfo(io.BytesIO(data), path, confirm=False))

    def read_file(self, path: str) -> bytes:
        buffer = io.BytesIO()
        self._call("read back", lambda: self.sftp.getfo(path, buffer))
        return buffer.getvalue()

    def rename(self, path: str, new_name: str) -> None:
        target = posixpath.join(posixpath.dirname(path), new_name)
        self._call("rename", lambda: self.sftp.rename(path, target))

    def delete(self, path: str) -> None:
        self._call("delete", lambda: self.sftp.remove(path))

    def list_dir(self, path: str) -> list[RemoteEntry]:
        entries = self._call("list", lambda: self.sftp.listdir_attr(path))
        return [
            RemoteEntry(e.filename, int(e.st_size or 0), stat.S_ISDIR(e.st_mode or 0))
            for e in entries
        ]

    def make_dir(self, path: str) -> None:
        current = "/" if path.startswith("/") else ""
        for segment in [s for s in path.split("/") if s]:
            current = posixpath.join(current, segment) if current else segment
            try:
                self.sftp.stat(current)
            except FileNotFoundError:
                self._call("mkdir", functools.partial(self.sftp.mkdir, current))
            except (OSError, EOFError, paramiko.SSHException) as exc:
                raise map_sftp_error(exc, "mkdir") from exc

    def status(self) -> ControllerStatus:
        self._call("status", lambda: self.sftp.listdir_attr("."))
        return ControllerStatus(reachable=True)
