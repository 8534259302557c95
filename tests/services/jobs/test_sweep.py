"""The sweep re-sends what the broker lost, for every step a job waits on: a message is
dropped from a real Redis broker and must come back, on its queue, with the job's priority."""

from __future__ import annotations

import base64
import datetime as dt
import json
from collections.abc import Iterator

import pytest
import redis
from sqlalchemy import update
from sqlalchemy.orm import Session, sessionmaker

from services.common.celery_app import create_celery, make_dispatch
from services.common.models import Job, utcnow
from services.common.settings import BaseServiceSettings
from services.common.storage import LocalArtifactStore
from services.jobs import messages, sweep, transfers
from services.jobs import repository as jobs_repo
from tests.support import jobs as factory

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
