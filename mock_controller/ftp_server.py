"""Mocked controller FTP server: pyftpdlib serving the controller's HOME, with its faults."""

from __future__ import annotations

import io
import logging
import socket
import tempfile
import threading
import time
from pathlib import Path
from typing import IO, Any

from pyftpdlib.authorizers import AuthenticationFailed, DummyAuthorizer
from pyftpdlib.filesystems import AbstractedFS
from pyftpdlib.handlers import DTPHandler, FTPHandler
from pyftpdlib.servers import ThreadedFTPServer

from mock_controller.state import MockController

# pyftpdlib logs every command at INFO; the mock's events list is the record tests read.
# A handler of our own also stops pyftpdlib from configuring stderr logging at start.
_ftp_logger = logging.getLogger("pyftpdlib")
_ftp_logger.setLevel(logging.WARNING)
if not _ftp_logger.handlers:
    _ftp_logger.addHandler(logging.NullHandler())


class _Authorizer(DummyAuthorizer):
    controller: MockController

    def validate_authentication(self, username: str, password: str, handler: object) -> None:
        self.controller.record("ftp_login", username)
        if not self.controller.check_credentials(username, password):
            raise AuthenticationFailed("Authentication failed.")


class _CorruptedRead(io.BytesIO):
    def __init__(self, data: bytes, name: str) -> None:
        super().__init__(data)
        self.name = name


class _FileSystem(AbstractedFS):
    controller: MockController

    def open(self, filename: str, mode: str) -> IO[bytes]:
        if "r" in mode and "+" not in mode and self.controller.take("corrupt_readback"):
            with open(filename, "rb") as source:
                data = bytearray(source.read())
            if data:
                data[len(data) // 2] ^= 0xFF
            else:
                data = bytearray(b"\x00")
            return _CorruptedRead(bytes(data), filename)
        return super().open(filename, mode)


class _DataHandler(DTPHandler):
    def handle_read(self) -> None:
        control = self.cmd_channel
        if not getattr(control, "drop_this_upload", False):
            super().handle_read()
            return
        # Keep half of the first chunk, then drop both connections: the partial file stays,
        # as it would on a real disk.
        control.drop_this_upload = False
        try:
            chunk = self.recv(self.ac_in_buffer_size)
        except OSError:
            chunk = b""
        self.file_obj.write(chunk[: max(1, len(chunk) // 2)])
        self.file_obj.flush()
        self.close()
        control.close()

    handle_read_event = handle_read


class _Handler(FTPHandler):
    controller: MockController
    dtp_handler = _DataHandler
    use_sendfile = False
    drop_this_upload = False

    def pre_process_command(self, line: str, cmd: str, arg: str) -> None:
        if self.controller.faults.slow_response_s:
            time.sleep(self.controller.faults.slow_response_s)
        super().pre_process_command(line, cmd, arg)

    def ftp_STOR(self, file: str, mode: str = "w") -> str | None:
        if self.controller.faults.disk_full:
            self.respond("552 Requested file action aborted. Exceeded storage allocation.")
            return None
        self.drop_this_upload = self.controller.take("drop_mid_upload")
        self.controller.record("ftp_stor", file)
        return super().ftp_STOR(file, mode)


class _Server(ThreadedFTPServer):
    controller: MockController

    def handle_accepted(self, sock: socket.socket, addr: tuple[Any, ...]) -> None:
        if self.controller.take("refuse_connections"):
            sock.close()  # closed before the greeting
            return
        super().handle_accepted(sock, addr)


class MockFtpServer:
    """``start()`` binds 127.0.0.1 on a free port (or ``port``) and serves in a thread.

    ``tls=True``: explicit FTPS (AUTH TLS required, protected data channel) with a self-signed
    certificate made in ``cert_dir``; ``fingerprint`` is its SHA-256. Needs pyOpenSSL
    (pyftpdlib's TLS handler).
    """

    def __init__(
        self,
        controller: MockController,
        host: str = "127.0.0.1",
        port: int = 0,
        tls: bool = False,
        cert_dir: Path | None = None,
    ):
        authorizer = type("Authorizer", (_Authorizer,), {"controller": controller})()
        authorizer.add_user(
            controller.username, controller.password, str(controller.home), perm="elradfmwMT"
        )
        filesystem = type("FileSystem", (_FileSystem,), {"controller": controller})
        bases: tuple[type, ...] = (_Handler,)
        extra: dict[str, object] = {}
        self.fingerprint: str | None = None
        if tls:
            from pyftpdlib.handlers import TLS_DTPHandler, TLS_FTPHandler

            from mock_controller.certs import make_self_signed

            cert_dir = cert_dir or Path(tempfile.mkdtemp(prefix="mock-ftps-"))
            cert, key, self.fingerprint = make_self_signed(cert_dir, "mock-ftps")
            bases = (_Handler, TLS_FTPHandler)
            extra = {
                "certfile": str(cert),
                "keyfile": str(key),
                "tls_control_required": True,
                "tls_data_required": True,
                "dtp_handler": type("DataHandler", (_DataHandler, TLS_DTPHandler), {}),
            }
        handler = type(
            "Handler",
            bases,
            {
                **extra,
                "controller": controller,
                "authorizer": authorizer,
                "abstracted_fs": filesystem,
                "banner": "mocked ABB controller FTP",
                # pyftpdlib waits 3 s after a failed login; a short pause keeps tests quick.
                "auth_failed_timeout": 0.1,
                "passive_ports": None,
            },
        )
        self.controller = controller
        self._server = _Server((host, port), handler)
        self._server.controller = controller
        self.host, self.port = self._server.address[:2]
        self._thread: threading.Thread | None = None

    def start(self) -> MockFtpServer:
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="mock-ftp", daemon=True)
        self._thread.start()
        return self

    def _serve(self) -> None:
        # Poll in short non-blocking rounds and close in this same thread: closing the
        # sockets from another thread under a blocking poll raises EBADF.
        while not self._stop.is_set():
            self._server.serve_forever(timeout=0.1, blocking=False, handle_exit=False)
            self._stop.wait(0.005)
        self._server.close_all()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
