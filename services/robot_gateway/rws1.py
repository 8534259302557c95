"""RWS 1.0 transport (IRC5, RobotWare 6): HTTP, digest auth, session cookies, ``json=1``."""

from __future__ import annotations

from typing import Any

import httpx

from services.robot_gateway.rws_base import RwsTransport


class Rws1Transport(RwsTransport):
    protocol = "rws1"

    #: ``""`` = all domains (``/rw/mastership?action=``), else ``rapid``/``motion``/``cfg``.
    mastership_domain = ""

    def _make_client(self) -> httpx.Client:
        ep = self.endpoint
        # The client's cookie jar carries -http-session- and ABBCX after the digest exchange.
        return httpx.Client(
            base_url=f"http://{ep.host}:{ep.port}",
            auth=httpx.DigestAuth(ep.username, ep.password),
            timeout=httpx.Timeout(ep.io_timeout_s, connect=ep.connect_timeout_s),
        )

    def _params(self) -> dict[str, str]:
        return {"json": "1"}

    def _state_items(self, doc: Any) -> list[dict[str, Any]]:
        return list(doc["_embedded"]["_state"])

    def _mastership_url(self, action: str) -> tuple[str, dict[str, str]]:
        domain = f"/{self.mastership_domain}" if self.mastership_domain else ""
        return f"/rw/mastership{domain}", {"action": action}

    def _loadmod_url(self, task: str) -> tuple[str, dict[str, str]]:
        return f"/rw/rapid/tasks/{task}", {"action": "loadmod"}

    def _unloadmod_url(self, task: str) -> tuple[str, dict[str, str]]:
        return f"/rw/rapid/tasks/{task}", {"action": "unloadmod"}

    def _modules_url(self, task: str) -> tuple[str, dict[str, str]]:
        return "/rw/rapid/modules", {"task": task}

    def _ctrlstate_url(self) -> str:
        return "/rw/panel/ctrlstate"
