"""`aligner serve` supervises the worker processes it starts.

- A worker that exits (killed, crashed) is started again after a backoff that doubles while
  it keeps dying young (``backoff_s`` .. ``backoff_max_s``; back to ``backoff_s`` once it
  stayed up ``stable_s``); every exit and start is logged.
- A compute worker that is up but runs nothing while jobs wait (``stalled``: jobs waited
  ``stall_after_s`` and none ran, on every check for half that long; a pool process killed
  at the wrong moment can leave Celery's consumer holding its one prefetched message for
  ever) is restarted: SIGTERM to its process group, SIGKILL after ``stall_grace_s`` (a broken
  pool may never finish a warm shutdown).
- Before a dead worker is replaced, ``on_exit`` runs (the embedded broker hands the dead
  worker's unacknowledged messages out again, as Redis does after its visibility timeout).

Each worker runs in a session of its own, so signalling its group reaches its pool too.
Only the standard library here; the callbacks bring the service code.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import subprocess
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

log = logging.getLogger("aligner.supervisor")


@dataclass
class Child:
    name: str
    argv: list[str]
    env: dict[str, str]
    queues: tuple[str, ...]
    watch_progress: bool = False  # the compute worker: restart it when it stalls
    proc: subprocess.Popen[bytes] | None = None
    started_at: float = 0.0
    next_start: float = 0.0
    dying_young: int = 0  # exits in a row, each before stable_s
    stopping_since: float | None = None
    restarts: int = 0

    @property
    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None


@dataclass
class Supervisor:
    children: Sequence[Child]
    backoff_s: float = 1.0
    backoff_max_s: float = 30.0
    stable_s: float = 60.0
    stall_after_s: float = 30.0
    grace_s: float = 20.0
    stall_grace_s: float = 5.0
    poll_s: float = 0.5
    stalled: Callable[[], bool] | None = None
    on_exit: Callable[[Child], None] | None = None
    _stop: threading.Event = field(default_factory=threading.Event)
    _thread: threading.Thread | None = None
    _stalled_since: float | None = None

    def start(self) -> None:
        for child in self.children:
            self._spawn(child)
        self._thread = threading.Thread(target=self._run, name="supervisor", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop supervising, then stop every worker (warm shutdown, SIGKILL after grace)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10)
        for child in self.children:
            if child.alive:
                _signal_group(child, signal.SIGTERM)
        for child in self.children:
            if child.proc is None:
                continue
            with contextlib.suppress(subprocess.TimeoutExpired):
                child.proc.wait(timeout=self.grace_s)
            _signal_group(child, signal.SIGKILL)  # the pool processes too
            child.proc.wait()

    def _spawn(self, child: Child) -> None:
        child.proc = subprocess.Popen(child.argv, env=child.env, start_new_session=True)
        child.started_at = time.monotonic()
        child.stopping_since = None
        log.warning("started %s (pid %d)", child.name, child.proc.pid)

    def _run(self) -> None:
        while not self._stop.wait(self.poll_s):
            try:
                self.check()
            except Exception:
                log.exception("supervisor check failed")

    def check(self) -> None:
        now = time.monotonic()
        for child in self.children:
            if child.proc is None:
                if now >= child.next_start:
                    child.restarts += 1
                    self._spawn(child)
                continue
            code = child.proc.poll()
            if code is not None:
                self._exited(child, code, now)
            elif child.stopping_since is not None:
                if now - child.stopping_since > self.stall_grace_s:
                    log.warning(
                        "%s did not stop in %.0f s: SIGKILL", child.name, self.stall_grace_s
                    )
                    _signal_group(child, signal.SIGKILL)
            elif child.watch_progress and self._stalls(child, now):
                log.warning(
                    "%s (pid %d) runs nothing while jobs have waited %.0f s: restarting it",
                    child.name, child.proc.pid, self.stall_after_s,
                )  # fmt: skip
                child.stopping_since = now
                self._stalled_since = None
                _signal_group(child, signal.SIGTERM)

    def _stalls(self, child: Child, now: float) -> bool:
        if self.stalled is None or now - child.started_at < self.stall_after_s:
            self._stalled_since = None
            return False
        if not self.stalled():
            self._stalled_since = None
            return False
        if self._stalled_since is None:
            self._stalled_since = now
        return now - self._stalled_since >= self.stall_after_s / 2

    def _exited(self, child: Child, code: int, now: float) -> None:
        assert child.proc is not None
        _signal_group(child, signal.SIGKILL)  # pool processes the dead one left behind
        child.proc.wait()
        lived = now - child.started_at
        child.dying_young = child.dying_young + 1 if lived < self.stable_s else 0
        delay = min(self.backoff_s * 2 ** max(child.dying_young - 1, 0), self.backoff_max_s)
        how = f"signal {-code}" if code < 0 else f"code {code}"
        log.warning(
            "%s (pid %d) exited with %s after %.0f s; starting it again in %.1f s",
            child.name, child.proc.pid, how, lived, delay,
        )  # fmt: skip
        child.proc = None
        child.next_start = now + delay
        if self.on_exit is not None:
            try:
                self.on_exit(child)
            except Exception:
                log.exception("clean-up after %s failed", child.name)


def _signal_group(child: Child, signum: int) -> None:
    if child.proc is not None:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(child.proc.pid, signum)
