"""Failed dashboard sign-ins, limited per client address and per key id (limits' moving
window): guessing is slowed from any one address, and one key cannot be hammered from many.

The counts live in Redis when the service has one (every API process shares them), else in
this process's memory. A store that cannot be reached does not lock operators out: the login
goes on unlimited and the outage is logged.
"""

from __future__ import annotations

import logging
import math
import re
import time
from dataclasses import dataclass

from limits import RateLimitItem, RateLimitItemPerSecond, storage, strategies

log = logging.getLogger(__name__)

# The public id part of an API key (``alk_<id>_<secret>``): the secret never reaches a store.
_KEY_ID = re.compile(r"^\s*alk_([a-z0-9]{12})_")


def key_id_of(presented: str) -> str | None:
    match = _KEY_ID.match(presented)
    return match.group(1) if match else None


@dataclass(frozen=True)
class LoginLimits:
    failures_per_address: int
    failures_per_key: int
    window_s: int
    storage_url: str  # memory:// or redis://...


class LoginGuard:
    def __init__(self, limits: LoginLimits) -> None:
        self._limiter = strategies.MovingWindowRateLimiter(
            storage.storage_from_string(limits.storage_url, key_prefix="aligner-login")
        )
        self._per_address = RateLimitItemPerSecond(limits.failures_per_address, limits.window_s)
        self._per_key = RateLimitItemPerSecond(limits.failures_per_key, limits.window_s)

    def _scopes(self, address: str, key_id: str | None) -> list[tuple[RateLimitItem, str, str]]:
        scopes: list[tuple[RateLimitItem, str, str]] = [(self._per_address, "address", address)]
        if key_id is not None:
            scopes.append((self._per_key, "key", key_id))
        return scopes

    def retry_after_s(self, address: str, key_id: str | None) -> int | None:
        """Seconds until this address or key may try again, or None (it may now)."""
        wait = 0.0
        try:
            for item, scope, value in self._scopes(address, key_id):
                if not self._limiter.test(item, scope, value):
                    reset = self._limiter.get_window_stats(item, scope, value).reset_time
                    wait = max(wait, reset - time.time())
        except Exception:  # the store is down: see the module docstring
            log.warning("login limit store unreachable; sign-ins are not limited", exc_info=True)
            return None
        return max(1, math.ceil(wait)) if wait > 0 else None

    def failed(self, address: str, key_id: str | None) -> None:
        try:
            for item, scope, value in self._scopes(address, key_id):
                self._limiter.hit(item, scope, value)
        except Exception:
            log.warning("login limit store unreachable; a failed sign-in was not counted")

    def succeeded(self, key_id: str | None) -> None:
        """The key's failures are forgotten (its holder knows it); the address's are not."""
        if key_id is None:
            return
        try:
            self._limiter.clear(self._per_key, "key", key_id)
        except Exception:
            log.warning("login limit store unreachable; failures of a key were not cleared")
