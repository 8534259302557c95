"""The periodic sweep: webhook deliveries that are due, and jobs whose message was lost.

Runs as a daemon thread in the API process (it never forks, unlike a prefork worker). Several
API processes may each run one: deliveries and stages are claimed in the database first.
"""

from __future__ import annotations

import logging
import threading

import httpx
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session, sessionmaker

from services.common import jobs, webhooks
from services.common.settings import BaseServiceSettings

log = logging.getLogger(__name__)


def sweep_once(
    factory: sessionmaker[Session],
    settings: BaseServiceSettings,
    dispatch: jobs.Dispatch,
    client: httpx.Client,
) -> tuple[list[str], int]:
    """(job ids enqueued again, webhook deliveries attempted)."""
    with factory() as session:
        requeued = jobs.requeue_stale(
            session, requeue_after_s=settings.requeue_after_s, dispatch=dispatch
        )
    delivered = webhooks.deliver_due(factory, settings, client)
    return requeued, delivered


class Sweeper:
    def __init__(
        self,
        factory: sessionmaker[Session],
        settings: BaseServiceSettings,
        dispatch: jobs.Dispatch,
    ) -> None:
        self._factory = factory
        self._settings = settings
        self._dispatch = dispatch
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="sweeper", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=10)

    def _run(self) -> None:
        with httpx.Client(follow_redirects=False) as client:
            while not self._stop.wait(self._settings.sweep_interval_s):
                try:
                    requeued, _ = sweep_once(self._factory, self._settings, self._dispatch, client)
                    if requeued:
                        log.warning("enqueued again (message lost?): %s", ", ".join(requeued))
                except SQLAlchemyError as exc:
                    log.warning("sweep skipped: database unavailable (%s)", exc.__class__.__name__)
                except Exception:
                    log.exception("sweep failed")
