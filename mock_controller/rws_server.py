"""Mocked RWS 1.0 (IRC5, HTTP + digest) and RWS 2.0 (OmniCore, HTTPS + basic) servers.

Follows ``abb_controller_interface.md`` sections 1, 2 and 7: digest challenge then the
``-http-session-`` / ``ABBCX`` cookies, ``/logout``, 503 past the session limit, the file service,
mastership, ``loadmod`` through the project's RAPID checker, execution state; XHTML by default,
JSON with ``json=1`` (1.0: ``_embedded._state``) or ``Accept: application/hal+json;v=2.0``
(2.0: ``state``). Both versions share the code; ``version`` picks URLs and representations.
"""

from __future__ import annotations

import base64
import hashlib
import html
import json
import os
import secrets
import shutil
import socket
import ssl
import tempfile
import threading
import time
import urllib.request
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, unquote, urlsplit

from mock_controller.certs import make_self_signed
from mock_controller.state import MockController, MockRejection

REALM = "validusers@robapi.abb"
SESSION_COOKIE = "-http-session-"
ABBCX_COOKIE = "ABBCX"
HAL_JSON_V2 = "application/hal+json;v=2.0"
XHTML_V2 = "application/xhtml+xml;v=2.0"


class _Sessions:
    def __init__(self, limit: int) -> None:
        self.limit = limit
        self.lock = threading.Lock()
        self.by_id: dict[str, str] = {}  # session cookie value -> ABBCX
        self.nonces: set[str] = set()
        self.counter = 0

    def new(self) -> tuple[str, str] | None:
        with self.lock:
            if len(self.by_id) >= self.limit:
                return None
            self.counter += 1
            session = f"{self.counter}::http.session::{secrets.token_hex(16)}"
            abbcx = str(secrets.randbelow(10**9))
            self.by_id[session] = abbcx
            return session, abbcx

    def end(self, session: str) -> bool:
        with self.lock:
            return self.by_id.pop(session, None) is not None


class _Handler(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"
    # Headers and body go out in separate writes; without TCP_NODELAY every answer waits for
    # the client's delayed ACK (about 40 ms on Linux).
    disable_nagle_algorithm = True
    server: _RwsHttpServer
    _set_cookies: list[tuple[str, str]] = []  # noqa: RUF012 (replaced per request)

    # --- plumbing -----------------------------------------------------------------------------
    def log_message(self, format: str, *args: Any) -> None:  # quiet: tests read events instead
        pass

    @property
    def controller(self) -> MockController:
        return self.server.controller

    @property
    def v2(self) -> bool:
        return self.server.version == 2

    def _cookies(self) -> dict[str, str]:
        cookies: dict[str, str] = {}
        for part in self.headers.get("Cookie", "").split(";"):
            if "=" in part:
                key, value = part.strip().split("=", 1)
                cookies[key] = value
        return cookies

    def _json_wanted(self, query: dict[str, list[str]]) -> bool:
        if self.v2:
            return "json" in self.headers.get("Accept", "")
        return query.get("json", [""])[0] == "1"

    def _send(
        self,
        status: int,
        body: bytes = b"",
        content_type: str = "text/plain",
        headers: list[tuple[str, str]] | None = None,
    ) -> None:
        self.send_response(status)
        # Cookies of a session made by this request go out with whatever the answer is.
        for key, value in [*self._set_cookies, *(headers or [])]:
            self.send_header(key, value)
        self._set_cookies = []
        if body or status not in (204, 304):
            self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        if body:
            self.wfile.write(body)

    def _read_body(self) -> bytes:
        length = int(self.headers.get("Content-Length", "0") or 0)
        return self.rfile.read(length) if length else b""

    def _form(self) -> dict[str, str]:
        return {k: v[0] for k, v in parse_qs(self._read_body().decode()).items()}

    # --- authentication -----------------------------------------------------------------------
    def _challenge(self) -> None:
        self._read_body()
        if self.v2:
            header = f'Basic realm="{REALM}"'
        else:
            nonce = secrets.token_hex(16)
            with self.server.sessions.lock:
                self.server.sessions.nonces.add(nonce)
            header = f'Digest realm="{REALM}", qop="auth", nonce="{nonce}", algorithm=MD5'
        self._send(401, b"", headers=[("WWW-Authenticate", header)])

    def _credentials_ok(self) -> bool:
        auth = self.headers.get("Authorization", "")
        if self.v2:
            if not auth.startswith("Basic "):
                return False
            try:
                user, _, password = base64.b64decode(auth[6:]).decode().partition(":")
            except ValueError:
                return False
            return self.controller.check_credentials(user, password)
        if not auth.startswith("Digest "):
            return False
        fields = urllib.request.parse_keqv_list(urllib.request.parse_http_list(auth[7:]))
        if fields.get("nonce") not in self.server.sessions.nonces:
            return False
        if (
            self.controller.faults.auth_failure
            or fields.get("username") != self.controller.username
        ):
            return False

        def md5(text: str) -> str:
            return hashlib.md5(text.encode()).hexdigest()

        ha1 = md5(f"{self.controller.username}:{REALM}:{self.controller.password}")
        ha2 = md5(f"{self.command}:{fields.get('uri', '')}")
        if fields.get("qop"):
            expected = md5(
                f"{ha1}:{fields['nonce']}:{fields.get('nc', '')}:{fields.get('cnonce', '')}:"
                f"{fields['qop']}:{ha2}"
            )
        else:
            expected = md5(f"{ha1}:{fields['nonce']}:{ha2}")
        return secrets.compare_digest(expected, fields.get("response", ""))

    def _authenticate(self) -> str | None:
        """Return the session id (new sessions queue their cookies); None = already answered."""
        session = self._cookies().get(SESSION_COOKIE)
        if (
            session
            and session in self.server.sessions.by_id
            and not self.controller.faults.auth_failure
        ):
            return session
        if not self._credentials_ok():
            self._challenge()
            return None
        created = self.server.sessions.new()
        if created is None:
            self._read_body()
            self._send(503, b"too many sessions", headers=[("Retry-After", "1")])
            return None
        session, abbcx = created
        self._set_cookies = [
            ("Set-Cookie", f"{SESSION_COOKIE}={session}; Path=/"),
            ("Set-Cookie", f"{ABBCX_COOKIE}={abbcx}; Path=/"),
        ]
        return session

    # --- dispatch -----------------------------------------------------------------------------
    def do_GET(self) -> None:
        self._dispatch()

    def do_PUT(self) -> None:
        self._dispatch()

    def do_POST(self) -> None:
        self._dispatch()

    def do_DELETE(self) -> None:
        self._dispatch()

    def _dispatch(self) -> None:
        if self.controller.faults.slow_response_s:
            time.sleep(self.controller.faults.slow_response_s)
        url = urlsplit(self.path)
        query = parse_qs(url.query)
        path = unquote(url.path)
        self._set_cookies = []
        session = self._authenticate()
        if session is None:
            return
        try:
            if path == "/logout":
                self.server.sessions.end(session)
                self.controller.release_client(session)
                self._reply(204)
            elif path.startswith("/fileservice/"):
                self._fileservice(path[len("/fileservice/") :], query, session)
            elif path.startswith("/rw/"):
                self._rw(path, query, session)
            else:
                self._read_body()
                self._reply_error(
                    query, 404, self.controller.codes["bad_request"], "unknown resource"
                )
        except MockRejection as rejection:
            self._reply_error(query, rejection.http_status, rejection.code, rejection.message)

    def _reply(self, status: int, body: bytes = b"", content_type: str = "text/plain") -> None:
        self._send(status, body, content_type)

    def _reply_error(self, query: dict[str, list[str]], status: int, code: int, msg: str) -> None:
        if self._json_wanted(query):
            status_doc = {"code": code, "msg": msg}
            doc = {"status": status_doc} if self.v2 else {"_embedded": {"status": status_doc}}
            content_type = HAL_JSON_V2 if self.v2 else "application/json"
            self._send(status, json.dumps(doc).encode(), content_type)
            return
        body = (
            '<html><body><div class="status">'
            f'<span class="code">{code}</span><span class="msg">{html.escape(msg)}</span>'
            "</div></body></html>"
        )
        self._send(status, body.encode(), XHTML_V2 if self.v2 else "application/xhtml+xml")

    def _reply_state(self, query: dict[str, list[str]], items: list[dict[str, Any]]) -> None:
        if self._json_wanted(query):
            doc: dict[str, Any] = {"state": items} if self.v2 else {"_embedded": {"_state": items}}
            content_type = HAL_JSON_V2 if self.v2 else "application/json"
            self._send(200, json.dumps(doc).encode(), content_type)
            return
        lis = []
        for item in items:
            spans = "".join(
                f'<span class="{html.escape(k)}">{html.escape(str(v))}</span>'
                for k, v in item.items()
                if not k.startswith("_")
            )
            lis.append(
                f'<li class="{html.escape(item.get("_type", ""))}" '
                f'title="{html.escape(item.get("_title", ""))}">{spans}</li>'
            )
        body = f'<html><body><div class="state"><ul>{"".join(lis)}</ul></div></body></html>'
        self._send(200, body.encode(), XHTML_V2 if self.v2 else "application/xhtml+xml")

    # --- file service -------------------------------------------------------------------------
    def _fileservice(self, remote: str, query: dict[str, list[str]], session: str) -> None:
        controller = self.controller
        local = controller.resolve(remote)
        if self.command == "PUT":
            self._put_file(local, remote)
        elif self.command == "GET":
            self._read_body()
            if local.is_dir():
                items = [
                    {
                        "_type": "fs-dir" if entry.is_dir() else "fs-file",
                        "_title": entry.name,
                        "fs-size": 0 if entry.is_dir() else entry.stat().st_size,
                        "fs-readonly": "false",
                    }
                    for entry in sorted(local.iterdir())
                ]
                self._reply_state(query, items)
            elif local.is_file():
                data = local.read_bytes()
                if controller.take("corrupt_readback"):
                    data = bytes([data[0] ^ 0xFF]) + data[1:] if data else b"\x00"
                self._reply(200, data, "application/octet-stream")
            else:
                self._reply_error(
                    query, 404, controller.codes["file_missing"], f"{remote} not found"
                )
        elif self.command == "DELETE":
            self._read_body()
            if local.is_file():
                local.unlink()
                controller.record("fs_delete", remote)
                self._reply(204)
            elif local.is_dir():
                shutil.rmtree(local)
                self._reply(204)
            else:
                self._reply_error(
                    query, 404, controller.codes["file_missing"], f"{remote} not found"
                )
        elif self.command == "POST":
            form = self._form()
            action, new_name = form.get("fs-action"), form.get("fs-newname", "")
            if (
                not new_name
                or ("/" in new_name.strip("/") and action == "rename")
                or ".." in new_name
            ):
                raise MockRejection(400, controller.codes["bad_request"], "bad fs-newname")
            if action == "create":
                if not local.is_dir():
                    raise MockRejection(
                        404, controller.codes["file_missing"], f"{remote} not found"
                    )
                (local / new_name).mkdir(parents=True, exist_ok=True)
                self._reply(201)
            elif action == "rename":
                target = local.parent / new_name
                if not local.exists():
                    raise MockRejection(
                        404, controller.codes["file_missing"], f"{remote} not found"
                    )
                if target.exists():
                    # Rename over an existing file: behaviour UNVERIFIED; the mock refuses.
                    raise MockRejection(409, controller.codes["bad_request"], f"{new_name} exists")
                local.rename(target)
                controller.record("fs_rename", remote, new_name)
                self._reply(204 if target.is_file() else 200)
            else:
                raise MockRejection(415, controller.codes["bad_request"], f"bad fs-action {action}")
        else:
            self._read_body()
            self._reply(405)

    def _put_file(self, local: Path, remote: str) -> None:
        controller = self.controller
        length = int(self.headers.get("Content-Length", "0") or 0)
        if not local.parent.is_dir():
            self.rfile.read(length)
            raise MockRejection(404, controller.codes["file_missing"], f"no directory for {remote}")
        if controller.faults.disk_full:
            self.rfile.read(length)
            # The code for a full disk is UNVERIFIED; DOC lists 400/403 for uploads.
            raise MockRejection(
                400, controller.codes["disk_full"], "not enough space on the device"
            )
        if controller.take("drop_mid_upload"):
            partial = self.rfile.read(max(1, length // 2))
            local.write_bytes(partial)  # the partial file stays, as on a real disk
            self.close_connection = True
            self.connection.shutdown(socket.SHUT_RDWR)
            return
        existed = local.exists()
        local.write_bytes(self.rfile.read(length))
        controller.record("fs_put", remote)
        self._reply(200 if existed else 201)

    # --- /rw ----------------------------------------------------------------------------------
    def _rw(self, path: str, query: dict[str, list[str]], session: str) -> None:
        controller = self.controller
        parts = [p for p in path.split("/") if p][1:]  # drop "rw"
        action = query.get("action", [""])[0]
        if self.command == "POST":
            form = self._form()
        else:
            self._read_body()
            form = {}
        if (
            self.v2
            and parts
            and parts[-1]
            in ("request", "release", "loadmod", "unloadmod", "start", "stop", "resetpp")
        ):
            action, parts = parts[-1], parts[:-1]
        if parts[:1] == ["mastership"]:
            if self.command != "POST":
                holder = controller.mastership_holder
                item = {
                    "_type": "msh-resource",
                    "_title": "rapid",
                    "mastership": "nomaster" if holder is None else "remote",
                    "mastershipheldbyme": "TRUE" if holder == session else "FALSE",
                }
                self._reply_state(query, [item])
            elif action == "request":
                controller.request_mastership(session)
                self._reply(204)
            elif action == "release":
                controller.release_mastership(session)
                self._reply(204)
            else:
                raise MockRejection(400, controller.codes["bad_request"], f"bad action {action}")
        elif parts[:2] == ["rapid", "execution"]:
            if self.command != "POST":
                item = {
                    "_type": "rap-execution",
                    "_title": "execution",
                    "ctrlexecstate": controller.execution_state,
                    "cycle": "once",
                }
                self._reply_state(query, [item])
            elif action == "start":
                if controller.controller_state != "motoron":
                    raise MockRejection(400, controller.codes["bad_request"], "motors are off")
                controller.execution_state = "running"
                self._reply(204)
            elif action == "stop":
                controller.execution_state = "stopped"
                self._reply(204)
            elif action == "resetpp":
                self._reply(204)
            else:
                raise MockRejection(400, controller.codes["bad_request"], f"bad action {action}")
        elif parts[:2] == ["rapid", "tasks"] and len(parts) >= 3:
            task = parts[2]
            if len(parts) == 4 and parts[3] == "modules" and self.command == "GET":
                self._modules(query, task)
            elif self.command == "POST" and action == "loadmod":
                modulepath = form.get("modulepath", "")
                if not modulepath:
                    raise MockRejection(400, controller.codes["bad_request"], "modulepath missing")
                controller.load_module(session, modulepath, task, form.get("replace") == "true")
                self._reply(204)
            elif self.command == "POST" and action == "unloadmod":
                module = form.get("module", "")
                if not module:
                    raise MockRejection(400, controller.codes["bad_request"], "module missing")
                controller.unload_module(session, module, task)
                self._reply(204)
            else:
                raise MockRejection(400, controller.codes["bad_request"], f"bad request on {path}")
        elif parts[:2] == ["rapid", "modules"] and self.command == "GET":
            self._modules(query, query.get("task", ["T_ROB1"])[0])
        elif parts[:1] == ["panel"] and len(parts) == 2:
            if parts[1] in ("ctrlstate", "ctrl-state"):
                items = [
                    {
                        "_type": "pnl-ctrlstate",
                        "_title": "ctrlstate",
                        "ctrlstate": controller.controller_state,
                    }
                ]
            elif parts[1] == "opmode":
                items = [
                    {"_type": "pnl-opmode", "_title": "opmode", "opmode": controller.operation_mode}
                ]
            else:
                raise MockRejection(404, controller.codes["bad_request"], f"unknown {path}")
            self._reply_state(query, items)
        else:
            raise MockRejection(404, controller.codes["bad_request"], f"unknown resource {path}")

    def _modules(self, query: dict[str, list[str]], task: str) -> None:
        if task not in self.controller.modules:
            raise MockRejection(404, self.controller.codes["bad_request"], f"no task {task}")
        controller = self.controller
        with controller.lock:
            items = [
                {
                    "_type": "rap-module-info-li",
                    "_title": name,
                    "name": name,
                    "type": controller.module_type(task, name),
                }
                for name in sorted(controller.modules[task])
            ]
        self._reply_state(query, items)


class _RwsHttpServer(ThreadingHTTPServer):
    daemon_threads = True
    allow_reuse_address = True

    def __init__(
        self,
        address: tuple[str, int],
        controller: MockController,
        version: int,
        tls: ssl.SSLContext | None,
    ) -> None:
        super().__init__(address, _Handler)
        self.controller = controller
        self.version = version
        self.tls = tls
        self.sessions = _Sessions(controller.session_limit)

    def verify_request(self, request: Any, client_address: Any) -> bool:
        return not self.controller.take("refuse_connections")

    def get_request(self) -> tuple[socket.socket, Any]:
        sock, address = super().get_request()
        if self.tls is not None:
            # Handshake in the handler thread, not in the accept loop.
            sock = self.tls.wrap_socket(sock, server_side=True, do_handshake_on_connect=False)
        return sock, address

    def handle_error(self, request: Any, client_address: Any) -> None:
        pass  # clients that drop mid-request are part of the faults we script


class MockRwsServer:
    """RWS 1.0 (``version=1``, HTTP, digest) or 2.0 (``version=2``, HTTPS, basic) on loopback.

    For 2.0 a self-signed certificate is made in ``cert_dir`` (a temp dir by default);
    ``fingerprint`` is its SHA-256, for pinning.
    """

    def __init__(
        self,
        controller: MockController,
        version: int,
        host: str = "127.0.0.1",
        port: int = 0,
        cert_dir: Path | None = None,
    ) -> None:
        self.controller = controller
        self.version = version
        self.fingerprint: str | None = None
        tls = None
        if version == 2:
            self._cert_dir = cert_dir or Path(tempfile.mkdtemp(prefix="mock-rws2-"))
            cert, key, self.fingerprint = make_self_signed(self._cert_dir)
            tls = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
            tls.load_cert_chain(cert, key)
            self.cert_path = cert
        elif version != 1:
            raise ValueError(f"RWS version {version} is not 1 or 2")
        self._server = _RwsHttpServer((host, port), controller, version, tls)
        bound, self.port = self._server.server_address[:2]
        # getsockname() of an AF_INET socket: a str (typeshed also allows the bytes it accepts).
        self.host = bound if isinstance(bound, str) else bytes(bound).decode()
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        return f"{'https' if self.version == 2 else 'http'}://{self.host}:{self.port}"

    def start(self) -> MockRwsServer:
        self._thread = threading.Thread(
            target=self._server.serve_forever,
            kwargs={"poll_interval": 0.2},
            name=f"mock-rws{self.version}",
            daemon=True,
        )
        self._thread.start()
        return self

    def stop(self) -> None:
        self._server.shutdown()
        self._server.server_close()
        if self._thread is not None:
            self._thread.join(timeout=5)
        if self.version == 2 and os.environ.get("ALIGNER_KEEP_MOCK_CERTS") is None:
            shutil.rmtree(self._cert_dir, ignore_errors=True)
