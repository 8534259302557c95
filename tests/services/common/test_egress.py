"""Callback targets: every kind of internal address is refused by the check itself (no traffic
leaves this machine: names go to a stubbed resolver), the allow-list lets the factory's MES
through, and a POST connects only to the checked address, follows no redirect and ends at its
deadline."""

from __future__ import annotations

import ipaddress
import ssl
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from pydantic import ValidationError

from mock_controller.certs import make_self_signed
from services.common import egress
from services.common.egress import CallbackPolicy, CallbackRefusedError, check_url
from services.common.settings import BaseServiceSettings
from tests.support.receivers import DrippingReceiver, Receiver

NOBODY = CallbackPolicy()
LOOPBACK_ALLOWED = CallbackPolicy.parse(["127.0.0.0/8"])


def no_resolution(host: str, port: int) -> list[egress.IPAddress]:
    raise AssertionError(f"{host} was resolved: an address literal must be checked as written")


def stub_resolver(table: dict[str, list[str]]) -> egress.Resolver:
    def resolve(host: str, port: int) -> list[egress.IPAddress]:
        if host not in table:
            raise OSError(f"[Errno -2] Name or service not known: {host}")
        return [ipaddress.ip_address(a) for a in table[host]]

    return resolve


@pytest.mark.parametrize(
    ("url", "rule"),
    [
        ("http://127.0.0.1:8000/hook", "loopback"),
        ("http://127.255.1.2/", "loopback"),
        ("http://[::1]:8000/hook", "loopback"),
        ("http://0.0.0.0:8000/", "unspecified"),
        ("http://[::]/", "unspecified"),
        ("http://2130706433/", "loopback"),  # 127.0.0.1 as one decimal number
        ("http://127.1/", "loopback"),  # short form
        ("http://0x7f.1/", "loopback"),  # hexadecimal short form
        ("http://0x7f000001/", "loopback"),
        ("http://017700000001/", "loopback"),  # octal
        ("http://0177.0.0.1/", "invalid-url"),  # dotted with leading zeros: ambiguous
        ("http://[::ffff:127.0.0.1]/", "loopback"),  # IPv4-mapped IPv6
        ("http://[::ffff:7f00:1]/", "loopback"),
        ("http://169.254.169.254/latest/meta-data/", "link-local"),  # cloud metadata
        ("http://[fe80::1]/", "link-local"),
        ("http://10.0.0.1/", "private"),
        ("http://10.255.255.254/", "private"),
        ("http://172.16.0.1/", "private"),
        ("http://172.31.255.254/", "private"),
        ("http://192.168.1.20/", "private"),
        ("http://3232235796/", "private"),  # 192.168.1.20 as a number
        ("http://[::ffff:10.0.0.1]/", "private"),
        ("http://[fc00::1]/", "private"),
        ("http://[fd12:3456::1]/", "private"),
        ("http://224.0.0.1/", "multicast"),
        ("http://[ff02::1]/", "multicast"),
        ("http://240.0.0.1/", "reserved"),
        ("http://100.64.0.1/", "non-public"),  # carrier-grade NAT, shared address space
        ("ftp://mes.example.com/hook", "scheme"),
        ("file:///etc/passwd", "scheme"),
        ("gopher://mes.example.com/", "scheme"),
        ("mes.example.com/hook", "scheme"),
        ("http://mes:secret@93.184.216.34/hook", "credentials"),
    ],
)
def test_an_internal_or_odd_target_is_refused_naming_the_rule(url: str, rule: str) -> None:
    with pytest.raises(CallbackRefusedError) as refused:
        check_url(url, NOBODY, no_resolution)
    assert refused.value.rule == rule, refused.value.detail


def test_a_name_that_resolves_to_an_internal_address_is_refused() -> None:
    resolver = stub_resolver({
        "rebind.example.com": ["127.0.0.1"],
        "metadata.example.com": ["169.254.169.254"],
        "half.example.com": ["93.184.216.34", "10.1.2.3"],  # one bad address is enough
        "six.example.com": ["::1"],
    })  # fmt: skip
    for host, rule in (
        ("rebind.example.com", "loopback"),
        ("metadata.example.com", "link-local"),
        ("half.example.com", "private"),
        ("six.example.com", "loopback"),
    ):
        with pytest.raises(CallbackRefusedError) as refused:
            check_url(f"https://{host}/hook", NOBODY, resolver)
        assert refused.value.rule == rule
        assert host in refused.value.detail and "resolves to" in refused.value.detail


def test_a_public_target_is_pinned_to_the_address_checked() -> None:
    resolver = stub_resolver({"mes.example.com": ["93.184.216.34", "2606:2800:220:1::1"]})
    target = check_url("https://MES.example.com/hooks/aligner?x=1", NOBODY, resolver)
    assert target.address == ipaddress.ip_address("93.184.216.34")
    assert target.url.host == "mes.example.com" and target.port == 443
    assert check_url("http://93.184.216.34:8080/", NOBODY, no_resolution).port == 8080


def test_a_name_that_does_not_resolve_is_refused_as_unresolvable() -> None:
    with pytest.raises(egress.UnresolvableError) as refused:
        check_url("https://nowhere.example.com/", NOBODY, stub_resolver({}))
    assert refused.value.rule == "unresolvable"


def test_the_allow_list_admits_the_factory_mes_by_name_or_network_and_nothing_else() -> None:
    policy = CallbackPolicy.parse(["MES.plant.local", "10.20.0.0/16", "fd00:20::/32"])
    resolver = stub_resolver({"mes.plant.local": ["10.99.0.5"], "other.plant.local": ["10.99.0.6"]})
    assert check_url("http://mes.plant.local:9000/h", policy, resolver).address == (
        ipaddress.ip_address("10.99.0.5")
    )
    assert str(check_url("http://10.20.3.4/", policy, resolver).address) == "10.20.3.4"
    assert str(check_url("http://[fd00:20::7]/", policy, resolver).address) == "fd00:20::7"
    for url, rule in (
        ("http://other.plant.local/", "private"),
        ("http://10.21.0.1/", "private"),
        ("http://127.0.0.1/", "loopback"),
        ("ftp://mes.plant.local/", "scheme"),  # the scheme rule holds for allowed hosts too
    ):
        with pytest.raises(CallbackRefusedError) as refused:
            check_url(url, policy, resolver)
        assert refused.value.rule == rule


def test_the_allow_list_setting_is_comma_separated_and_a_bad_entry_stops_the_start(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("ALIGNER_CALLBACK_ALLOW", "mes.plant.local, 10.20.0.0/16,")
    policy = BaseServiceSettings().callback_policy
    assert policy.hosts == {"mes.plant.local"}
    assert policy.networks == (ipaddress.ip_network("10.20.0.0/16"),)
    monkeypatch.setenv("ALIGNER_CALLBACK_ALLOW", "http://mes.plant.local/")
    with pytest.raises(ValidationError, match="ALIGNER_CALLBACK_ALLOW"):
        BaseServiceSettings()


@pytest.fixture
def receiver() -> Iterator[Receiver]:
    r = Receiver()
    yield r
    r.close()


def post(url: str, resolver: egress.Resolver, **options: object) -> egress.Answer:
    target = check_url(url, LOOPBACK_ALLOWED, resolver)
    return egress.post(
        target,
        b"{}",
        {"Content-Type": "application/json"},
        timeout_s=float(options.get("timeout_s", 5.0)),  # type: ignore[arg-type]
        deadline_s=float(options.get("deadline_s", 5.0)),  # type: ignore[arg-type]
        ssl_context=options.get("ssl_context"),  # type: ignore[arg-type]
    )


def test_the_post_connects_to_the_checked_address_and_never_resolves_again(
    receiver: Receiver,
) -> None:
    calls: list[str] = []

    def rebinding(host: str, port: int) -> list[egress.IPAddress]:
        # An attacker's DNS: the checked answer first, an internal one afterwards.
        calls.append(host)
        return [ipaddress.ip_address("127.0.0.1" if len(calls) == 1 else "10.9.9.9")]

    # The name exists nowhere: any resolution after the check would fail the POST.
    answer = post(f"http://mes.plant.invalid:{receiver.port}/hook", rebinding)
    assert answer.status == 204 and calls == ["mes.plant.invalid"]
    headers, _ = receiver.received[0]
    assert headers["Host"] == f"mes.plant.invalid:{receiver.port}"


def test_tls_is_checked_against_the_name_while_connecting_to_the_pinned_address(
    tmp_path: Path,
) -> None:
    server_context, client_context = tls_contexts(tmp_path, "mes.plant.test")
    r = Receiver(tls=server_context)
    try:
        resolver = stub_resolver({"mes.plant.test": ["127.0.0.1"], "other.test": ["127.0.0.1"]})
        url = f"https://mes.plant.test:{r.port}/hook"
        assert post(url, resolver, ssl_context=client_context).status == 204
        assert r.received[0][0]["Host"] == f"mes.plant.test:{r.port}"
        # Same address, another name: the certificate does not match, nothing is sent.
        with pytest.raises(egress.httpcore.ConnectError, match=r"certificate|hostname"):
            post(f"https://other.test:{r.port}/hook", resolver, ssl_context=client_context)
        assert len(r.received) == 1
    finally:
        r.close()


def test_a_redirect_to_loopback_is_not_followed(receiver: Receiver) -> None:
    redirector = Receiver(status=302, headers={"Location": receiver.url})
    try:
        answer = post(redirector.url, no_resolution)
        assert answer.status == 302
        assert len(redirector.received) == 1 and receiver.received == []
    finally:
        redirector.close()


def test_a_dripping_receiver_is_cut_at_the_deadline_not_at_the_per_read_timeout() -> None:
    slow = DrippingReceiver(interval_s=0.3)  # each read gets a byte long before its timeout
    try:
        started = time.monotonic()
        with pytest.raises(egress.DeadlineExceededError, match="1 s deadline"):
            post(slow.url, no_resolution, timeout_s=2.0, deadline_s=1.0)
        elapsed = time.monotonic() - started
        assert slow.cut.wait(5), "the receiver was never hung up on"
    finally:
        slow.close()
    # Bounded by the deadline, not by (bytes of the answer) x (per-read timeout) = 90 s.
    assert 0.9 < elapsed < 2.0, elapsed


def tls_contexts(tmp_path: Path, name: str) -> tuple[ssl.SSLContext, ssl.SSLContext]:
    """A server context with a self-signed certificate for ``name`` and a client context that
    trusts only that certificate (and checks host names)."""
    cert_path, key_path, _ = make_self_signed(tmp_path, name, dns_names=(name,))
    server = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    server.load_cert_chain(cert_path, key_path)
    client = ssl.create_default_context(cafile=str(cert_path))
    return server, client
