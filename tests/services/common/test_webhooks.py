"""Webhooks against a real local HTTP receiver: Standard Webhooks signatures checked with the
``standardwebhooks`` package (as a receiver would), per-key secrets and their rotation, replays
refused, retries with backoff, the target checked again at delivery."""

from __future__ import annotations

import datetime as dt
import ipaddress
from collections.abc import Iterator

import pytest
import standardwebhooks.webhooks
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker
from standardwebhooks import Webhook, WebhookVerificationError

from services.common import egress, keys, webhooks
from services.common.models import WebhookDelivery, utcnow
from services.common.settings import BaseServiceSettings
from services.common.storage import LocalArtifactStore
from services.jobs import actions, stages
from tests.support import jobs as factory
from tests.support.fixtures import Sent
from tests.support.receivers import Receiver

SECRET = "test-secret"
# The receivers below listen on loopback: allowed here as a factory allows its MES.
ALLOW_LOOPBACK = "127.0.0.0/8"


def settings_for_tests(**overrides: object) -> BaseServiceSettings:
    values: dict[str, object] = {
        "webhook_secret": SECRET,
        "webhook_backoff_s": 0.01,
        "callback_allow": ALLOW_LOOPBACK,
        **overrides,
    }
    return BaseServiceSettings(**values)  # type: ignore[arg-type]


@pytest.fixture
def receiver() -> Iterator[Receiver]:
    r = Receiver(fail_first=2)
    yield r
    r.close()


def deliver_until_settled(
    sessions: sessionmaker[Session],
    settings: BaseServiceSettings,
    rounds: int,
    resolver: egress.Resolver = egress.system_resolver,
) -> list[WebhookDelivery]:
    for _ in range(rounds):
        webhooks.deliver_due(sessions, settings, resolver=resolver)
        with sessions() as session:
            for row in session.scalars(select(WebhookDelivery)):
                if row.state == "pending":  # skip the backoff wait in the test
                    row.next_attempt_at = utcnow()
            session.commit()
    with sessions() as session:
        return list(session.scalars(select(WebhookDelivery)))


def new_key(sessions: sessionmaker[Session], settings: BaseServiceSettings) -> tuple[str, str]:
    """A mes key with its own webhook secret: (key id, secret)."""
    secret = keys.new_webhook_secret()
    with sessions() as session:
        row, _ = keys.create_key(
            session,
            name="mes-line-1",
            role="mes",
            sealed_webhook_secret=settings.webhook_secret_box.seal(secret),
        )
        return row.id, secret


def failed_job(
    sessions: sessionmaker[Session],
    store: LocalArtifactStore,
    url: str,
    submitted_by: str | None = None,
    order_id: str = "ORD-1",
) -> str:
    """A job of ``submitted_by`` that failed: one webhook queued for ``url``."""
    job_id = factory.submit(
        sessions, store, callback_url=url, submitted_by=submitted_by, order_id=order_id
    )
    factory.fail(sessions, job_id, "model.ply: not a PLY file")
    return job_id


def test_signed_delivery_retried_until_the_receiver_accepts(
    sessions: sessionmaker[Session], store: LocalArtifactStore, sent: Sent, receiver: Receiver
) -> None:
    settings = settings_for_tests()
    key_id, secret = new_key(sessions, settings)
    job_id = factory.submit(
        sessions, store, dispatch=sent, callback_url=receiver.url, submitted_by=key_id
    )
    with sessions() as session:
        actions.perform(session, "cancel", job_id, actor="operator:ann", dispatch=sent)
        actions.perform(session, "retry", job_id, actor="operator:ann", dispatch=sent)
        claim = stages.claim_stage(session, job_id, "register", lease_s=30, max_attempts=3)
        assert isinstance(claim, stages.Claim)
        stages.fail_stage(session, claim, kind="input", message="model.ply: not a PLY file")
    rows = deliver_until_settled(sessions, settings, rounds=4)
    assert [(r.event, r.state, r.attempts, r.last_status_code) for r in rows] == [
        ("job.failed", "delivered", 3, 204)
    ]
    # One message: the same webhook-id on every attempt, so the receiver can drop repeats.
    assert {h["webhook-id"] for h, _ in receiver.received} == {rows[0].message_id}
    headers, body = receiver.received[-1]
    payload = Webhook(secret).verify(body, headers)  # what the receiver runs
    assert payload["event"] == "job.failed" and payload["job_id"] == job_id
    assert payload["error"] == "model.ply: not a PLY file"
    assert headers["X-Aligner-Event"] == "job.failed"
    with pytest.raises(WebhookVerificationError):
        Webhook(keys.new_webhook_secret()).verify(body, headers)
    with pytest.raises(WebhookVerificationError):  # the global secret is not this key's
        Webhook(SECRET.encode()).verify(body, headers)


def test_a_replayed_webhook_is_refused_by_the_receiver(
    sessions: sessionmaker[Session],
    store: LocalArtifactStore,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    settings = settings_for_tests()
    key_id, secret = new_key(sessions, settings)
    r = Receiver()
    try:
        failed_job(sessions, store, r.url, key_id)
        deliver_until_settled(sessions, settings, rounds=1)
    finally:
        r.close()
    headers, body = r.received[0]
    receiver = Webhook(secret)
    receiver.verify(body, headers)
    # Sent again with a fresh timestamp: the signature covers the timestamp, so it fails.
    fresh = {**headers, "webhook-timestamp": str(int(utcnow().timestamp()) + 1)}
    with pytest.raises(WebhookVerificationError, match="No matching signature"):
        receiver.verify(body, fresh)
    # Sent again unchanged ten minutes later: too old for the verifier's 5-minute tolerance.

    class Later(dt.datetime):
        @classmethod
        def now(cls, tz: dt.tzinfo | None = None) -> Later:
            return super().now(tz) + dt.timedelta(minutes=10)  # type: ignore[return-value]

    monkeypatch.setattr(standardwebhooks.webhooks, "datetime", Later)
    with pytest.raises(WebhookVerificationError, match="too old"):
        receiver.verify(body, headers)


def test_during_a_rotation_both_secrets_verify_and_after_it_only_the_new_one(
    sessions: sessionmaker[Session], store: LocalArtifactStore
) -> None:
    settings = settings_for_tests()
    key_id, old = new_key(sessions, settings)
    r = Receiver()
    try:
        with sessions() as session:
            _, new = keys.rotate_webhook_secret(session, key_id, settings.webhook_secret_box)
            with pytest.raises(keys.RotationStateError, match="in progress"):
                keys.rotate_webhook_secret(session, key_id, settings.webhook_secret_box)
        failed_job(sessions, store, r.url, key_id, order_id="ORD-ROT")
        deliver_until_settled(sessions, settings, rounds=1)
        with sessions() as session:
            keys.finish_webhook_rotation(session, key_id)
            with pytest.raises(keys.RotationStateError, match="no webhook secret rotation"):
                keys.finish_webhook_rotation(session, key_id)
        failed_job(sessions, store, r.url, key_id, order_id="ORD-AFTER")
        deliver_until_settled(sessions, settings, rounds=1)
    finally:
        r.close()
    (during, during_body), (after, after_body) = r.received
    assert len(during["webhook-signature"].split(" ")) == 2
    Webhook(old).verify(during_body, during)  # a receiver not yet switched
    Webhook(new).verify(during_body, during)  # a receiver already switched
    assert len(after["webhook-signature"].split(" ")) == 1
    Webhook(new).verify(after_body, after)
    with pytest.raises(WebhookVerificationError):
        Webhook(old).verify(after_body, after)


def test_a_key_without_its_own_secret_signs_with_the_global_one_until_rotated(
    sessions: sessionmaker[Session], store: LocalArtifactStore
) -> None:
    settings = settings_for_tests()
    with sessions() as session:
        legacy, _ = keys.create_key(session, name="old-mes", role="mes")  # before per-key secrets
        legacy_id = legacy.id
    r = Receiver()
    try:
        failed_job(sessions, store, r.url, legacy_id)
        failed_job(sessions, store, r.url, None, order_id="ORD-NOKEY")  # e.g. a CLI job
        deliver_until_settled(sessions, settings, rounds=1)
        with sessions() as session:
            _, own = keys.rotate_webhook_secret(session, legacy_id, settings.webhook_secret_box)
        failed_job(sessions, store, r.url, legacy_id, order_id="ORD-ROT")
        deliver_until_settled(sessions, settings, rounds=1)
    finally:
        r.close()
    for headers, body in r.received[:2]:
        Webhook(SECRET.encode()).verify(body, headers)
    headers, body = r.received[2]  # the rotation from the global secret to its own
    Webhook(SECRET.encode()).verify(body, headers)
    Webhook(own).verify(body, headers)


def test_the_target_is_checked_again_at_delivery(
    sessions: sessionmaker[Session], store: LocalArtifactStore, receiver: Receiver
) -> None:
    """The name pointed at a public address when the job was submitted; by the time the
    webhook is sent it points at loopback (what a DNS rebinding attacker does)."""
    url = f"http://mes.rebind.test:{receiver.port}/hook"
    public = [ipaddress.ip_address("93.184.216.34")]
    assert egress.check_url(url, egress.CallbackPolicy(), lambda h, p: public)
    failed_job(sessions, store, url)
    to_loopback: egress.Resolver = lambda h, p: [ipaddress.ip_address("127.0.0.1")]  # noqa: E731
    rows = deliver_until_settled(
        sessions, settings_for_tests(callback_allow=""), rounds=2, resolver=to_loopback
    )
    assert [(r.state, r.attempts, r.last_status_code) for r in rows] == [("failed", 1, None)]
    assert rows[0].last_error is not None and rows[0].last_error.startswith("refused (loopback)")
    assert receiver.received == []
    # The factory's MES allowed by name: delivered to the address the name resolved to.
    failed_job(sessions, store, url, order_id="ORD-2")
    allowed = settings_for_tests(callback_allow="mes.rebind.test", webhook_max_attempts=1)
    rows = deliver_until_settled(sessions, allowed, rounds=1, resolver=to_loopback)
    assert rows[-1].state == "failed" and rows[-1].last_status_code == 500  # fail_first=2
    assert receiver.received[0][0]["Host"] == f"mes.rebind.test:{receiver.port}"


def test_a_redirect_is_recorded_not_followed(
    sessions: sessionmaker[Session], store: LocalArtifactStore
) -> None:
    inner = Receiver()
    redirector = Receiver(status=302, headers={"Location": inner.url})
    try:
        failed_job(sessions, store, redirector.url)
        rows = deliver_until_settled(sessions, settings_for_tests(webhook_max_attempts=2), 2)
    finally:
        redirector.close()
        inner.close()
    assert [(r.state, r.attempts, r.last_status_code) for r in rows] == [("failed", 2, 302)]
    assert rows[0].last_error == "receiver answered HTTP 302: redirects are not followed"
    assert len(redirector.received) == 2 and inner.received == []


def test_backoff_grows_and_delivery_fails_after_the_cap(
    sessions: sessionmaker[Session], store: LocalArtifactStore
) -> None:
    r = Receiver(fail_first=100)
    try:
        failed_job(sessions, store, r.url)
        settings = settings_for_tests(webhook_backoff_s=10, webhook_max_attempts=3)
        webhooks.deliver_due(sessions, settings)
        with sessions() as session:
            row = session.scalars(select(WebhookDelivery)).one()
            assert row.state == "pending" and row.last_status_code == 500
            assert row.next_attempt_at is not None
            delay = (row.next_attempt_at - utcnow()).total_seconds()
            assert 8 < delay <= 10  # backoff 10 s after the first failure
        # Not due yet: nothing is sent.
        assert webhooks.deliver_due(sessions, settings) == 0
        rows = deliver_until_settled(sessions, settings, rounds=3)
        assert [(x.state, x.attempts) for x in rows] == [("failed", 3)]
        assert len(r.received) == 3
    finally:
        r.close()
