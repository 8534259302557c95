"""Mocked controller FTP server: pyftpdlib serving the controller's HOME, with its faults."""

from __future__ import annotations

import io
import logging
import threading
import time

from pyftpdlib.authorizers import AuthenticationFailed, DummyAuthorizer
from pyftpdlib.filesystems import AbstractedFS
from pyftpdlib.handlers import DTPHandler, FTPHandler
from pyftpdlib.servers import ThreadedFTPServer

from services.robot_gateway.mock_controller.state import MockController

# pyftpdlib logs every command at INFO; the mock's events list is the record tests read.
# A handler of our own also stops pyftpdlib from configuring stderr logging at start.
_ftp_logger = logging.getLogger("pyftpdlib")
_ftp_logger.setLevel(logging.WARNING)
if not _ftp_logger.handlers:
    _ftp_logger.addHandler(logging.NullHandler())


class _Authorizer(DummyAuthorizer):
    controller: MockController

    def validate_authentication(self, username: str, password: str, handler: object) -> None:
        if not self.controller.check_credentials(username, password):
            raise AuthenticationFailed("Authentication failed.")


class _CorruptedRead(io.BytesIO):
    def __init__(self, data: bytes, name: str) -> None:
        super().__init__(data)
        self.name = name


class _FileSystem(AbstractedFS):
    controller: MockController

    def open(self, filename: str, mode: str):  # type: ignore[override]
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
        super().handle_read()
        control = self.cmd_channel
        if getattr(control, "drop_this_upload", False) and self.tot_bytes_received > 0:
            # Drop after the first bytes landed: the partial file stays, as on a real disk.
            control.drop_this_upload = False
            self.file_obj.flush()
            self.close()
            control.close()


class _Handler(FTPHandler):
    controller: MockController
    dtp_handler = _DataHandler
    use_sendfile = False
    drop_this_upload = False

    def handle(self) -> None:
        if self.controller.take("refuse_connections"):
            self.close()
            return
        super().handle()

    def pre_process_command(self, line: str, cmd: str, arg: str) -> None:
        if self.controller.faults.slow_response_s:
            time.sleep(self.controller.faults.slow_response_s)
        super().pre_process_command(line, cmd, arg)

    def ftp_STOR(self, file: str, mode: str = "w"):  # type: ignore[override]
        if self.controller.faults.disk_full:
            self.respond("552 Requested file action aborted. Exceeded storage allocation.")
            return None
        self.drop_this_upload = self.controller.take("drop_mid_upload")
        self.controller.record("ftp_stor", file)
        return super().ftp_STOR(file, mode)


class MockFtpServer:
    """``start()`` binds 127.0.0.1 on a free port (or ``port``) and serves in a thread."""

    def __init__(self, controller: MockController, host: str = "127.0.0.1", port: int = 0):
        authorizer = type("Authorizer", (_Authorizer,), {"controller": controller})()
        authorizer.add_user(
            controller.username, controller.password, str(controller.home), perm="elradfmwMT"
        )
        filesystem = type("FileSystem", (_FileSystem,), {"controller": controller})
        handler = type(
            "Handler",
            (_Handler,),
            {
                "controller": controller,
                "authorizer": authorizer,
                "abstracted_fs": filesystem,
                "banner": "mocked ABB controller FTP",
                "passive_ports": None,
            },
        )
        self.controller = controller
        self._server = ThreadedFTPServer((host, port), handler)
        self.host, self.port = self._server.address[:2]
        self._thread: threading.Thread | None = None

    def start(self) -> MockFtpServer:
        self._thread = threading.Thread(
            target=self._server.serve_forever,
            kwargs={"timeout": 0.2, "handle_exit": False},
            name="mock-ftp",
            daemon=True,
        )
        self._thread.start()
        return self

    def stop(self) -> None:
        self._server.close_all()
        if self._thread is not None:
            self._thread.join(timeout=5)
