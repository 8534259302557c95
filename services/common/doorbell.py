"""The embedded broker's doorbell: a process that publishes a message to the SQLite broker file
rings every process consuming from it, and an idle consumer polls at once instead of at its
next interval.

Each consumer binds a Unix datagram socket in the broker file's doorbell directory
(``broker.db.doorbell/``, mode 0700); ringing sends one byte to each socket there. A socket
left by a process that died refuses the byte and is removed by the ring that finds it. A
doorbell is a shortcut, never the only way a message is seen: a consumer still polls, at a
long interval, and one without a doorbell (a path too long for a Unix socket, a platform
without them) polls at the short one.
"""

from __future__ import annotations

import logging
import os
import secrets
import select
import socket
from pathlib import Path

log = logging.getLogger(__name__)

SUFFIX = ".sock"


def directory_of(broker_file: Path) -> Path:
    """Where the consumers of ``broker_file`` keep their doorbells."""
    return broker_file.with_name(broker_file.name + ".doorbell")


class Doorbell:
    """A consumer's doorbell: :meth:`wait` returns as soon as a publisher rings it."""

    def __init__(self, sock: socket.socket, path: Path) -> None:
        self._sock = sock
        self.path = path
        self._owner = os.getpid()

    @classmethod
    def open(cls, directory: Path) -> Doorbell | None:
        """A new doorbell in ``directory`` (made if missing), or None where none can be made;
        the consumer then polls at its short interval."""
        path = directory / f"{os.getpid()}-{secrets.token_hex(6)}{SUFFIX}"
        try:
            directory.mkdir(mode=0o700, exist_ok=True)
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        except (OSError, AttributeError) as exc:  # AttributeError: no AF_UNIX here
            log.info("broker doorbell unavailable (%s); polling instead", exc)
            return None
        try:
            sock.setblocking(False)
            sock.bind(str(path))  # OSError for a path longer than a Unix socket's
        except OSError as exc:
            sock.close()
            log.info("broker doorbell unavailable at %s (%s); polling instead", path, exc)
            return None
        return cls(sock, path)

    def wait(self, timeout: float) -> bool:
        """Wait until rung (True; every ring so far is taken) or ``timeout`` seconds pass."""
        ready, _, _ = select.select([self._sock], [], [], timeout)
        if not ready:
            return False
        while True:
            try:
                self._sock.recv(64)
            except BlockingIOError:
                return True

    def close(self) -> None:
        self._sock.close()
        if os.getpid() == self._owner:  # a forked child's copy leaves its parent's in place
            self.path.unlink(missing_ok=True)


def ring(directory: Path) -> None:
    """Ring every doorbell in ``directory`` (none: nothing to do)."""
    try:
        entries = [entry.path for entry in os.scandir(directory) if entry.name.endswith(SUFFIX)]
    except OSError:
        return
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
        sock.setblocking(False)
        for path in entries:
            try:
                sock.sendto(b"\x01", path)
            except BlockingIOError:
                pass  # its queue is full: it has been rung already
            except (ConnectionRefusedError, FileNotFoundError):
                # no process behind it (it died without closing): nobody will wait on it
                Path(path).unlink(missing_ok=True)
            except OSError as exc:
                log.debug("could not ring %s: %s", path, exc)
