"""Which workers consume which queues: each worker process writes a heartbeat row every
``heartbeat_interval_s`` while its consumer is connected and its pool has a live process;
/readyz answers 503 while a queue has no fresh heartbeat (no worker would run its tasks).

A worker that stops cleanly deletes its row. One that is killed leaves it: the row ages past
``heartbeat_max_age_s``, or, when the worker is restarted under the same name sooner, its
first beat finds the row of another process and keeps that one's last beat as a row of its
own (``name#pid``). Those rows are the lost workers (:func:`lost_workers`): the sweep sends
again what they may have held without having claimed it yet.

The heartbeat is a Celery consumer bootstep, so it runs in the worker's main process on the
worker's own timer, for the compute worker and the gateway alike.
"""

from __future__ import annotations

import datetime as dt
import logging
import os
from typing import Any, ClassVar

from celery import Celery, bootsteps
from sqlalchemy import delete, or_, select
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session

from services.common.db import make_engine, make_session_factory
from services.common.models import WorkerHeartbeat, utcnow
from services.common.settings import BaseServiceSettings

log = logging.getLogger(__name__)


def beat(session: Session, name: str, queues: list[str], pid: int, first: bool = False) -> None:
    """This worker process is alive. first : its first beat (a row of another process under
    this name is then one that was killed: kept as ``name#pid`` for the sweep)."""
    row = session.get(WorkerHeartbeat, name)
    if row is None:
        row = WorkerHeartbeat(name=name, queues=",".join(queues), pid=pid)
        session.add(row)
    elif first and row.pid != pid:
        session.merge(
            WorkerHeartbeat(
                name=f"{name}#{row.pid}"[:255], queues=row.queues, pid=row.pid, seen_at=row.seen_at
            )
        )
    row.queues, row.pid, row.seen_at = ",".join(queues), pid, utcnow()
    session.commit()


def forget(session: Session, name: str) -> None:
    """A worker stopping cleanly says so (readiness does not wait for the row to age)."""
    drop(session, [name])
    session.commit()


def consumed_queues(session: Session, *, max_age_s: float) -> set[str]:
    """The queues at least one worker consumed within the last ``max_age_s``."""
    since = utcnow() - dt.timedelta(seconds=max_age_s)
    rows = session.scalars(select(WorkerHeartbeat.queues).where(WorkerHeartbeat.seen_at >= since))
    return {queue for queues in rows for queue in queues.split(",") if queue}


def lost_workers(session: Session, *, max_age_s: float) -> list[WorkerHeartbeat]:
    """The rows of workers that stopped without saying so: no beat within ``max_age_s``, or
    a process of the same name has started since (``name#pid``)."""
    since = utcnow() - dt.timedelta(seconds=max_age_s)
    return list(
        session.scalars(
            select(WorkerHeartbeat).where(
                or_(WorkerHeartbeat.seen_at < since, WorkerHeartbeat.name.contains("#"))
            )
        )
    )


def drop(session: Session, names: list[str]) -> None:
    """Delete the rows of ``names`` (in the caller's transaction; a row another sweep has
    deleted already is no error)."""
    session.execute(delete(WorkerHeartbeat).where(WorkerHeartbeat.name.in_(names)))


def _pool_alive(pool: Any) -> bool:
    """A prefork pool with at least one live process; other pools (threads) count as alive."""
    processes = getattr(getattr(pool, "_pool", None), "_pool", None)
    if processes is None:
        return True
    return any(p.is_alive() for p in processes)


def install(app: Celery, settings: BaseServiceSettings) -> None:
    """Add the heartbeat step to ``app``'s workers."""

    class Heartbeat(bootsteps.StartStopStep):
        requires: ClassVar[set[str]] = {"celery.worker.consumer.tasks:Tasks"}

        def __init__(self, consumer: Any, **kwargs: Any) -> None:
            super().__init__(consumer, **kwargs)
            self.timer_ref: Any = None
            self.sessions: Any = None
            self.first = True

        def start(self, consumer: Any) -> None:
            self.sessions = make_session_factory(make_engine(settings.db_url))
            self.timer_ref = consumer.timer.call_repeatedly(
                settings.heartbeat_interval_s, self.beat, (consumer,), priority=10
            )
            self.beat(consumer)

        def beat(self, consumer: Any) -> None:
            connection = consumer.connection
            if connection is None or not connection.connected or consumer.task_consumer is None:
                return
            if not _pool_alive(consumer.pool):
                return
            queues = [q.name for q in consumer.task_consumer.queues]
            try:
                with self.sessions() as session:
                    beat(session, consumer.hostname, queues, os.getpid(), self.first)
                self.first = False
            except SQLAlchemyError as exc:
                log.warning("heartbeat not written: %s", exc.__class__.__name__)

        def stop(self, consumer: Any) -> None:
            if self.timer_ref is not None:
                self.timer_ref.cancel()
                self.timer_ref = None
            if self.sessions is not None:
                try:
                    with self.sessions() as session:
                        forget(session, consumer.hostname)
                except SQLAlchemyError:
                    pass

    app.steps["consumer"].add(Heartbeat)
