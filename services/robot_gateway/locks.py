"""One upload at a time per controller: a Redis lock, or a file lock on one machine."""

from __future__ import annotations

import contextlib
import fcntl
import re
import time
from collections.abc import Iterator
from pathlib import Path

from services.robot_gateway.transport import Busy

_SAFE = re.compile(r"[^A-Za-z0-9_.-]")


@contextlib.contextmanager
def redis_controller_lock(url: str, controller: str, ttl_s: float, wait_s: float) -> Iterator[None]:
    """Redis ``SET NX PX`` lock (redis-py ``Lock``); expires after ``ttl_s`` if the holder
    dies. Raises Busy when it is not free within ``wait_s``."""
    import redis

    client = redis.Redis.from_url(url, socket_timeout=5)
    lock = client.lock(f"aligner:controller-lock:{controller}", timeout=ttl_s)
    try:
        acquired = lock.acquire(blocking=wait_s > 0, blocking_timeout=wait_s or None)
    except redis.RedisError as exc:
        client.close()
        raise Busy(f"controller lock unavailable (Redis): {exc}") from exc
    if not acquired:
        client.close()
        raise Busy(f"controller {controller} is busy with another upload")
    try:
        yield
    finally:
        with contextlib.suppress(redis.RedisError):
            lock.release()
        client.close()


@contextlib.contextmanager
def file_controller_lock(directory: Path, controller: str, wait_s: float) -> Iterator[None]:
    """``flock`` on ``directory/<controller>.lock``: the embedded default, one machine."""
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"{_SAFE.sub('_', controller)}.lock"
    with path.open("a") as handle:
        deadline = time.monotonic() + wait_s
        while True:
            try:
                fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() >= deadline:
                    raise Busy(f"controller {controller} is busy with another upload") from None
                time.sleep(0.05)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)
