"""The sweep re-sends what the broker lost, for every step a job waits on: a message is
dropped from a real Redis broker and must come back, on its queue, with the job's priority.
A slow webhook receiver delays neither the sweep nor the other webhooks."""

from __future__ import annotations

import base64
import datetime as dt
import json
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import redis
from sqlalchemy import select, update
from sqlalchemy.orm import Session, sessionmaker

from services.common import celery_app, heartbeats
from services.common.celery_app import create_celery, make_dispatch
from services.common.models import Job, WebhookDelivery, WorkerHeartbeat, utcnow
from services.common.settings import BaseServiceSettings
from services.common.storage import LocalArtifactStore
from services.jobs import messages, sweep, transfers
from services.jobs import repository as jobs_repo
from tests.support import jobs as factory
from tests.support.fixtures import Sent
from tests.support.processes import PrivateRedis, wait_for
from tests.support.receivers import DrippingReceiver, Receiver

PRIORITY = 3


@pytest.fixture
def broker(redis_db: str, tmp_path: object) -> Iterator[tuple[messages.Dispatch, redis.Redis]]:
    app = create_celery(BaseServiceSettings(broker_url=redis_db, data_dir=tmp_path))  # type: ignore[arg-type]
    client = redis.Redis.from_url(redis_db)
    yield make_dispatch(app), client
    client.close()


def queued(client: redis.Redis, queue: str) -> list[tuple[str, str]]:
    """(task, job id) of the messages waiting on ``queue`` at the job's priority."""
    out = []
    for raw in client.lrange(f"{queue}:{PRIORITY}", 0, -1):
        message = json.loads(raw)
        args = json.loads(base64.b64decode(message["body"]))[0]
        out.append((message["headers"]["task"], args[0]))
    return out


def age(sessions: sessionmaker[Session], job_id: str, seconds: float) -> None:
    """Move the job's last enqueue ``seconds`` into the past."""
    with sessions() as s:
        job = jobs_repo.require(s, job_id)
        assert job.enqueued_at is not None
        s.execute(
            update(Job)
            .where(Job.id == job_id)
            .values(enqueued_at=job.enqueued_at - dt.timedelta(seconds=seconds))
        )
        s.commit()


def expire_lease(sessions: sessionmaker[Session], job_id: str) -> None:
    """The holder's lease ran out a second ago (its process is gone); its message had been
    sent before it took the job."""
    now = utcnow()
    with sessions() as s:
        s.execute(
            update(Job)
            .where(Job.id == job_id)
            .values(
                lease_expires_at=now - dt.timedelta(seconds=1),
                enqueued_at=now - dt.timedelta(seconds=2),
            )
        )
        s.commit()


def sweep_now(sessions: sessionmaker[Session], dispatch: messages.Dispatch) -> list[str]:
    with sessions() as s:
        return sweep.requeue_stale(s, requeue_after_s=60, dispatch=dispatch)


def ready_for_upload(
    sessions: sessionmaker[Session],
    store: LocalArtifactStore,
    dispatch: messages.Dispatch | None = None,
) -> str:
    """A job built for controller ``cell1``, its upload sent through ``dispatch``."""
    factory.add_controller(sessions, "cell1")
    job_id = factory.submit(sessions, store, controller="cell1", priority=PRIORITY)
    factory.register(sessions, store, job_id)
    factory.plan(sessions, store, job_id, dispatch=dispatch)
    return job_id


def test_a_lost_upload_message_of_a_ready_job_is_sent_again(
    sessions: sessionmaker[Session],
    store: LocalArtifactStore,
    broker: tuple[messages.Dispatch, redis.Redis],
) -> None:
    dispatch, client = broker
    job_id = ready_for_upload(sessions, store, dispatch)
    assert queued(client, messages.UPLOAD_QUEUE) == [(messages.UPLOAD_TASK, job_id)]
    client.delete(f"{messages.UPLOAD_QUEUE}:{PRIORITY}")  # the broker loses it

    assert sweep_now(sessions, dispatch) == []  # too early: the message may be on its way
    age(sessions, job_id, 120)
    assert sweep_now(sessions, dispatch) == [job_id]
    assert queued(client, messages.UPLOAD_QUEUE) == [(messages.UPLOAD_TASK, job_id)]
    assert sweep_now(sessions, dispatch) == []  # sent just now: not again at the next sweep


def test_an_upload_whose_gateway_died_is_sent_again_when_its_lease_expires(
    sessions: sessionmaker[Session],
    store: LocalArtifactStore,
    broker: tuple[messages.Dispatch, redis.Redis],
) -> None:
    dispatch, client = broker
    job_id = ready_for_upload(sessions, store)
    with sessions() as s:
        # The gateway took the job, then died with the message in hand.
        transfers.mark_upload_started(s, job_id, lease_s=0.2)
    assert sweep_now(sessions, dispatch) == []  # its lease still lives
    expire_lease(sessions, job_id)
    assert sweep_now(sessions, dispatch) == [job_id]
    assert queued(client, messages.UPLOAD_QUEUE) == [(messages.UPLOAD_TASK, job_id)]
    assert sweep_now(sessions, dispatch) == []  # once per expiry
    with sessions() as s:
        # The next gateway takes it over (the first one's lease is gone).
        again = transfers.mark_upload_started(s, job_id, lease_s=60)
        assert again.state == "uploading" and again.upload_attempts == 2


def test_a_stage_whose_worker_died_is_sent_again_at_once_on_its_queue(
    sessions: sessionmaker[Session],
    store: LocalArtifactStore,
    broker: tuple[messages.Dispatch, redis.Redis],
) -> None:
    dispatch, client = broker
    job_id = factory.submit(sessions, store, priority=PRIORITY, dispatch=dispatch)
    client.delete(f"{messages.COMPUTE_QUEUE}:{PRIORITY}")  # taken by a worker that then died
    from services.jobs import stages

    with sessions() as s:
        claim = stages.claim_stage(s, job_id, "register", lease_s=0.01, max_attempts=3)
    assert isinstance(claim, stages.Claim)
    expire_lease(sessions, job_id)
    # No wait for requeue_after_s: an expired lease says the worker is gone.
    assert sweep_now(sessions, dispatch) == [job_id]
    assert queued(client, messages.COMPUTE_QUEUE) == [(messages.REGISTER_TASK, job_id)]
    assert sweep_now(sessions, dispatch) == []


def test_a_backlog_with_nothing_running_is_what_a_stalled_worker_looks_like(
    sessions: sessionmaker[Session], store: LocalArtifactStore
) -> None:
    waiting = factory.submit(sessions, store)
    factory.register(sessions, store, factory.submit(sessions, store, order_id="ORD-2"))

    def stalled(after_s: float) -> bool:
        now = utcnow()
        with sessions() as s:
            return jobs_repo.idle_with_backlog(
                s, now=now, waiting_since=now - dt.timedelta(seconds=after_s)
            )

    assert not stalled(60)  # nobody waited that long yet
    assert stalled(0)  # a queued and an unclaimed planning job, nothing running
    factory.claim(sessions, waiting, "register")  # a worker runs one (live lease)
    assert not stalled(0)
    expire_lease(sessions, waiting)  # ... and died
    assert stalled(0)


def test_a_slow_receiver_holds_neither_the_sweep_nor_the_other_webhooks(
    sessions: sessionmaker[Session], store: LocalArtifactStore, sent: Sent
) -> None:
    """A receiver that drips its answer a byte every 0.5 s (each read well within the 5 s
    timeout) is cut at the 3 s deadline; meanwhile the sweep re-sends a lost message and
    another receiver gets its webhook."""
    settings = BaseServiceSettings(
        sweep_interval_s=0.1,
        requeue_after_s=60,
        webhook_timeout_s=5,
        webhook_deadline_s=3,
        webhook_concurrency=2,
        callback_allow="127.0.0.0/8",  # the receivers listen on loopback
    )
    slow, fast = DrippingReceiver(interval_s=0.5), Receiver()
    sweeper = sweep.Sweeper(sessions, settings, sent)
    try:
        factory.fail(sessions, factory.submit(sessions, store, callback_url=slow.url), "bad")
        sweeper.start()
        wait_for(lambda: slow.requests == 1, 10, "the slow delivery to start")
        started = time.monotonic()
        factory.fail(
            sessions,
            factory.submit(sessions, store, order_id="ORD-FAST", callback_url=fast.url),
            "bad",
        )
        lost = factory.submit(sessions, store, order_id="ORD-LOST")
        age(sessions, lost, 120)
        wait_for(lambda: fast.received, 10, "the other webhook")
        wait_for(lambda: (messages.REGISTER_TASK, lost) in [s[:2] for s in sent], 10, "requeue")
        both_done_after_s = time.monotonic() - started
        assert not slow.cut.is_set(), "the slow delivery ended before the others were done"
        assert slow.cut.wait(10), "the slow delivery was never cut"
    finally:
        sweeper.stop()
        slow.close()
        fast.close()
    assert both_done_after_s < 2.5
    assert slow.cut_after_s is not None and 2.5 < slow.cut_after_s < 4.5, slow.cut_after_s
    with sessions() as s:
        rows = {d.url: d for d in s.scalars(select(WebhookDelivery))}
    assert rows[fast.url].state == "delivered"
    cut = rows[slow.url]
    assert (cut.state, cut.attempts) == ("pending", 1)  # retried later with backoff
    assert cut.last_error is not None and "3 s deadline" in cut.last_error


def sweep_watching_workers(
    sessions: sessionmaker[Session], dispatch: messages.Dispatch
) -> list[str]:
    with sessions() as s:
        return sweep.requeue_stale(
            s,
            requeue_after_s=300,
            dispatch=dispatch,
            heartbeat_max_age_s=10,
            heartbeat_interval_s=2,
        )


def heartbeat_rows(sessions: sessionmaker[Session]) -> dict[str, int]:
    with sessions() as s:
        return {row.name: row.pid for row in s.scalars(select(WorkerHeartbeat))}


def beat(sessions: sessionmaker[Session], name: str, pid: int, first: bool = False) -> None:
    with sessions() as s:
        heartbeats.beat(s, name, [messages.COMPUTE_QUEUE], pid=pid, first=first)


def received_not_claimed(
    sessions: sessionmaker[Session],
    store: LocalArtifactStore,
    broker: tuple[messages.Dispatch, redis.Redis],
) -> str:
    """A job whose message a worker has taken from the broker and not claimed yet."""
    dispatch, client = broker
    job_id = factory.submit(sessions, store, priority=PRIORITY, dispatch=dispatch)
    client.delete(f"{messages.COMPUTE_QUEUE}:{PRIORITY}")
    return job_id


def test_what_a_killed_worker_held_unclaimed_is_sent_again_once_its_heartbeat_stops(
    sessions: sessionmaker[Session],
    store: LocalArtifactStore,
    broker: tuple[messages.Dispatch, redis.Redis],
) -> None:
    dispatch, client = broker
    beat(sessions, "compute@a", 11)
    beat(sessions, "compute@b", 12)
    held = received_not_claimed(sessions, store, broker)  # by A
    assert sweep_watching_workers(sessions, dispatch) == []  # every worker beats
    with sessions() as s:  # A was killed 11 s ago: it beat then and never again; B beats
        s.execute(
            update(WorkerHeartbeat)
            .where(WorkerHeartbeat.name == "compute@a")
            .values(seen_at=utcnow() - dt.timedelta(seconds=11))
        )
        s.commit()
    age(sessions, held, 12)  # sent before that beat
    # A job sent after A's last beat (and its interval) cannot have reached it.
    later = factory.submit(sessions, store, order_id="ORD-LATER", priority=PRIORITY)
    assert sweep_watching_workers(sessions, dispatch) == [held]  # no 300 s wait
    assert queued(client, messages.COMPUTE_QUEUE) == [(messages.REGISTER_TASK, held)]
    assert heartbeat_rows(sessions) == {"compute@b": 12}  # A is handled once
    assert sweep_watching_workers(sessions, dispatch) == []
    assert later not in sweep_now(sessions, dispatch)


def test_a_worker_restarted_after_a_kill_has_what_its_last_process_held_sent_again(
    sessions: sessionmaker[Session],
    store: LocalArtifactStore,
    broker: tuple[messages.Dispatch, redis.Redis],
) -> None:
    dispatch, client = broker
    beat(sessions, "compute@a", 11, first=True)
    held = received_not_claimed(sessions, store, broker)
    beat(sessions, "compute@a", 11)  # still process 11
    assert sweep_watching_workers(sessions, dispatch) == []
    beat(sessions, "compute@a", 21, first=True)  # restarted at once, before the row could age
    assert heartbeat_rows(sessions) == {"compute@a": 21, "compute@a#11": 11}
    assert sweep_watching_workers(sessions, dispatch) == [held]
    assert queued(client, messages.COMPUTE_QUEUE) == [(messages.REGISTER_TASK, held)]
    assert heartbeat_rows(sessions) == {"compute@a": 21}


def test_a_worker_that_stopped_cleanly_is_not_lost(
    sessions: sessionmaker[Session],
    store: LocalArtifactStore,
    broker: tuple[messages.Dispatch, redis.Redis],
) -> None:
    dispatch, _ = broker
    beat(sessions, "compute@a", 11, first=True)
    factory.submit(sessions, store, priority=PRIORITY, dispatch=dispatch)
    with sessions() as s:
        heartbeats.forget(s, "compute@a")  # it gave its unclaimed messages back
    beat(sessions, "compute@a", 21, first=True)
    assert sweep_watching_workers(sessions, dispatch) == []
    assert heartbeat_rows(sessions) == {"compute@a": 21}


def test_what_a_restarted_broker_lost_is_sent_again_at_once(
    sessions: sessionmaker[Session], store: LocalArtifactStore, tmp_path: Path
) -> None:
    server = PrivateRedis(tmp_path)
    server.start()
    settings = BaseServiceSettings(
        broker_url=server.url,
        data_dir=tmp_path,  # type: ignore[arg-type]
        requeue_after_s=300,
        sweep_interval_s=0.1,
    )
    app = create_celery(settings)
    dispatch = make_dispatch(app)
    sweeper = sweep.Sweeper(
        sessions, settings, dispatch, broker_instance=lambda: celery_app.broker_instance(app)
    )
    try:
        job_id = factory.submit(sessions, store, priority=PRIORITY, dispatch=dispatch)
        first = celery_app.broker_instance(app)
        assert first is not None
        sweeper.start()
        wait_for(lambda: sweeper._last_broker == first, 10, "the sweep's first look")
        server.stop()  # keeps nothing on disk: the message is gone
        server.start()
        client = redis.Redis.from_url(server.url)
        try:
            wait_for(
                lambda: (
                    queued(client, messages.COMPUTE_QUEUE) == [(messages.REGISTER_TASK, job_id)]
                ),
                10,
                "the job sent again (not after requeue_after_s)",
            )
        finally:
            client.close()
        assert celery_app.broker_instance(app) not in (None, first)
    finally:
        sweeper.stop()
        server.stop()


def test_the_embedded_broker_has_no_instance_to_watch(tmp_path: Path) -> None:
    app = create_celery(BaseServiceSettings(data_dir=tmp_path))  # type: ignore[arg-type]
    assert celery_app.broker_instance(app) is None
