"""Mocked controller SFTP server: paramiko's server side over the controller's HOME."""

from __future__ import annotations

import hashlib
import logging
import os
import socket
import threading
import time
from pathlib import Path

import paramiko
from paramiko import SFTPAttributes, SFTPHandle, SFTPServer, SFTPServerInterface
from paramiko.sftp import SFTP_FAILURE, SFTP_NO_SUCH_FILE, SFTP_OK, SFTP_PERMISSION_DENIED

from mock_controller.state import MockController, MockRejection

# paramiko's server side logs a reset client at ERROR; without a handler Python prints it.
logging.getLogger("paramiko").addHandler(logging.NullHandler())

_HOST_KEY: paramiko.PKey | None = None
_HOST_KEY_LOCK = threading.Lock()


def host_key() -> paramiko.PKey:
    """One Ed25519-free RSA host key per process (generating one takes a moment)."""
    global _HOST_KEY
    with _HOST_KEY_LOCK:
        if _HOST_KEY is None:
            _HOST_KEY = paramiko.RSAKey.generate(2048)
        return _HOST_KEY


class _Server(paramiko.ServerInterface):
    def __init__(self, controller: MockController) -> None:
        self.controller = controller

    def check_auth_password(self, username: str, password: str) -> int:
        if self.controller.check_credentials(username, password):
            return paramiko.AUTH_SUCCESSFUL
        return paramiko.AUTH_FAILED

    def get_allowed_auths(self, username: str) -> str:
        return "password"

    def check_channel_request(self, kind: str, chanid: int) -> int:
        if kind == "session":
            return paramiko.OPEN_SUCCEEDED
        return paramiko.OPEN_FAILED_ADMINISTRATIVELY_PROHIBITED


class _Handle(SFTPHandle):
    controller: MockController
    transport: paramiko.Transport
    drop: bool = False
    corrupt: bool = False

    def read(self, offset: int, length: int) -> bytes | int:
        data = super().read(offset, length)
        if self.corrupt and isinstance(data, bytes) and data:
            self.corrupt = False
            data = bytes([data[0] ^ 0xFF]) + data[1:]
        return data

    def write(self, offset: int, data: bytes) -> int:
        if self.controller.faults.disk_full:
            return SFTP_FAILURE
        result = super().write(offset, data)
        if self.drop:
            self.writefile.flush()
            self.transport.close()  # the partial file stays, as on a real disk
        return result


class _SftpInterface(SFTPServerInterface):
    def __init__(self, server: _Server, *, transport: paramiko.Transport) -> None:
        super().__init__(server)
        self.controller = server.controller
        self.transport = transport

    def _path(self, path: str) -> Path:
        try:
            return self.controller.resolve(path)
        except MockRejection as exc:
            raise PermissionError(exc.message) from exc

    def _slow(self) -> None:
        if self.controller.faults.slow_response_s:
            time.sleep(self.controller.faults.slow_response_s)

    def canonicalize(self, path: str) -> str:
        return "/" + "/".join(p for p in path.split("/") if p not in ("", "."))

    def open(self, path: str, flags: int, attr: SFTPAttributes) -> SFTPHandle | int:
        self._slow()
        try:
            local = self._path(path)
            writing = bool(flags & (os.O_WRONLY | os.O_RDWR))
            if writing and self.controller.faults.disk_full:
                return SFTP_FAILURE
            fd = os.open(local, flags | getattr(os, "O_BINARY", 0), 0o644)
            mode = ("r+b" if flags & os.O_RDWR else "wb") if writing else "rb"
            handle = _Handle(flags)
            handle.controller = self.controller
            handle.transport = self.transport
            file = os.fdopen(fd, mode)
            if writing:
                handle.writefile = file
                handle.drop = self.controller.take("drop_mid_upload")
                self.controller.record("sftp_write", path)
            else:
                handle.readfile = file
                handle.corrupt = self.controller.take("corrupt_readback")
            return handle
        except FileNotFoundError:
            return SFTP_NO_SUCH_FILE
        except PermissionError:
            return SFTP_PERMISSION_DENIED
        except OSError as exc:
            return SFTPServer.convert_errno(exc.errno)

    def list_folder(self, path: str) -> list[SFTPAttributes] | int:
        self._slow()
        try:
            local = self._path(path)
            return [
                SFTPAttributes.from_stat(entry.stat(), entry.name) for entry in os.scandir(local)
            ]
        except OSError as exc:
            return SFTPServer.convert_errno(exc.errno or 2)

    def stat(self, path: str) -> SFTPAttributes | int:
        try:
            return SFTPAttributes.from_stat(os.stat(self._path(path)))
        except OSError as exc:
            return SFTPServer.convert_errno(exc.errno or 2)

    lstat = stat

    def remove(self, path: str) -> int:
        self._slow()
        try:
            os.remove(self._path(path))
        except OSError as exc:
            return SFTPServer.convert_errno(exc.errno or 2)
        return SFTP_OK

    def rename(self, oldpath: str, newpath: str) -> int:
        self._slow()
        try:
            target = self._path(newpath)
            if target.exists():
                return SFTP_FAILURE  # SFTP v3 rename does not overwrite
            os.rename(self._path(oldpath), target)
        except OSError as exc:
            return SFTPServer.convert_errno(exc.errno or 2)
        return SFTP_OK

    def mkdir(self, path: str, attr: SFTPAttributes) -> int:
        try:
            os.mkdir(self._path(path))
        except OSError as exc:
            return SFTPServer.convert_errno(exc.errno or 2)
        return SFTP_OK

    def rmdir(self, path: str) -> int:
        try:
            os.rmdir(self._path(path))
        except OSError as exc:
            return SFTPServer.convert_errno(exc.errno or 2)
        return SFTP_OK


class MockSftpServer:
    """``start()`` listens on 127.0.0.1 (free port unless given) and serves each client."""

    def __init__(self, controller: MockController, host: str = "127.0.0.1", port: int = 0):
        self.controller = controller
        self._listener = socket.create_server((host, port))
        self._listener.settimeout(0.2)
        self.host, self.port = self._listener.getsockname()[:2]
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._transports: list[paramiko.Transport] = []
        self.host_key = host_key()

    @property
    def fingerprint(self) -> str:
        """SHA-256 (hex) of the host key, what a client pins."""
        return hashlib.sha256(self.host_key.asbytes()).hexdigest()

    def start(self) -> MockSftpServer:
        self._thread = threading.Thread(target=self._serve, name="mock-sftp", daemon=True)
        self._thread.start()
        return self

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                sock, _ = self._listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            if self.controller.take("refuse_connections"):
                sock.close()
                continue
            transport = paramiko.Transport(sock)
            transport.add_server_key(self.host_key)
            transport.set_subsystem_handler("sftp", SFTPServer, _SftpInterface, transport=transport)
            try:
                transport.start_server(server=_Server(self.controller))
            except (paramiko.SSHException, OSError, EOFError):
                transport.close()
                continue
            self._transports = [t for t in self._transports if t.is_active()] + [transport]

    def stop(self) -> None:
        self._stop.set()
        self._listener.close()
        if self._thread is not None:
            self._thread.join(timeout=5)
        for transport in self._transports:
            transport.close()
