"""The embedded broker's doorbell: a ring wakes every waiting consumer, a doorbell left by a
dead process is removed by the next ring, and where none can be made the caller is told."""

from __future__ import annotations

import os
import socket
import threading
import time
from pathlib import Path

from services.common.doorbell import Doorbell, directory_of, ring


def test_a_ring_wakes_every_doorbell_and_is_taken_once(tmp_path: Path) -> None:
    directory = directory_of(tmp_path / "broker.db")
    assert directory == tmp_path / "broker.db.doorbell"
    bells = [Doorbell.open(directory) for _ in range(2)]
    assert all(bell is not None for bell in bells)
    assert oct(directory.stat().st_mode & 0o777) == "0o700"
    for _ in range(3):  # rung three times before anyone waits: one wake-up each
        ring(directory)
    for bell in bells:
        assert bell is not None
        assert bell.wait(5.0) is True
        started = time.monotonic()
        assert bell.wait(0.05) is False  # nothing rang since
        assert time.monotonic() - started >= 0.05
        bell.close()
    assert list(directory.iterdir()) == []


def test_a_waiting_doorbell_wakes_when_another_thread_rings(tmp_path: Path) -> None:
    bell = Doorbell.open(tmp_path / "d")
    assert bell is not None
    ringer = threading.Timer(0.2, ring, args=(tmp_path / "d",))
    started = time.monotonic()
    ringer.start()
    assert bell.wait(10.0) is True
    assert 0.15 <= time.monotonic() - started < 5.0
    ringer.join()
    bell.close()


def test_a_ring_removes_the_doorbell_of_a_process_that_died(tmp_path: Path) -> None:
    directory = tmp_path / "d"
    live = Doorbell.open(directory)
    assert live is not None
    # What a killed consumer leaves: a socket file that nobody has open any more.
    dead = directory / f"{os.getpid() + 1}-deadbeef0000.sock"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
        sock.bind(str(dead))
    (directory / "notes.txt").write_text("not a doorbell")
    ring(directory)
    assert sorted(p.name for p in directory.iterdir()) == sorted([live.path.name, "notes.txt"])
    assert live.wait(1.0) is True
    live.close()


def test_no_doorbell_where_a_unix_socket_cannot_be_made_and_ringing_nothing_is_fine(
    tmp_path: Path,
) -> None:
    deep = tmp_path / ("d" * 60) / ("e" * 60)  # longer than a Unix socket's path may be
    deep.mkdir(parents=True)
    assert Doorbell.open(deep) is None
    assert list(deep.iterdir()) == []
    ring(tmp_path / "missing")  # no consumer has made the directory yet
    ring(deep)


def test_a_forked_child_closing_its_copy_leaves_the_parents_doorbell(tmp_path: Path) -> None:
    bell = Doorbell.open(tmp_path / "d")
    assert bell is not None
    pid = os.fork()
    if pid == 0:  # the child: close the inherited copy, as a pool process may
        bell.close()
        os._exit(0)
    os.waitpid(pid, 0)
    assert bell.path.exists()
    ring(tmp_path / "d")
    assert bell.wait(1.0) is True
    bell.close()
    assert not bell.path.exists()
