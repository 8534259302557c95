"""Real webhook receivers on loopback: one that records every POST and answers a chosen status,
and one that drips its answer a byte at a time (a slow or hostile receiver)."""

from __future__ import annotations

import select
import socket
import socketserver
import ssl
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer


class Receiver:
    """Records (headers, body) of every POST; the first ``fail_first`` get 500, the others
    ``status`` with ``headers`` (e.g. 302 and a Location)."""

    def __init__(
        self,
        fail_first: int = 0,
        *,
        status: int = 204,
        headers: dict[str, str] | None = None,
        tls: ssl.SSLContext | None = None,
    ) -> None:
        self.fail_first = fail_first
        self.received: list[tuple[dict[str, str], bytes]] = []
        receiver = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self) -> None:
                body = self.rfile.read(int(self.headers["Content-Length"]))
                receiver.received.append((dict(self.headers), body))
                failing = len(receiver.received) <= receiver.fail_first
                self.send_response(500 if failing else status)
                for name, value in ({} if failing else headers or {}).items():
                    self.send_header(name, value)
                self.send_header("Content-Length", "0")
                self.end_headers()

            def log_message(self, *args: object) -> None:
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        if tls is not None:
            self.server.socket = tls.wrap_socket(self.server.socket, server_side=True)
        self.port = self.server.server_address[1]
        scheme = "https" if tls else "http"
        self.url = f"{scheme}://127.0.0.1:{self.port}/hook"
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


class DrippingReceiver:
    """Reads the request, then sends its status line one byte every ``interval_s`` for up to
    ``for_s``: each read of the client gets a byte well within any per-read timeout.
    ``cut`` is set when the client hangs up first, ``cut_after_s`` says when."""

    def __init__(self, interval_s: float, for_s: float = 60.0) -> None:
        self.cut = threading.Event()
        self.cut_after_s: float | None = None
        self.requests = 0
        receiver = self

        class Handler(socketserver.BaseRequestHandler):
            def handle(self) -> None:
                started = time.monotonic()
                reader = self.request.makefile("rb")
                length = 0
                while (line := reader.readline()) not in (b"\r\n", b""):
                    name, _, value = line.decode("latin-1").partition(":")
                    if name.strip().lower() == "content-length":
                        length = int(value)
                reader.read(length)
                receiver.requests += 1
                answer = b"HTTP/1.1 204 No Content\r\nContent-Length: 0\r\n\r\n"
                for byte in answer:
                    if time.monotonic() - started > for_s:
                        return
                    try:
                        self.request.sendall(bytes([byte]))
                        if hung_up(self.request, interval_s):
                            raise ConnectionResetError
                    except OSError:
                        receiver.cut_after_s = time.monotonic() - started
                        receiver.cut.set()
                        return

        self.server = socketserver.ThreadingTCPServer(("127.0.0.1", 0), Handler)
        self.server.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}/slow"
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


def hung_up(sock: socket.socket, wait_s: float) -> bool:
    """Whether the peer closed ``sock`` within ``wait_s``."""
    readable, _, _ = select.select([sock], [], [], wait_s)
    return bool(readable) and sock.recv(1, socket.MSG_PEEK) == b""
