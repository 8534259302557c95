"""The embedded broker's transport (kombu's SQLAlchemy transport on a SQLite file): while a
consumer could take a message it polls the database, then waits for its doorbell, which every
publish rings (without a doorbell it sleeps its interval); while every pool process is busy (a
full prefetch window asks nothing of the database) it waits for room, and the ack of the
finished task wakes it, so a freed process gets the next message at once."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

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


def _consumer(connection: Connection, received: list[Any], prefetch: int = 1) -> Producer:
    """A consumer of the compute queue with ``prefetch`` pool processes, and a producer."""
    channel = connection.channel()
    queue = Queue("compute", Exchange("compute"), "compute")
    queue(channel).declare()
    consumer = Consumer(
        channel, [queue], callbacks=[lambda body, message: received.append(message)]
    )
    consumer.qos(prefetch_count=prefetch)
    consumer.consume()
    return Producer(channel, exchange=queue.exchange, routing_key="compute")


def _publish_later(url: str, body: str, delay_s: float) -> threading.Thread:
    """``body`` published after ``delay_s`` over a connection of its own (another API or
    worker process's, as far as the broker file knows)."""

    def publish() -> None:
        time.sleep(delay_s)
        transport = celery_app._embedded_transport(INTERVAL_S)
        with Connection(url, transport=transport) as other:
            queue = Queue("compute", Exchange("compute"), "compute")
            producer = Producer(other.channel(), exchange=queue.exchange, routing_key="compute")
            producer.publish(body, declare=[queue])

    thread = threading.Thread(target=publish)
    thread.start()
    return thread


def test_a_full_prefetch_window_waits_for_the_ack(
    connection: Connection, monkeypatch: pytest.MonkeyPatch
) -> None:
    received: list[Any] = []
    producer = _consumer(connection, received)
    for body in ("first", "second"):
        producer.publish(body)
    slept: list[float] = []
    real_sleep = celery_app.time.sleep

    def sleep(seconds: float) -> None:
        slept.append(seconds)
        real_sleep(min(seconds, 0.001))

    monkeypatch.setattr(celery_app.time, "sleep", sleep)

    connection.drain_events(timeout=1)
    assert [m.payload for m in received] == ["first"]
    # Its process is busy with the first: the second waits, and the first's ack (from another
    # thread, as the pool's result thread sends it) hands it over at once, not an interval on.
    acker = threading.Timer(0.2, received[0].ack)
    started = time.monotonic()
    acker.start()
    connection.drain_events(timeout=5)
    waited = time.monotonic() - started
    acker.join()
    assert [m.payload for m in received] == ["first", "second"]
    assert 0.2 <= waited < INTERVAL_S / 2
    assert slept == []  # waited for room, never slept


def test_an_idle_consumer_is_rung_by_a_publish_and_polls_seldom(
    connection: Connection, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(celery_app, "DOORBELL_POLL_S", INTERVAL_S)
    polls = 0
    real_get = celery_app._EmbeddedBrokerChannel._get

    def counted_get(self: Any, queue: str) -> Any:
        nonlocal polls
        polls += 1
        return real_get(self, queue)

    monkeypatch.setattr(celery_app._EmbeddedBrokerChannel, "_get", counted_get)
    received: list[Any] = []
    _consumer(connection, received, prefetch=2)
    publisher = _publish_later(connection.as_uri(), "rung", 0.3)
    started = time.monotonic()
    connection.drain_events(timeout=5)
    waited = time.monotonic() - started
    publisher.join()
    assert [m.payload for m in received] == ["rung"]
    # Woken by the ring, an interval before its next poll; polled twice: before and after.
    assert 0.3 <= waited < INTERVAL_S / 2
    assert polls == 2
    assert [p.name for p in (tmp_path / "broker.db.doorbell").iterdir()] == [
        connection.transport._doorbell.path.name
    ]
    connection.close()  # the consumer's doorbell goes with its connection
    assert list((tmp_path / "broker.db.doorbell").iterdir()) == []


def test_without_a_doorbell_an_idle_consumer_polls_at_the_interval(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # A Unix socket's path holds about 107 bytes: deeper than that, no doorbell can be made.
    deep = tmp_path / ("d" * 60) / ("e" * 60)
    deep.mkdir(parents=True)
    slept: list[float] = []
    monkeypatch.setattr(celery_app.time, "sleep", slept.append)
    transport = celery_app._embedded_transport(0.25)
    with Connection(f"sqlite:///{deep / 'broker.db'}", transport=transport) as conn:
        received: list[Any] = []
        _consumer(conn, received)
        with pytest.raises(TimeoutError):
            conn.drain_events(timeout=0.5)
        assert conn.transport._doorbell is None
    assert slept and set(slept) == {0.25}
