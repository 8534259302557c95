"""Webhooks to the MES: an outbox in the database, signed POSTs, retries with backoff.

A delivery row is written in the same transaction as the state change it reports; the API's
sweep hands the due ones to a :class:`WebhookSender`, which sends them on a small pool of
threads (``webhook_concurrency``), each within ``webhook_deadline_s``, so one slow receiver
holds one thread for at most its deadline and never the sweep.

Every POST is signed the Standard Webhooks way (``webhook-id``, ``webhook-timestamp``,
``webhook-signature``: ``v1,<base64 HMAC-SHA256 of "id.timestamp.body">``) with the secret of
the API key that submitted the job; during a rotation the signature header carries one
signature per valid secret, space-separated. A receiver verifies with the
``standardwebhooks`` package, which also refuses a timestamp more than 5 minutes off (a
replayed POST). The target is checked again before each attempt (:mod:`services.common.egress`):
what a name resolves to may have changed since the job was submitted.
"""

from __future__ import annotations

import datetime as dt
import json
import logging
import ssl
import threading
from concurrent.futures import Future, ThreadPoolExecutor
from typing import TYPE_CHECKING, Any

import httpcore
from sqlalchemy.orm import Session, sessionmaker
from standardwebhooks import Webhook

from services.common import egress
from services.common import keys as keys_service
from services.common.models import Job, WebhookDelivery, utcnow
from services.common.repositories import keys as keys_repo
from services.common.repositories import webhooks as webhooks_repo
from services.common.secretbox import SecretBoxError

if TYPE_CHECKING:
    from services.common.settings import BaseServiceSettings

log = logging.getLogger(__name__)

# Errors of one attempt that a later attempt may not meet (the receiver down, slow, restarting).
_NETWORK_ERRORS = (
    httpcore.TimeoutException,
    httpcore.NetworkError,
    httpcore.ProtocolError,
    httpcore.UnsupportedProtocol,
    OSError,
)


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


def signature_headers(
    message_id: str, at: dt.datetime, body: str, secrets: list[bytes]
) -> dict[str, str]:
    """The Standard Webhooks headers of one attempt, one signature per secret."""
    return {
        "webhook-id": message_id,
        "webhook-timestamp": str(int(at.timestamp())),
        "webhook-signature": " ".join(Webhook(s).sign(message_id, at, body) for s in secrets),
    }


class WebhookSender:
    """Sends due deliveries on a bounded pool of threads; :meth:`send_due` never waits for one.

    ``resolver`` and ``ssl_context`` are the system's unless a test gives its own."""

    def __init__(
        self,
        factory: sessionmaker[Session],
        settings: BaseServiceSettings,
        *,
        resolver: egress.Resolver = egress.system_resolver,
        ssl_context: ssl.SSLContext | None = None,
    ) -> None:
        self._factory = factory
        self._settings = settings
        self._resolver = resolver
        self._ssl_context = ssl_context
        self._pool = ThreadPoolExecutor(
            max_workers=settings.webhook_concurrency, thread_name_prefix="webhook"
        )
        self._lock = threading.Lock()
        self._in_flight = 0

    def __enter__(self) -> WebhookSender:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Wait for the deliveries in flight (each ends by its deadline); start no more."""
        self._pool.shutdown(wait=True, cancel_futures=True)

    def send_due(self) -> list[Future[None]]:
        """Claim as many due deliveries as there are free threads and start them."""
        with self._lock:
            free = self._settings.webhook_concurrency - self._in_flight
        if free <= 0:
            return []
        with self._factory() as session:
            due = [(d.id, d.next_attempt_at) for d in webhooks_repo.due(session, utcnow(), free)]
        started = []
        for delivery_id, seen_next in due:
            # Held past the deadline so that another sweeping process does not send it too.
            hold = utcnow() + dt.timedelta(seconds=self._settings.webhook_deadline_s * 3)
            with self._factory() as session:
                if not webhooks_repo.try_claim(session, delivery_id, seen_next, hold):
                    session.rollback()
                    continue
                session.commit()
            with self._lock:
                self._in_flight += 1
            started.append(self._pool.submit(self._deliver, delivery_id))
        return started

    def _deliver(self, delivery_id: int) -> None:
        try:
            with self._factory() as session:
                delivery = session.get(WebhookDelivery, delivery_id)
                assert delivery is not None
                attempt(session, delivery, self._settings, self._resolver, self._ssl_context)
        except Exception:
            log.exception("webhook delivery %s failed unexpectedly", delivery_id)
        finally:
            with self._lock:
                self._in_flight -= 1


def deliver_due(
    factory: sessionmaker[Session],
    settings: BaseServiceSettings,
    *,
    resolver: egress.Resolver = egress.system_resolver,
    ssl_context: ssl.SSLContext | None = None,
) -> int:
    """Send the due deliveries (as many as ``webhook_concurrency``) and wait for them; how
    many were attempted."""
    with WebhookSender(factory, settings, resolver=resolver, ssl_context=ssl_context) as sender:
        return len(sender.send_due())


def attempt(
    session: Session,
    delivery: WebhookDelivery,
    settings: BaseServiceSettings,
    resolver: egress.Resolver = egress.system_resolver,
    ssl_context: ssl.SSLContext | None = None,
) -> None:
    """One POST of ``delivery``, recorded (and committed) on its row."""
    status: int | None = None
    error: str | None = None
    final = False
    url, body, event, message_id = delivery.url, delivery.body, delivery.event, delivery.message_id
    try:
        secrets = _secrets(session, delivery, settings)
    except SecretBoxError as exc:  # the operator may restore the right secrets key
        secrets, error = [], f"not signed: {exc}"
    # No transaction stays open while the receiver takes its time (SQLite would hold its lock).
    session.commit()
    try:
        if error is None:
            target = egress.check_url(url, settings.callback_policy, resolver)
            headers = {
                "Content-Type": "application/json",
                "X-Aligner-Event": event,
                **signature_headers(message_id, utcnow(), body, secrets),
            }
            answer = egress.post(
                target,
                body.encode(),
                headers,
                timeout_s=settings.webhook_timeout_s,
                deadline_s=settings.webhook_deadline_s,
                ssl_context=ssl_context,
            )
            status = answer.status
            if 300 <= status < 400:
                error = f"receiver answered HTTP {status}: redirects are not followed"
            elif not 200 <= status < 300:
                error = f"receiver answered HTTP {status}"
    except egress.UnresolvableError as exc:
        error = f"refused ({exc.rule}): {exc.detail}"
    except egress.CallbackRefusedError as exc:
        # The target is not allowed: sending again would not change that.
        error = f"refused ({exc.rule}): {exc.detail}"
        final = True
    except _NETWORK_ERRORS as exc:
        error = f"{type(exc).__name__}: {exc}"
    delivery.attempts += 1
    now = utcnow()
    delivery.last_status_code = status
    delivery.last_error = error
    if error is None:
        delivery.state = "delivered"
        delivery.delivered_at = now
        delivery.next_attempt_at = None
    elif final or delivery.attempts >= settings.webhook_max_attempts:
        delivery.state = "failed"
        delivery.next_attempt_at = None
    else:
        delay = settings.webhook_backoff_s * 4 ** (delivery.attempts - 1)
        delivery.next_attempt_at = now + dt.timedelta(seconds=delay)
    session.commit()


def _secrets(
    session: Session, delivery: WebhookDelivery, settings: BaseServiceSettings
) -> list[bytes]:
    """The signing secrets of the key that submitted the delivery's job (read at each attempt,
    so a rotation applies to the retries of older deliveries too)."""
    job = session.get(Job, delivery.job_id)
    key = keys_repo.get(session, job.submitted_by) if job and job.submitted_by else None
    return keys_service.webhook_secrets(
        key, settings.webhook_secret_box, settings.webhook_fallback_secret
    )
