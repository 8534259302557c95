"""The embedded broker's transport (kombu's SQLAlchemy transport on a SQLite file): it polls
the database at its interval while a consumer could take a message; while every pool process
is busy (a full prefetch window asks nothing of the database) it waits for room, and the ack
of the finished task wakes it, so a freed process gets the next message at once."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from kombu import Connection, Consumer, Exchange, Producer, Queue

from services.common import celery_app

# Long enough that a delivery within it can only come from the ack waking the transport.
INTERVAL_S = 2.0


@pytest.fixture
def connection(tmp_path: Path) -> Iterator[Connection]:
    transport = celery_app._embedded_transport(INTERVAL_S)
    with Connection(f"sqlite:///{tmp_path / 'broker.db'}", transport=transport) as conn:
        yield conn


def test_a_full_prefetch_window_waits_for_the_ack_and_a_free_one_polls_at_the_interval(
    connection: Connection, monkeypatch: pytest.MonkeyPatch
) -> None:
    queue = Queue("compute", Exchange("compute"), "compute")
    channel = connection.channel()
    producer = Producer(channel, exchange=queue.exchange, routing_key="compute")
    queue(channel).declare()
    for body in ("first", "second"):
        producer.publish(body, declare=[queue])
    received: list[object] = []
    consumer = Consumer(
        channel, [queue], callbacks=[lambda body, message: received.append(message)]
    )
    consumer.qos(prefetch_count=1)  # one pool process
    consumer.consume()

    slept: list[float] = []
    real_sleep = celery_app.time.sleep

    def sleep(seconds: float) -> None:
        slept.append(seconds)
        real_sleep(min(seconds, 0.001))

    monkeypatch.setattr(celery_app.time, "sleep", sleep)

    connection.drain_events(timeout=1)
    assert [m.payload for m in received] == ["first"]  # type: ignore[attr-defined]
    # Its process is busy with the first: the second waits, and the first's ack (from another
    # thread, as the pool's result thread sends it) hands it over at once, not an interval on.
    acker = threading.Timer(0.2, received[0].ack)  # type: ignore[attr-defined]
    started = time.monotonic()
    acker.start()
    connection.drain_events(timeout=5)
    waited = time.monotonic() - started
    acker.join()
    assert [m.payload for m in received] == ["first", "second"]  # type: ignore[attr-defined]
    assert 0.2 <= waited < INTERVAL_S / 2
    assert slept == []  # waited for room, never slept
    received[1].ack()  # type: ignore[attr-defined]
    # Room and nothing queued: each poll queries the database, so at the interval.
    with pytest.raises(TimeoutError):
        connection.drain_events(timeout=0.5)
    assert slept and min(slept) == pytest.approx(0.5)
