"""Webhooks against a real local HTTP receiver: signature, retries with backoff, records."""

from __future__ import annotations

import json
import threading
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import httpx
import pytest
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from services.common import webhooks
from services.common.models import WebhookDelivery, utcnow
from services.common.settings import BaseServiceSettings
from services.common.storage import LocalArtifactStore
from services.jobs import actions, stages
from tests.services.jobs.test_jobs import submit
from tests.support.fixtures import Sent

SECRET = "test-secret"


class Receiver:
    def __init__(self, fail_first: int) -> None:
        self.fail_first = fail_first
        self.received: list[tuple[dict[str, str], bytes]] = []
        receiver = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self) -> None:
                body = self.rfile.read(int(self.headers["Content-Length"]))
                receiver.received.append((dict(self.headers), body))
                status = 500 if len(receiver.received) <= receiver.fail_first else 204
                self.send_response(status)
                self.send_header("Content-Length", "0")
                self.end_headers()

            def log_message(self, *args: object) -> None:
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}/hook"
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


@pytest.fixture
def receiver() -> Iterator[Receiver]:
    r = Receiver(fail_first=2)
    yield r
    r.close()


def deliver_until_settled(
    sessions: sessionmaker[Session], settings: BaseServiceSettings, rounds: int
) -> list[WebhookDelivery]:
    with httpx.Client() as client:
        for _ in range(rounds):
            webhooks.deliver_due(sessions, settings, client)
            with sessions() as session:
                for row in session.scalars(select(WebhookDelivery)):
                    if row.state == "pending":  # skip the backoff wait in the test
                        row.next_attempt_at = utcnow()
                session.commit()
    with sessions() as session:
        return list(session.scalars(select(WebhookDelivery)))


def test_signed_delivery_retried_until_the_receiver_accepts(
    sessions: sessionmaker[Session], store: LocalArtifactStore, sent: Sent, receiver: Receiver
) -> None:
    job = submit(sessions, store, sent, callback_url=receiver.url)
    with sessions() as session:
        actions.perform(
            session, "cancel", job.id, actor="operator:ann", dispatch=sent
        )  # not a webhook state
        actions.perform(session, "retry", job.id, actor="operator:ann", dispatch=sent)
        claim = stages.claim_stage(session, job.id, "register", lease_s=30, max_attempts=3)
        assert isinstance(claim, stages.Claim)
        stages.fail_stage(session, claim, kind="input", message="model.ply: not a PLY file")
    settings = BaseServiceSettings(webhook_secret=SECRET, webhook_backoff_s=0.01)
    rows = deliver_until_settled(sessions, settings, rounds=4)
    assert [(r.event, r.state, r.attempts, r.last_status_code) for r in rows] == [
        ("job.failed", "delivered", 3, 204)
    ]
    headers, body = receiver.received[-1]
    assert webhooks.verify_signature(body, SECRET, headers[webhooks.SIGNATURE_HEADER])
    assert not webhooks.verify_signature(body, "other", headers[webhooks.SIGNATURE_HEADER])
    payload = json.loads(body)
    assert payload["event"] == "job.failed" and payload["job_id"] == job.id
    assert payload["error"] == "model.ply: not a PLY file"


def test_backoff_grows_and_delivery_fails_after_the_cap(
    sessions: sessionmaker[Session], store: LocalArtifactStore, sent: Sent
) -> None:
    r = Receiver(fail_first=100)
    try:
        job = submit(sessions, store, sent, callback_url=r.url)
        with sessions() as session:
            claim = stages.claim_stage(session, job.id, "register", lease_s=30, max_attempts=3)
            assert isinstance(claim, stages.Claim)
            stages.fail_stage(session, claim, kind="input", message="bad")
        settings = BaseServiceSettings(
            webhook_secret=SECRET, webhook_backoff_s=10, webhook_max_attempts=3
        )
        with httpx.Client() as client:
            webhooks.deliver_due(sessions, settings, client)
            with sessions() as session:
                row = session.scalars(select(WebhookDelivery)).one()
                assert row.state == "pending" and row.last_status_code == 500
                assert row.next_attempt_at is not None
                delay = (row.next_attempt_at - utcnow()).total_seconds()
                assert 8 < delay <= 10  # backoff 10 s after the first failure
            # Not due yet: nothing is sent.
            assert webhooks.deliver_due(sessions, settings, client) == 0
        rows = deliver_until_settled(sessions, settings, rounds=3)
        assert [(x.state, x.attempts) for x in rows] == [("failed", 3)]
        assert len(r.received) == 3
    finally:
        r.close()
