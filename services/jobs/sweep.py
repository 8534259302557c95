"""The periodic sweep: jobs whose message the broker lost, and webhook deliveries that are due.

The database is the history and Redis here keeps nothing on disk, so a message can be lost
(broker restart, a worker killed with its message in hand). :func:`requeue_stale` re-sends
the next step of every such job through ``messages`` (the job's priority, its queue):

- ``queued``, or ``ready`` waiting for an upload, long after the last enqueue;
- ``registering`` / ``planning`` / ``uploading`` as soon as the holder's lease expired (its
  worker died), so the next live worker takes the job;
- all of those at once when the broker was restarted (Redis keeps nothing on disk here: a
  new server, a new ``run_id``, has lost every message the old one held);
- all of those that were sent before a worker was lost (its heartbeat stopped, or it was
  restarted without stopping cleanly), at once: a worker holds the messages it has received
  but not yet claimed (one waiting for each busy pool process), and a killed one takes them
  with it. Which ones is not known, so every unclaimed job sent before its last beat is sent
  again (once per lost worker).

Duplicates are harmless: every task claims its step in the database first. The sweep runs as
a daemon thread in the API process (it never forks); several API processes may each run one.
It only starts the due webhook deliveries: they run on the sender's own bounded threads.
"""

from __future__ import annotations

import datetime as dt
import logging
import threading
from collections.abc import Callable

from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session, sessionmaker

from services.common import heartbeats, webhooks
from services.common.models import utcnow
from services.common.settings import BaseServiceSettings
from services.jobs import messages
from services.jobs import repository as jobs_repo

log = logging.getLogger(__name__)


def requeue_stale(
    session: Session,
    *,
    requeue_after_s: float,
    dispatch: messages.Dispatch,
    heartbeat_max_age_s: float | None = None,
    heartbeat_interval_s: float = 0.0,
) -> list[str]:
    """Re-send the step of every job whose message may be lost; the ids re-sent.

    heartbeat_max_age_s : a worker not heard from for this long is lost (None: workers are
    not looked at); heartbeat_interval_s : how often they beat (a message sent up to one beat
    after a lost worker's last may have reached it).
    """
    now = utcnow()
    enqueued_before = now - dt.timedelta(seconds=requeue_after_s)
    if heartbeat_max_age_s is not None:
        lost = heartbeats.lost_workers(session, max_age_s=heartbeat_max_age_s)
        if lost:
            last_seen = max(row.seen_at for row in lost)
            reach = last_seen + dt.timedelta(seconds=heartbeat_interval_s)
            enqueued_before = max(enqueued_before, min(reach, now))
            log.warning(
                "worker(s) lost: %s; sending again what they may have held",
                ", ".join(row.name for row in lost),
            )
            heartbeats.drop(session, [row.name for row in lost])
    stale = jobs_repo.stale(session, now=now, enqueued_before=enqueued_before)
    for job in stale:
        job.enqueued_at = now
    session.commit()
    for job in stale:
        messages.send_stage(dispatch, job)
    return [job.id for job in stale]


def sweep_once(
    factory: sessionmaker[Session],
    settings: BaseServiceSettings,
    dispatch: messages.Dispatch,
    sender: webhooks.WebhookSender,
    broker_restarted: bool = False,
) -> tuple[list[str], int]:
    """(job ids enqueued again, webhook deliveries started). The deliveries run on the
    sender's threads: a slow receiver never holds the sweep. broker_restarted : every
    message sent so far is lost, so every job waiting on one is sent again now."""
    with factory() as session:
        requeued = requeue_stale(
            session,
            requeue_after_s=0.0 if broker_restarted else settings.requeue_after_s,
            dispatch=dispatch,
            heartbeat_max_age_s=settings.heartbeat_max_age_s,
            heartbeat_interval_s=settings.heartbeat_interval_s,
        )
    started = sender.send_due()
    return requeued, len(started)


class Sweeper:
    def __init__(
        self,
        factory: sessionmaker[Session],
        settings: BaseServiceSettings,
        dispatch: messages.Dispatch,
        sender: webhooks.WebhookSender | None = None,
        broker_instance: Callable[[], str | None] | None = None,
    ) -> None:
        """broker_instance : the running broker server's id (celery_app.broker_instance), or
        None where a restart loses nothing."""
        self._factory = factory
        self._settings = settings
        self._dispatch = dispatch
        self._broker_instance = broker_instance
        self._last_broker: str | None = None
        self._sender = sender or webhooks.WebhookSender(factory, settings)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="sweeper", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=10)
        self._sender.close()

    def _broker_restarted(self) -> bool:
        """Whether the broker is another server than at the last look (an unreachable one is
        no answer: the next look that reaches it tells)."""
        if self._broker_instance is None:
            return False
        current = self._broker_instance()
        if current is None:
            return False
        previous, self._last_broker = self._last_broker, current
        return previous is not None and previous != current

    def _run(self) -> None:
        while not self._stop.wait(self._settings.sweep_interval_s):
            try:
                restarted = self._broker_restarted()
                if restarted:
                    log.warning("the broker was restarted: sending again every waiting job")
                requeued, _ = sweep_once(
                    self._factory, self._settings, self._dispatch, self._sender, restarted
                )
                if requeued:
                    log.warning("enqueued again (message lost?): %s", ", ".join(requeued))
            except SQLAlchemyError as exc:
                log.warning("sweep skipped: database unavailable (%s)", exc.__class__.__name__)
            except Exception:
                log.exception("sweep failed")
