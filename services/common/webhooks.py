"""Webhooks to the MES: an outbox in the database, signed POSTs, retries with backoff.

A delivery row is written in the same transaction as the state change it reports; a sweeper
in the worker process (:func:`deliver_due`) sends the due ones. Each body is signed with
HMAC-SHA256 under the shared secret ``ALIGNER_WEBHOOK_SECRET``: the header
``X-Aligner-Signature: sha256=<hex>`` lets the receiver check it with :func:`verify_signature`.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import hmac
import json
from typing import TYPE_CHECKING, Any

import httpx
from sqlalchemy.orm import Session, sessionmaker

from services.common.models import WebhookDelivery, utcnow
from services.common.repositories import webhooks as webhooks_repo

if TYPE_CHECKING:
    from services.common.models import Job
    from services.common.settings import BaseServiceSettings

SIGNATURE_HEADER = "X-Aligner-Signature"


def sign(body: bytes, secret: str) -> str:
    return "sha256=" + hmac.new(secret.encode(), body, hashlib.sha256).hexdigest()


def verify_signature(body: bytes, secret: str, header_value: str) -> bool:
    return hmac.compare_digest(sign(body, secret), header_value)


def add_delivery(session: Session, job: Job, event: str, extra: dict[str, Any]) -> None:
    """Queue one POST to the job's callback_url (no commit: part of the caller's transaction)."""
    if not job.callback_url:
        return
    now = utcnow()
    body = {
        "event": event,
        "job_id": job.id,
        "order_id": job.order_id,
        "case_id": job.case_id,
        "arch": job.arch,
        "stage": job.stage,
        "state": job.state,
        "registration_status": job.registration_status,
        "upload_state": job.upload_state,
        "error": job.error,
        "at": now.isoformat(),
        **extra,
    }
    session.add(
        WebhookDelivery(
            job_id=job.id,
            event=event,
            url=job.callback_url,
            body=json.dumps(body, sort_keys=True),
            state="pending",
            attempts=0,
            next_attempt_at=now,
            created_at=now,
        )
    )


def deliver_due(
    factory: sessionmaker[Session],
    settings: BaseServiceSettings,
    client: httpx.Client,
    *,
    limit: int = 50,
) -> int:
    """Send the due deliveries once each; returns how many were attempted."""
    assert settings.webhook_secret is not None
    secret = settings.webhook_secret.get_secret_value()
    attempted = 0
    with factory() as session:
        now = utcnow()
        due = [(d.id, d.next_attempt_at) for d in webhooks_repo.due(session, now, limit)]
    for delivery_id, seen_next in due:
        with factory() as session:
            hold = utcnow() + dt.timedelta(seconds=settings.webhook_timeout_s * 3)
            if not webhooks_repo.try_claim(session, delivery_id, seen_next, hold):
                session.rollback()
                continue
            session.commit()
            delivery = session.get(WebhookDelivery, delivery_id)
            assert delivery is not None
            attempted += 1
            _attempt(session, delivery, settings, secret, client)
    return attempted


def _attempt(
    session: Session,
    delivery: WebhookDelivery,
    settings: BaseServiceSettings,
    secret: str,
    client: httpx.Client,
) -> None:
    body = delivery.body.encode()
    delivery.attempts += 1
    status: int | None = None
    error: str | None = None
    try:
        response = client.post(
            delivery.url,
            content=body,
            headers={
                "Content-Type": "application/json",
                SIGNATURE_HEADER: sign(body, secret),
                "X-Aligner-Event": delivery.event,
                "X-Aligner-Delivery": str(delivery.id),
            },
            timeout=settings.webhook_timeout_s,
        )
        status = response.status_code
        if not 200 <= status < 300:
            error = f"receiver answered HTTP {status}"
    except httpx.HTTPError as exc:
        error = f"{type(exc).__name__}: {exc}"
    now = utcnow()
    delivery.last_status_code = status
    delivery.last_error = error
    if error is None:
        delivery.state = "delivered"
        delivery.delivered_at = now
        delivery.next_attempt_at = None
    elif delivery.attempts >= settings.webhook_max_attempts:
        delivery.state = "failed"
        delivery.next_attempt_at = None
    else:
        delay = settings.webhook_backoff_s * 4 ** (delivery.attempts - 1)
        delivery.next_attempt_at = now + dt.timedelta(seconds=delay)
    session.commit()
