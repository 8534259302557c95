"""The Celery application shared by the API (sender), the workers and the robot gateway.

Reliability settings: late acks and reject-on-worker-lost (a task whose worker dies is
redelivered), prefetch 1 (a long registration never holds a second job hostage), soft and hard
time limits, and a broker visibility timeout longer than the hard limit so Redis does not hand
a running task to a second worker. Results are not stored: the database is the history.

Priorities: every message carries its job's priority (0 the most urgent .. 9 the least). On
Redis, kombu keeps one list per priority (``compute``, ``compute:1`` .. ``compute:9``) and a
worker pops the most urgent non-empty list first, so an urgent job overtakes the waiting ones
(not a running one: prefetch 1). kombu's SQLAlchemy transport (the embedded default) has no
priorities: there the queues are first come, first served. A process that publishes to its
SQLite file rings the consumers' doorbells (services.common.doorbell), which wakes an idle one
at once; a consumer polls the file once a second besides (every ``broker_poll_interval_s``,
0.05 s, where it has no doorbell).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from queue import Empty
from typing import Any

from celery import Celery, Task
from celery.signals import task_postrun, task_prerun
from kombu import Queue
from kombu.transport import sqlalchemy as kombu_sqlalchemy
from sqlalchemy import Engine, make_url

from services.common import doorbell, heartbeats, logs, metrics
from services.common.db import make_engine
from services.common.settings import BaseServiceSettings
from services.jobs.messages import COMPUTE_QUEUE, QUEUES, UPLOAD_QUEUE, Dispatch

log = logging.getLogger(__name__)

# Seconds between an idle consumer's polls while it has a doorbell: a message that arrives
# unannounced (nothing publishes without ringing; this is the safety net) waits this long.
DOORBELL_POLL_S = 1.0


class _EmbeddedBrokerChannel(kombu_sqlalchemy.Channel):
    """kombu's SQLAlchemy channel on an engine made as the database's is (WAL, a busy
    timeout). In SQLite's default rollback journal every poll's write lock blocks the
    publishers and every commit costs several fsyncs; in WAL one, and readers wait for no one.
    Whatever makes room in its prefetch window (an ack, a reject, a larger window) wakes the
    transport's wait for room; a published message rings the consumers' doorbells."""

    def _engine_from_config(self) -> Engine:
        return make_engine(self.connection.client.hostname)

    # kombu's stubs give its two base classes different signatures; this is the SQLAlchemy one's.
    def _put(self, queue: Any, payload: Any, **kwargs: Any) -> None:  # type: ignore[override]
        super()._put(queue, payload, **kwargs)  # committed
        self.connection.ring()

    def basic_ack(self, delivery_tag: Any, multiple: bool = False) -> None:
        super().basic_ack(delivery_tag, multiple)
        self.connection.room.set()

    def basic_reject(self, delivery_tag: Any, requeue: bool = False) -> None:
        super().basic_reject(delivery_tag, requeue)
        self.connection.room.set()

    def basic_qos(self, *args: Any, **kwargs: Any) -> None:
        super().basic_qos(*args, **kwargs)
        self.connection.room.set()


class _EmbeddedBrokerTransport(kombu_sqlalchemy.Transport):
    """kombu's SQLAlchemy transport. While a consumer could take a message it polls the
    database, then waits for its doorbell (rung by every publish) for up to DOORBELL_POLL_S,
    or without one sleeps ``polling_interval``. While none can (every pool process busy: the
    prefetch window is full) it asks nothing of the database and waits for room instead: the
    ack of the finished task (from the pool's result thread) wakes it, so the next message
    goes to the freed process at once. kombu sleeps its interval in every case."""

    Channel = _EmbeddedBrokerChannel

    def __init__(self, client: Any, **kwargs: Any) -> None:
        super().__init__(client, **kwargs)
        self.room = threading.Event()
        database = make_url(client.hostname).database
        # None for an in-memory database: nothing to share, nobody to ring
        self._doorbells = doorbell.directory_of(Path(database)) if database else None
        self._doorbell: doorbell.Doorbell | None = None
        self._doorbell_opened = False

    def ring(self) -> None:
        """Wake the consumers: a message was committed."""
        if self._doorbells is not None:
            doorbell.ring(self._doorbells)

    def _open_doorbell(self) -> None:
        """Once, before this consumer's first poll (so no message committed after that poll
        goes unannounced); one that cannot be made is logged once, and the consumer polls."""
        if not self._doorbell_opened and self._doorbells is not None:
            self._doorbell_opened = True
            self._doorbell = doorbell.Doorbell.open(self._doorbells)

    def _idle_wait(self, interval: float | None, timeout: float | None) -> None:
        """Between polls of a consumer with room: until its doorbell rings or the poll is
        due."""
        if self._doorbell is not None:
            self._doorbell.wait(
                DOORBELL_POLL_S if timeout is None else min(timeout, DOORBELL_POLL_S)
            )
        elif interval is not None:
            time.sleep(interval)

    def close_connection(self, connection: Any) -> None:
        if self._doorbell is not None:
            self._doorbell.close()
            self._doorbell = None
        super().close_connection(connection)

    # kombu's stubs give its two base classes different signatures; this is the virtual one's.
    def drain_events(self, connection: Any, timeout: Any = None) -> None:  # type: ignore[override]
        started = time.monotonic()
        interval = self.polling_interval
        if timeout and interval and interval > timeout:
            interval = timeout
        cycle = self.cycle
        assert cycle is not None  # set when the transport is made
        self._open_doorbell()
        while True:
            self.room.clear()
            full = not self._may_take_one()
            if not full:
                try:
                    cycle.get(self._deliver, timeout=timeout)
                    return
                except Empty:
                    pass  # room, nothing queued
            if timeout is not None and time.monotonic() - started >= timeout:
                raise TimeoutError()
            if full:  # an interval at most: room made some other way is seen then
                self.room.wait(interval)
            else:
                self._idle_wait(interval, timeout)

    def _may_take_one(self) -> bool:
        """Whether a channel with consumers has room in its prefetch window (a sender-only
        connection: True, it polls as kombu does)."""
        consuming = [ch for ch in self.channels if ch._consumers]
        return not consuming or any(ch.qos.can_consume() for ch in consuming)


def _embedded_transport(poll_interval_s: float) -> type:
    """The embedded broker's transport polling every ``poll_interval_s`` (its transport
    options go to create_engine, so the interval cannot be passed as one)."""
    return type(
        "EmbeddedBrokerTransport",
        (_EmbeddedBrokerTransport,),
        {"polling_interval": poll_interval_s, "__module__": __name__},
    )


def create_celery(settings: BaseServiceSettings) -> Celery:
    app = Celery("aligner", broker=settings.broker, set_as_current=False)
    if settings.is_embedded_broker:
        # Without the "sqla+" prefix kombu takes the transport class below and hands the
        # rest of the URL (sqlite:///...) to SQLAlchemy as before.
        app.conf.broker_url = settings.broker.removeprefix("sqla+")
        app.conf.broker_transport = _embedded_transport(settings.broker_poll_interval_s)
    app.conf.update(
        task_acks_late=True,
        task_reject_on_worker_lost=True,
        worker_prefetch_multiplier=1,
        task_queues=(Queue(COMPUTE_QUEUE), Queue(UPLOAD_QUEUE)),
        task_default_queue=COMPUTE_QUEUE,
        task_routes={
            "aligner.*": {"queue": COMPUTE_QUEUE},
            "robot_gateway.*": {"queue": UPLOAD_QUEUE},
        },
        task_soft_time_limit=settings.task_soft_time_limit_s,
        task_time_limit=settings.task_hard_time_limit_s,
        broker_transport_options=_transport_options(settings),
        broker_connection_retry_on_startup=True,
        broker_connection_timeout=3,
        task_ignore_result=True,
        task_serializer="json",
        accept_content=["json"],
        # A publish fails within about a second when the broker is down; the job row is
        # already committed and the sweep enqueues it again later.
        task_publish_retry_policy={
            "max_retries": 2,
            "interval_start": 0.1,
            "interval_step": 0.3,
            "interval_max": 0.5,
        },
        worker_cancel_long_running_tasks_on_connection_loss=False,
        worker_hijack_root_logger=False,
    )
    heartbeats.install(app, settings)
    return app


def _task_started(task: Task | None = None, **_: object) -> None:
    logs.clear()  # nothing of the previous task on this thread's lines
    if task is not None:
        metrics.TASKS_RUNNING.labels(task.name).inc()


def _task_ended(task: Task | None = None, **_: object) -> None:
    # After Celery's own "succeeded"/"failed" line, so that one carries the job's fields too.
    logs.clear()
    if task is not None:
        metrics.TASKS_RUNNING.labels(task.name).dec()


task_prerun.connect(_task_started, weak=False, dispatch_uid="aligner.task_started")
task_postrun.connect(_task_ended, weak=False, dispatch_uid="aligner.task_ended")


def _transport_options(settings: BaseServiceSettings) -> dict[str, object]:
    if settings.is_embedded_broker:
        return {}  # the channel makes its engine as the database's (make_engine)
    return {
        "visibility_timeout": settings.task_hard_time_limit_s + 300,
        # One step per API priority (kombu's default is 4 coarse steps, 0 3 6 9).
        "priority_steps": list(range(10)),
        "sep": ":",
    }


def make_dispatch(app: Celery) -> Dispatch:
    """A Dispatch that sends tasks by name; a broker outage is logged, not raised (the job is
    committed already and :func:`services.jobs.sweep.requeue_stale` sends it again)."""

    def dispatch(task: str, key: str, queue: str, priority: int, *, countdown: float = 0.0) -> None:
        try:
            app.send_task(
                task, args=[key], queue=queue, priority=priority, countdown=countdown or None
            )
        except Exception:
            log.exception("could not enqueue %s for %s; the sweep will retry", task, key)

    return dispatch


def broker_instance(app: Celery) -> str | None:
    """What tells the running broker server from the next one: Redis's ``run_id``, new at
    every start. None for the embedded broker (its messages are rows in a file: a restart
    loses none) and while the broker cannot be reached."""
    if not str(app.conf.broker_url or "").startswith("redis"):  # redis:// and rediss://
        return None
    try:
        with app.connection_for_read() as conn:
            conn.ensure_connection(max_retries=1, timeout=2)
            return str(conn.default_channel.client.info("server")["run_id"])
    except Exception:
        return None


def queue_depths(app: Celery) -> dict[str, int]:
    """Messages waiting in each queue (raises when the broker is unreachable)."""
    depths: dict[str, int] = {}
    with app.connection_for_write() as conn:
        conn.ensure_connection(max_retries=1, timeout=2)
        channel = conn.default_channel
        for name in QUEUES:
            declared = channel.queue_declare(queue=name, passive=False, durable=True)
            depths[name] = int(declared.message_count)
    return depths


def restore_unacked(settings: BaseServiceSettings, queues: Sequence[str]) -> int:
    """Embedded broker only: hand out again the messages of ``queues`` that a consumer took
    and never acknowledged. Call it only when no consumer of those queues is alive (``aligner
    serve`` after its one worker of them died): kombu's SQLAlchemy transport keeps such
    messages hidden for ever, where Redis would restore them after its visibility timeout.
    Returns how many came back."""
    if not settings.is_embedded_broker:
        return 0
    from sqlalchemy import text
    from sqlalchemy.exc import OperationalError

    from services.common.db import make_engine

    engine = make_engine(settings.broker.removeprefix("sqla+"))
    try:
        with engine.begin() as conn:
            if not conn.dialect.has_table(conn, "kombu_message"):
                return 0  # no worker ever connected
            names = ", ".join(f":q{i}" for i in range(len(queues)))
            result = conn.execute(
                text(
                    "UPDATE kombu_message SET visible = 1 WHERE visible = 0 AND queue_id IN "
                    f"(SELECT id FROM kombu_queue WHERE name IN ({names}))"
                ),
                {f"q{i}": q for i, q in enumerate(queues)},
            )
            return int(result.rowcount or 0)
    except OperationalError:
        log.exception("could not restore the unacknowledged messages of %s", ", ".join(queues))
        return 0
    finally:
        engine.dispose()
