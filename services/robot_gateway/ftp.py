"""FTP transport (ftplib): passive mode, optional explicit FTPS (AUTH TLS, protected data)."""

from __future__ import annotations

import contextlib
import ftplib
import posixpath
import socket
import ssl
from collections.abc import Callable
from typing import TypeVar

from services.robot_gateway.tls import certificate_fingerprint, client_context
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
    TlsPolicy,
    TransportError,
    Unreachable,
    normalise_fingerprint,
)

T = TypeVar("T")


def map_ftp_error(exc: BaseException, during: str) -> TransportError:
    """ftplib/socket failures -> typed errors. ``during`` names the step, for the message."""
    if isinstance(exc, TransportError):
        return exc
    if isinstance(exc, ftplib.error_perm):
        text = str(exc)
        code = text[:3]
        if code == "530":
            return AuthFailed(f"FTP login refused during {during}: {text}")
        if code in ("552", "452"):
            return NoSpace(code, text[4:] or text)
        return Rejected(code, text[4:] or text)
    if isinstance(exc, ftplib.error_temp):
        text = str(exc)
        if text.startswith("452"):
            return NoSpace("452", text[4:])
        return Unreachable(f"FTP temporary failure during {during}: {text}")
    if isinstance(exc, socket.timeout | TimeoutError):
        return TimedOut(f"FTP timed out during {during}")
    if isinstance(exc, EOFError | ConnectionResetError | BrokenPipeError | ftplib.error_reply):
        return ConnectionLost(f"FTP connection lost during {during}: {exc!r}")
    if isinstance(exc, ssl.SSLEOFError | ssl.SSLZeroReturnError):
        return ConnectionLost(f"FTPS connection lost during {during}: {exc}")
    if isinstance(exc, ssl.SSLError):
        return Rejected("tls", f"TLS failure during {during}: {exc}")
    if isinstance(exc, OSError):
        return Unreachable(f"FTP connection failed during {during}: {exc}")
    return ConnectionLost(f"FTP failure during {during}: {exc!r}")


class FtpTransport(ControllerTransport):
    protocol = "ftp"

    def __init__(self, endpoint: Endpoint) -> None:
        super().__init__(endpoint)
        self._ftp: ftplib.FTP | None = None

    def _call(self, during: str, fn: Callable[[], T]) -> T:
        try:
            return fn()
        except (ftplib.Error, OSError, EOFError) as exc:
            raise map_ftp_error(exc, during) from exc

    @property
    def ftp(self) -> ftplib.FTP:
        if self._ftp is None:
            raise ConnectionLost("FTP transport is not connected")
        return self._ftp

    def connect(self) -> None:
        ep = self.endpoint
        pinned = ep.tls.fingerprint_sha256 if ep.ftps else None
        if ep.ftps:
            # A pin is checked by hand after AUTH TLS and before USER/PASS (the certificate
            # cannot be fetched beforehand: explicit FTPS starts in clear text).
            policy = TlsPolicy(verify=False) if pinned else ep.tls
            context = client_context(policy, ep.host, ep.port)
            ftp: ftplib.FTP = ftplib.FTP_TLS(context=context)
        else:
            ftp = ftplib.FTP()
        try:
            ftp.connect(ep.host, ep.port, timeout=ep.connect_timeout_s)
        except (OSError, EOFError, ftplib.Error) as exc:
            # Closed before or during the greeting: the controller is not taking connections.
            err = map_ftp_error(exc, "connect")
            if isinstance(err, ConnectionLost):
                err = Unreachable(err.message)
            raise err from exc
        self._ftp = ftp
        try:
            if ftp.sock is not None:
                ftp.sock.settimeout(ep.io_timeout_s)
            if isinstance(ftp, ftplib.FTP_TLS):
                ftp.auth()
                if pinned:
                    # auth() wrapped the control connection (typed a plain socket) in TLS.
                    sock = ftp.sock
                    der = (
                        sock.getpeercert(binary_form=True)
                        if isinstance(sock, ssl.SSLSocket)
                        else None
                    )
                    actual = certificate_fingerprint(der or b"")
                    if actual != normalise_fingerprint(pinned):
                        raise Rejected(
                            "tls", f"FTPS certificate SHA-256 {actual} is not the pinned one"
                        )
            ftp.login(ep.username, ep.password)
            if isinstance(ftp, ftplib.FTP_TLS):
                ftp.prot_p()
            ftp.set_pasv(True)
        except (ftplib.Error, OSError, EOFError) as exc:
            self.close()
            raise map_ftp_error(exc, "login") from exc
        except TransportError:
            self.close()
            raise

    def close(self) -> None:
        ftp, self._ftp = self._ftp, None
        if ftp is None:
            return
        try:
            ftp.quit()
        except Exception:
            ftp.close()

    @staticmethod
    def _end_data(conn: socket.socket) -> None:
        # A TLS data channel should end with a TLS close; servers (pyftpdlib among them) often
        # just close the socket. Harmless here: every upload is verified by its SHA-256.
        if isinstance(conn, ssl.SSLSocket):
            with contextlib.suppress(ssl.SSLError, OSError):
                conn.unwrap()
        conn.close()

    def put_file(self, path: str, data: bytes) -> None:
        def store() -> None:
            self.ftp.voidcmd("TYPE I")
            conn = self.ftp.transfercmd(f"STOR {path}")
            try:
                conn.sendall(data)
            finally:
                self._end_data(conn)
            self.ftp.voidresp()

        self._call("upload", store)

    def read_file(self, path: str) -> bytes:
        def retrieve() -> bytes:
            self.ftp.voidcmd("TYPE I")
            conn = self.ftp.transfercmd(f"RETR {path}")
            chunks = []
            try:
                while True:
                    try:
                        chunk = conn.recv(65536)
                    except ssl.SSLEOFError:
                        break  # closed without a TLS close; the 226 below says it was whole
                    if not chunk:
                        break
                    chunks.append(chunk)
            finally:
                self._end_data(conn)
            self.ftp.voidresp()
            return b"".join(chunks)

        return self._call("read back", retrieve)

    def rename(self, path: str, new_name: str) -> None:
        target = posixpath.join(posixpath.dirname(path), new_name)
        self._call("rename", lambda: self.ftp.rename(path, target))

    def delete(self, path: str) -> None:
        self._call("delete", lambda: self.ftp.delete(path))

    def list_dir(self, path: str) -> list[RemoteEntry]:
        def listing() -> list[RemoteEntry]:
            try:
                return [
                    RemoteEntry(name, int(facts.get("size", 0)), facts.get("type") == "dir")
                    for name, facts in self.ftp.mlsd(path, facts=["type", "size"])
                    if facts.get("type") in ("file", "dir")
                ]
            except ftplib.error_perm as exc:
                if not str(exc).startswith(("500", "502")):
                    raise
            # Servers without MLSD (older controllers): names only.
            return [RemoteEntry(posixpath.basename(n), -1, False) for n in self.ftp.nlst(path)]

        return self._call("list", listing)

    def make_dir(self, path: str) -> None:
        current = "/" if path.startswith("/") else ""
        for segment in [s for s in path.split("/") if s]:
            current = posixpath.join(current, segment) if current else segment
            try:
                self.ftp.mkd(current)
            except ftplib.error_perm as exc:
                if not str(exc).startswith("550"):  # 550 = exists (or not allowed: seen later)
                    raise map_ftp_error(exc, "mkdir") from exc
            except (OSError, EOFError, ftplib.Error) as exc:
                raise map_ftp_error(exc, "mkdir") from exc

    def status(self) -> ControllerStatus:
        self._call("status", lambda: self.ftp.voidcmd("NOOP"))
        return ControllerStatus(reachable=True)
