"""Outbound HTTP to the MES (webhooks): which targets may be called, and a POST that connects
only to the address that was checked, within one total deadline.

A ``callback_url`` is chosen by whoever holds a ``mes`` key, so without a check the service
could be made to POST to its own loopback services, the cloud metadata address or the cell
network. :func:`check_url` refuses, unless the factory allows it by name or network
(:class:`CallbackPolicy`): a scheme other than http(s), credentials in the URL, and every
address that is not globally routable (loopback, link-local, private, multicast, unspecified,
reserved, shared). A host written as a number is read as the system's resolver reads it
(``socket.inet_aton``: ``2130706433``, ``127.1``, ``0x7f.1`` are all 127.0.0.1), and a
name is resolved once: every address it resolves to must pass.

:func:`post` then connects to that checked address — never resolving the name again, so a
name cannot point somewhere else between the check and the connection (DNS rebinding) —
while the ``Host`` header, the TLS SNI and the certificate check still use the name. It
never follows a redirect, and every connect, write and read gets only what is left of one
deadline, so a receiver that drips a byte now and then is cut when the deadline passes.
"""

from __future__ import annotations

import ipaddress
import re
import socket
import ssl
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import httpcore
import httpx

IPAddress = ipaddress.IPv4Address | ipaddress.IPv6Address
IPNetwork = ipaddress.IPv4Network | ipaddress.IPv6Network
# (host name, port) -> the addresses it resolves to; the system resolver unless a test stubs it.
Resolver = Callable[[str, int], list[IPAddress]]

SCHEMES = ("http", "https")
_HOST_NAME = re.compile(r"[A-Za-z0-9_-]+(\.[A-Za-z0-9_-]+)*\.?")


class CallbackRefusedError(ValueError):
    """The URL may not be called; ``rule`` names why (``loopback``, ``private``, ``scheme``...)."""

    def __init__(self, rule: str, detail: str) -> None:
        super().__init__(detail)
        self.rule = rule
        self.detail = detail


class UnresolvableError(CallbackRefusedError):
    """The name did not resolve (may be temporary: a delivery retries)."""


class DeadlineExceededError(httpcore.TimeoutException):
    """The delivery's total deadline passed."""


def system_resolver(host: str, port: int) -> list[IPAddress]:
    infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, proto=socket.IPPROTO_TCP)
    return [ipaddress.ip_address(str(info[4][0]).split("%", 1)[0]) for info in infos]


@dataclass(frozen=True)
class CallbackPolicy:
    """Targets the factory allows although they are not public: its MES by host name, or
    whole networks (CIDR). An allowed name may resolve to any address."""

    hosts: frozenset[str] = frozenset()
    networks: tuple[IPNetwork, ...] = ()

    @classmethod
    def parse(cls, entries: Iterable[str]) -> CallbackPolicy:
        """Entries are host names, addresses or CIDRs; ValueError names a bad one."""
        hosts: set[str] = set()
        networks: list[IPNetwork] = []
        for raw in entries:
            entry = raw.strip()
            if not entry:
                continue
            try:
                networks.append(ipaddress.ip_network(entry.strip("[]"), strict=False))
                continue
            except ValueError:
                pass
            if not _HOST_NAME.fullmatch(entry):
                raise ValueError(f"not a host name, address or CIDR: {entry!r}")
            hosts.add(_normal_host(entry))
        return cls(frozenset(hosts), tuple(networks))

    def allows_host(self, host: str) -> bool:
        return _normal_host(host) in self.hosts

    def allows_address(self, address: IPAddress) -> bool:
        return any(address in network for network in self.networks)


@dataclass(frozen=True)
class Target:
    """A checked URL: connect to ``address`` and nowhere else."""

    url: httpx.URL
    address: IPAddress

    @property
    def port(self) -> int:
        return self.url.port or (443 if self.url.scheme == "https" else 80)


def check_url(url: str, policy: CallbackPolicy, resolver: Resolver = system_resolver) -> Target:
    """The address to connect to for ``url``; CallbackRefusedError naming the rule otherwise."""
    try:
        parsed = httpx.URL(url)
    except httpx.InvalidURL as exc:
        raise CallbackRefusedError("invalid-url", f"not a valid URL: {exc}") from None
    if parsed.scheme not in SCHEMES:
        raise CallbackRefusedError(
            "scheme", f"scheme {parsed.scheme or '(none)'!r} is not allowed: use http or https"
        )
    if parsed.userinfo:
        raise CallbackRefusedError("credentials", "credentials in the URL are not allowed")
    host = parsed.host
    if not host:
        raise CallbackRefusedError("invalid-url", "the URL has no host")
    target_port = parsed.port or (443 if parsed.scheme == "https" else 80)
    literal = address_literal(host)
    if literal is not None:
        addresses = [literal]
    else:
        try:
            addresses = resolver(host.rstrip("."), target_port)
        except (OSError, UnicodeError) as exc:
            raise UnresolvableError("unresolvable", f"{host} does not resolve: {exc}") from None
        if not addresses:
            raise UnresolvableError("unresolvable", f"{host} does not resolve")
    if literal is None and policy.allows_host(host):
        return Target(parsed, addresses[0])
    for address in addresses:
        if policy.allows_address(address):
            continue
        rule = refused_rule(address)
        if rule is not None:
            shown = host if literal is None else f"{host} ({address})"
            via = "" if literal is not None else f" resolves to {address}, which"
            raise CallbackRefusedError(
                rule,
                f"{shown}{via} is a {rule} address; callbacks go to public addresses unless "
                "ALIGNER_CALLBACK_ALLOW lists the host or its network",
            )
    return Target(parsed, addresses[0])


def _normal_host(host: str) -> str:
    return host.strip().rstrip(".").lower()


def address_literal(host: str) -> IPAddress | None:
    """``host`` as an address when it is written as one, in any form the resolver accepts."""
    try:
        return ipaddress.ip_address(host)
    except ValueError:
        pass
    try:
        # What getaddrinfo does with a numeric host: 2130706433, 127.1, 0x7f.1, 0177.0.0.1.
        return ipaddress.IPv4Address(socket.inet_aton(host))
    except (OSError, UnicodeError, ValueError):
        return None


def refused_rule(address: IPAddress) -> str | None:
    """Why ``address`` is refused by default (None: a public address)."""
    if isinstance(address, ipaddress.IPv6Address) and address.ipv4_mapped is not None:
        address = address.ipv4_mapped  # ::ffff:127.0.0.1 is 127.0.0.1
    for rule, hit in (
        ("unspecified", address.is_unspecified),
        ("loopback", address.is_loopback),
        ("link-local", address.is_link_local),
        ("multicast", address.is_multicast),
        ("reserved", address.is_reserved),
        ("private", address.is_private),
        ("non-public", not address.is_global),
    ):
        if hit:
            return rule
    return None


@dataclass(frozen=True)
class Answer:
    status: int


def post(
    target: Target,
    body: bytes,
    headers: dict[str, str],
    *,
    timeout_s: float,
    deadline_s: float,
    ssl_context: ssl.SSLContext | None = None,
) -> Answer:
    """POST ``body`` to the checked target; the answer's status (its body is not read).

    Each network operation waits at most ``timeout_s`` and all of them together at most
    ``deadline_s``. Raises httpcore errors (ConnectError, TimeoutException incl.
    DeadlineExceededError, ProtocolError, ...)."""
    deadline = time.monotonic() + deadline_s
    backend = _PinnedBackend(target.address, deadline)
    context = ssl_context if ssl_context is not None else ssl.create_default_context()
    per_op = {"connect": timeout_s, "read": timeout_s, "write": timeout_s, "pool": timeout_s}
    try:
        with (
            httpcore.ConnectionPool(
                ssl_context=context, network_backend=backend, retries=0
            ) as pool,
            pool.stream(
                "POST",
                str(target.url),
                headers=[("Host", target.url.netloc.decode("ascii")), *headers.items()],
                content=body,
                extensions={"timeout": per_op},
            ) as response,
        ):
            return Answer(response.status)
    except httpcore.TimeoutException as exc:
        if time.monotonic() >= deadline:
            raise DeadlineExceededError(
                f"no complete answer within the {deadline_s:g} s deadline"
            ) from exc
        raise


class _PinnedBackend(httpcore.NetworkBackend):
    """Connects to the one checked address whatever name the URL has; every stream it opens
    keeps to the deadline."""

    def __init__(self, address: IPAddress, deadline: float) -> None:
        self._address = address
        self._deadline = deadline
        self._inner = httpcore.SyncBackend()

    def connect_tcp(
        self,
        host: str,
        port: int,
        timeout: float | None = None,
        local_address: str | None = None,
        socket_options: Iterable[Any] | None = None,
    ) -> httpcore.NetworkStream:
        stream = self._inner.connect_tcp(
            str(self._address),
            port,
            timeout=_remaining(self._deadline, timeout),
            local_address=local_address,
            socket_options=socket_options,
        )
        return _DeadlineStream(stream, self._deadline)

    def connect_unix_socket(
        self,
        path: str,
        timeout: float | None = None,
        socket_options: Iterable[Any] | None = None,
    ) -> httpcore.NetworkStream:
        raise httpcore.ConnectError("webhooks are sent over TCP only")


class _DeadlineStream(httpcore.NetworkStream):
    def __init__(self, inner: httpcore.NetworkStream, deadline: float) -> None:
        self._inner = inner
        self._deadline = deadline

    def read(self, max_bytes: int, timeout: float | None = None) -> bytes:
        return self._inner.read(max_bytes, timeout=_remaining(self._deadline, timeout))

    def write(self, buffer: bytes, timeout: float | None = None) -> None:
        self._inner.write(buffer, timeout=_remaining(self._deadline, timeout))

    def close(self) -> None:
        self._inner.close()

    def start_tls(
        self,
        ssl_context: ssl.SSLContext,
        server_hostname: str | None = None,
        timeout: float | None = None,
    ) -> httpcore.NetworkStream:
        tls = self._inner.start_tls(
            ssl_context, server_hostname, timeout=_remaining(self._deadline, timeout)
        )
        return _DeadlineStream(tls, self._deadline)

    def get_extra_info(self, info: str) -> Any:
        return self._inner.get_extra_info(info)


def _remaining(deadline: float, timeout: float | None) -> float:
    left = deadline - time.monotonic()
    if left <= 0:
        raise DeadlineExceededError("the delivery deadline passed")
    return left if timeout is None else min(timeout, left)
