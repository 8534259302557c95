"""RWS 2.0 transport (OmniCore, RobotWare 7): HTTPS, basic auth, v2.0 media types, path actions.

TLS: verify against CAs, insecure (self-signed accepted), or a pinned certificate fingerprint
(see ``tls.py``); the policy comes from the controller record.
"""

from __future__ import annotations

from typing import Any

import httpx

from services.robot_gateway.rws_base import RwsTransport
from services.robot_gateway.tls import client_context

HAL_JSON_V2 = "application/hal+json;v=2.0"


class Rws2Transport(RwsTransport):
    protocol = "rws2"
    form_content_type = "application/x-www-form-urlencoded;v=2.0"
    upload_content_type = "text/plain;v=2.0"

    #: RWS 2.0 domains are ``edit`` and ``motion`` [NOMAGIC]; loading needs ``edit``.
    mastership_domain = "edit"

    def _make_client(self) -> httpx.Client:
        ep = self.endpoint
        return httpx.Client(
            base_url=f"https://{ep.host}:{ep.port}",
            auth=httpx.BasicAuth(ep.username, ep.password),
            verify=client_context(ep.tls, ep.host, ep.port, ep.connect_timeout_s),
            headers={"Accept": HAL_JSON_V2},
            timeout=httpx.Timeout(ep.io_timeout_s, connect=ep.connect_timeout_s),
        )

    def _state_items(self, doc: Any) -> list[dict[str, Any]]:
        return list(doc["state"])

    def _mastership_url(self, action: str) -> tuple[str, dict[str, str]]:
        return f"/rw/mastership/{self.mastership_domain}/{action}", {}

    def _loadmod_url(self, task: str) -> tuple[str, dict[str, str]]:
        return f"/rw/rapid/tasks/{task}/loadmod", {"mastership": "explicit"}

    def _unloadmod_url(self, task: str) -> tuple[str, dict[str, str]]:
        return f"/rw/rapid/tasks/{task}/unloadmod", {}

    def _modules_url(self, task: str) -> tuple[str, dict[str, str]]:
        return f"/rw/rapid/tasks/{task}/modules", {}

    def _ctrlstate_url(self) -> str:
        return "/rw/panel/ctrl-state"
