"""Real webhook receivers on loopback: one that records every POST and answers a chosen status,
and one that drips its answer a byte at a time (a slow or hostile receiver)."""

from __future__ import annotations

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
                data = b""
                while b"\r\n\r\n" not in data:
                    chunk = self.request.recv(65536)
                    if not chunk:
                        return
                    data += chunk
                receiver.requests += 1
                answer = b"HTTP/1.1 204 No Content\r\nContent-Length: 0\r\n\r\n"
                deadline = started + for_s
                for byte in answer:
                    if time.monotonic() > deadline:
                        return
                    try:
                        self.request.sendall(bytes([byte]))
                        # A closed peer shows on the next send or as a readable EOF.
                        self.request.settimeout(interval_s)
                        if self.request.recv(1) == b"":
                            raise ConnectionResetError
                    except TimeoutError:
                        continue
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
