"""TLS client contexts for RWS 2.0 and FTPS: system CAs, insecure, or a pinned certificate.

Pinning: OmniCore controllers ship self-signed certificates. We fetch the certificate, compare
its SHA-256 with the configured fingerprint, then trust exactly that certificate for every
connection (OpenSSL checks it on each handshake, before any credentials are sent).
"""

from __future__ import annotations

import hashlib
import ssl

from services.robot_gateway.transport import (
    Rejected,
    TlsPolicy,
    Unreachable,
    normalise_fingerprint,
)


def certificate_fingerprint(der: bytes) -> str:
    return hashlib.sha256(der).hexdigest()


def client_context(
    policy: TlsPolicy, host: str, port: int, timeout_s: float = 5.0
) -> ssl.SSLContext:
    if policy.fingerprint_sha256:
        return pinned_context(policy.fingerprint_sha256, host, port, timeout_s)
    if not policy.verify:
        context = ssl.create_default_context()
        context.check_hostname = False
        context.verify_mode = ssl.CERT_NONE
        return context
    return ssl.create_default_context(cafile=policy.ca_file)


def pinned_context(fingerprint: str, host: str, port: int, timeout_s: float) -> ssl.SSLContext:
    try:
        pem = ssl.get_server_certificate((host, port), timeout=timeout_s)
    except (OSError, ssl.SSLError) as exc:
        raise Unreachable(f"cannot fetch the TLS certificate of {host}:{port}: {exc}") from exc
    actual = certificate_fingerprint(ssl.PEM_cert_to_DER_cert(pem))
    if actual != normalise_fingerprint(fingerprint):
        raise Rejected(
            "tls", f"certificate of {host}:{port} has SHA-256 {actual}, not the pinned one"
        )
    context = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
    context.check_hostname = False  # the pin identifies the controller, not its host name
    context.verify_mode = ssl.CERT_REQUIRED
    context.verify_flags |= ssl.VERIFY_X509_PARTIAL_CHAIN  # trust the leaf itself
    context.load_verify_locations(cadata=pem)
    return context
