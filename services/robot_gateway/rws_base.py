"""What RWS 1.0 and 2.0 share: an httpx client, error mapping, the file service, load steps.

The two versions differ in URLs, media types and authentication; ``rws1.py`` and ``rws2.py``
supply those. Controller answers are parsed from JSON (``json=1`` on 1.0, ``hal+json;v=2.0`` on
2.0); error documents are read as JSON or XHTML (``span.code`` / ``span.msg``).
"""

from __future__ import annotations

import abc
import contextlib
import json
import re
from typing import Any
from urllib.parse import quote, urlencode

import httpx

from services.robot_gateway.transport import (
    AuthFailed,
    Busy,
    ConnectionLost,
    ControllerStatus,
    ControllerTransport,
    Endpoint,
    Rejected,
    RemoteEntry,
    TimedOut,
    TransportError,
    Unreachable,
)

_XHTML_CODE = re.compile(r'class="code">\s*(-?\d+)\s*<')
_XHTML_MSG = re.compile(r'class="msg">(.*?)<', re.DOTALL)


def controller_error(response: httpx.Response) -> tuple[str, str]:
    """(code, message) from an RWS error answer; the HTTP status when the body has none."""
    text = response.text
    try:
        doc = json.loads(text)
        status = doc.get("_embedded", {}).get("status") or doc.get("status") or {}
        if status:
            return str(status.get("code", response.status_code)), str(status.get("msg", ""))
    except (ValueError, AttributeError):
        pass
    code, msg = _XHTML_CODE.search(text), _XHTML_MSG.search(text)
    if code or msg:
        return (
            code.group(1) if code else str(response.status_code),
            msg.group(1).strip() if msg else "",
        )
    return str(response.status_code), (text.strip()[:200] or response.reason_phrase)


class RwsTransport(ControllerTransport):
    can_load = True

    #: form/upload content types and Accept header; set by the version subclasses.
    form_content_type = "application/x-www-form-urlencoded"
    upload_content_type = "application/octet-stream"

    def __init__(self, endpoint: Endpoint) -> None:
        super().__init__(endpoint)
        self._client: httpx.Client | None = None

    # --- version specifics --------------------------------------------------------------------
    @abc.abstractmethod
    def _make_client(self) -> httpx.Client: ...

    @abc.abstractmethod
    def _state_items(self, doc: Any) -> list[dict[str, Any]]: ...

    @abc.abstractmethod
    def _mastership_url(self, action: str) -> tuple[str, dict[str, str]]: ...

    @abc.abstractmethod
    def _loadmod_url(self, task: str) -> tuple[str, dict[str, str]]: ...

    @abc.abstractmethod
    def _unloadmod_url(self, task: str) -> tuple[str, dict[str, str]]: ...

    @abc.abstractmethod
    def _modules_url(self, task: str) -> tuple[str, dict[str, str]]: ...

    @abc.abstractmethod
    def _ctrlstate_url(self) -> str: ...

    def _params(self) -> dict[str, str]:
        return {}

    # --- plumbing -----------------------------------------------------------------------------
    @property
    def client(self) -> httpx.Client:
        if self._client is None:
            raise ConnectionLost("RWS transport is not connected")
        return self._client

    def _request(
        self,
        method: str,
        url: str,
        during: str,
        *,
        params: dict[str, str] | None = None,
        form: dict[str, str] | None = None,
        content: bytes | None = None,
        ok: tuple[int, ...] = (200, 201, 204),
    ) -> httpx.Response:
        headers = {}
        body = content
        if form is not None:
            body = urlencode(form).encode()
            headers["Content-Type"] = self.form_content_type
        elif content is not None:
            headers["Content-Type"] = self.upload_content_type
        try:
            response = self.client.request(
                method,
                url,
                params={**self._params(), **(params or {})},
                content=body,
                headers=headers,
            )
        except httpx.ConnectTimeout as exc:
            raise Unreachable(f"RWS connect timed out during {during}") from exc
        except httpx.ConnectError as exc:
            if "CERTIFICATE_VERIFY_FAILED" in str(exc):
                # Not transient: retrying will not make the certificate trusted.
                raise Rejected("tls", f"certificate not trusted during {during}: {exc}") from exc
            raise Unreachable(f"RWS connection failed during {during}: {exc}") from exc
        except httpx.TimeoutException as exc:
            raise TimedOut(f"RWS timed out during {during}") from exc
        except (httpx.RemoteProtocolError, httpx.ReadError, httpx.WriteError) as exc:
            raise ConnectionLost(f"RWS connection lost during {during}: {exc}") from exc
        except httpx.HTTPError as exc:
            raise ConnectionLost(f"RWS failure during {during}: {exc}") from exc
        if response.status_code in ok:
            return response
        if response.status_code == 401:
            raise AuthFailed(f"RWS refused the credentials during {during}")
        if response.status_code == 503:
            raise Busy(f"RWS answered 503 during {during} (too many sessions or busy)")
        code, message = controller_error(response)
        raise Rejected(code, f"{message} (HTTP {response.status_code} during {during})")

    def _items(self, response: httpx.Response) -> list[dict[str, Any]]:
        try:
            return self._state_items(response.json())
        except (ValueError, KeyError, TypeError) as exc:
            raise Rejected("format", f"unexpected RWS answer: {response.text[:200]}") from exc

    @staticmethod
    def _fs(path: str) -> str:
        # "$" and "/" stay as they are: "$home/trim/X.mod" is how the DOC samples spell it.
        return "/fileservice/" + quote(path.lstrip("/"), safe="/$~")

    # --- lifecycle ----------------------------------------------------------------------------
    def connect(self) -> None:
        self._client = self._make_client()
        try:
            # One authenticated call opens the session (digest/basic, then cookies).
            self._request("GET", "/rw/rapid/execution", "connect")
        except ConnectionLost as exc:
            # Closed before any answer: the controller is not taking connections.
            self.close(logout=False)
            raise Unreachable(exc.message) from exc
        except TransportError:
            self.close(logout=False)
            raise

    def close(self, logout: bool = True) -> None:
        client, self._client = self._client, None
        if client is None:
            return
        if logout:
            # Frees the controller's session slot (limited; 503 when they run out).
            with contextlib.suppress(httpx.HTTPError):
                client.get("/logout", timeout=2.0)
        client.close()

    # --- files --------------------------------------------------------------------------------
    def put_file(self, path: str, data: bytes) -> None:
        self._request("PUT", self._fs(path), "upload", content=data, ok=(200, 201))

    def read_file(self, path: str) -> bytes:
        return self._request("GET", self._fs(path), "read back", ok=(200,)).content

    def rename(self, path: str, new_name: str) -> None:
        form = {"fs-newname": new_name, "fs-action": "rename"}
        self._request("POST", self._fs(path), "rename", form=form, ok=(200, 204))

    def delete(self, path: str) -> None:
        self._request("DELETE", self._fs(path), "delete", ok=(200, 204))

    def list_dir(self, path: str) -> list[RemoteEntry]:
        response = self._request("GET", self._fs(path), "list", ok=(200,))
        return [
            RemoteEntry(
                str(item.get("_title", "")),
                int(item.get("fs-size", 0) or 0),
                item.get("_type") == "fs-dir",
            )
            for item in self._items(response)
            if item.get("_type") in ("fs-file", "fs-dir")
        ]

    def make_dir(self, path: str) -> None:
        try:
            self._request("GET", self._fs(path), "mkdir", ok=(200,))
            return  # exists
        except Rejected as exc:
            if exc.code not in ("404",) and "404" not in exc.message:
                raise
        root, _, rest = path.partition("/")
        form = {"fs-newname": rest, "fs-action": "create"}
        self._request("POST", self._fs(root), "mkdir", form=form, ok=(200, 201))

    # --- state and loading --------------------------------------------------------------------
    def execution_state(self) -> str:
        items = self._items(self._request("GET", "/rw/rapid/execution", "execution state"))
        return str(items[0]["ctrlexecstate"])

    def status(self) -> ControllerStatus:
        ctrl = self._items(self._request("GET", self._ctrlstate_url(), "controller state"))
        return ControllerStatus(
            reachable=True,
            controller_state=str(ctrl[0].get("ctrlstate", "")) or None,
            execution_state=self.execution_state(),
        )

    def request_mastership(self) -> None:
        url, params = self._mastership_url("request")
        try:
            self._request("POST", url, "mastership request", params=params, form={})
        except Rejected as exc:
            # Held by another client (pendant, RobotStudio): wait and retry, not fail.
            raise Busy(f"mastership refused: {exc.controller_message}") from exc

    def release_mastership(self) -> None:
        url, params = self._mastership_url("release")
        self._request("POST", url, "mastership release", params=params, form={})

    def load_module(self, module_path: str, task: str, replace: bool = True) -> str:
        url, params = self._loadmod_url(task)
        form = {"modulepath": module_path, "replace": "true" if replace else "false"}
        response = self._request("POST", url, "loadmod", params=params, form=form)
        return f"loadmod {module_path} into {task}: HTTP {response.status_code}"

    def unload_module(self, module: str, task: str) -> str:
        url, params = self._unloadmod_url(task)
        response = self._request("POST", url, "unloadmod", params=params, form={"module": module})
        return f"unloadmod {module} from {task}: HTTP {response.status_code}"

    def list_modules(self, task: str) -> list[str]:
        url, params = self._modules_url(task)
        items = self._items(self._request("GET", url, "list modules", params=params))
        return [str(item.get("name", item.get("_title", ""))) for item in items]
