"""`aligner serve`'s supervisor with real child processes: a worker that dies is started again
after a backoff that doubles while it keeps dying young, every exit logged; a worker that
stalls while jobs wait is stopped and replaced; stopping stops every child."""

from __future__ import annotations

import logging
import sys
import time

import pytest

from aligner_cli.supervisor import Child, Supervisor
from tests.support.processes import wait_for

DIES = [sys.executable, "-c", "import sys, time; time.sleep(0.2); sys.exit(3)"]
LIVES = [sys.executable, "-c", "import time; time.sleep(600)"]


def test_a_dying_worker_is_restarted_with_a_doubling_backoff_and_logged(
    caplog: pytest.LogCaptureFixture,
) -> None:
    caplog.set_level(logging.WARNING, logger="aligner.supervisor")
    child = Child("compute worker", DIES, {}, ("compute",))
    supervisor = Supervisor([child], backoff_s=0.2, backoff_max_s=0.8, stable_s=60, poll_s=0.05)
    supervisor.start()
    try:
        wait_for(lambda: child.restarts >= 4, 20, "four restarts")
    finally:
        supervisor.stop()
    delays = [
        float(r.getMessage().rsplit("again in ", 1)[1].split(" s")[0])
        for r in caplog.records
        if "exited with code 3" in r.getMessage()
    ]
    assert delays[:4] == [0.2, 0.4, 0.8, 0.8]  # doubling, capped
    assert not child.alive


def test_a_stalled_worker_is_stopped_and_replaced() -> None:
    child = Child("compute worker", LIVES, {}, ("compute",), watch_progress=True)
    stalled = {"now": False}
    exits: list[str] = []
    supervisor = Supervisor(
        [child], backoff_s=0.1, stall_after_s=0.4, stall_grace_s=1.0, poll_s=0.05,
        stalled=lambda: stalled["now"], on_exit=lambda c: exits.append(c.name),
    )  # fmt: skip
    supervisor.start()
    try:
        first = child.proc.pid if child.proc else None
        time.sleep(0.6)
        assert child.proc is not None and child.proc.pid == first  # busy or idle: left alone
        stalled["now"] = True
        wait_for(lambda: child.proc is not None and child.proc.pid != first, 10, "a new worker")
        assert exits == ["compute worker"]
    finally:
        supervisor.stop()
    assert not child.alive
