"""One upload at a time per controller (Redis lock, file lock), many controllers in parallel."""

from __future__ import annotations

import itertools
import threading
import time
from collections.abc import Callable
from contextlib import AbstractContextManager
from pathlib import Path

import pytest
import redis

from services.robot_gateway.locks import file_controller_lock, redis_controller_lock
from services.robot_gateway.transport import Busy
from services.robot_gateway.uploader import upload_module
from tests.services.robot_gateway.conftest import FAST_RETRY, Rig, start_rig


@pytest.fixture
def lock_url(redis_db: str) -> str:
    return redis_db


def module(name: str) -> str:
    # Its own routine name: three modules with a global PROC main could not share the task
    # (the gateway's unloading of earlier jobs is tested in test_contract.py).
    return f'MODULE {name}\n  PROC {name}_main()\n    TPWrite "{name}";\n  ENDPROC\nENDMODULE\n'


def intervals_on(rig: Rig, names: list[str], lock: Callable[[], AbstractContextManager[object]]):  # type: ignore[no-untyped-def]
    """Upload ``names`` to one controller from parallel threads; (start, end) of each."""
    spans: dict[str, tuple[float, float]] = {}

    def one(name: str) -> None:
        def timed_lock() -> AbstractContextManager[object]:
            inner = lock()

            class Timed:
                def __enter__(self) -> None:
                    inner.__enter__()
                    self.start = time.monotonic()

                def __exit__(self, *exc: object) -> None:
                    spans[name] = (self.start, time.monotonic())
                    inner.__exit__(*exc)  # type: ignore[arg-type]

            return Timed()

        outcome = upload_module(rig.connect, rig.target(), name, module(name),
                                policy=FAST_RETRY, lock=timed_lock)  # fmt: skip
        assert outcome.ok, outcome.error

    threads = [threading.Thread(target=one, args=(n,)) for n in names]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    return spans


def assert_disjoint(spans: dict[str, tuple[float, float]]) -> None:
    ordered = sorted(spans.values())
    for (_, end), (start, _) in itertools.pairwise(ordered):
        assert start >= end, ordered


@pytest.mark.parametrize("kind", ["redis", "file"])
def test_uploads_to_one_controller_never_overlap(
    kind: str, tmp_path: Path, request: pytest.FixtureRequest
) -> None:
    rig = start_rig("rws1", tmp_path / "c")
    rig.controller.faults.slow_response_s = 0.02  # long enough for the threads to collide
    if kind == "redis":
        url = request.getfixturevalue("lock_url")
        lock = lambda: redis_controller_lock(url, "cell-a", ttl_s=30, wait_s=30)  # noqa: E731
    else:
        lock = lambda: file_controller_lock(tmp_path / "locks", "cell-a", wait_s=30)  # noqa: E731
    try:
        spans = intervals_on(rig, ["M1", "M2", "M3"], lock)
    finally:
        rig.server.stop()  # type: ignore[attr-defined]
    assert set(spans) == {"M1", "M2", "M3"}
    assert_disjoint(spans)
    assert set(rig.controller.modules["T_ROB1"]) == {"M1", "M2", "M3"}


def test_different_controllers_upload_in_parallel(tmp_path: Path, lock_url: str) -> None:
    rigs = [start_rig("rws1", tmp_path / f"c{k}") for k in range(2)]
    for rig in rigs:
        rig.controller.faults.slow_response_s = 0.05
    spans: dict[int, tuple[float, float]] = {}

    def one(k: int) -> None:
        start = time.monotonic()
        outcome = upload_module(
            rigs[k].connect, rigs[k].target(), "M1", module("M1"), policy=FAST_RETRY,
            lock=lambda: redis_controller_lock(lock_url, f"cell-{k}", ttl_s=30, wait_s=30),
        )  # fmt: skip
        spans[k] = (start, time.monotonic())
        assert outcome.ok

    threads = [threading.Thread(target=one, args=(k,)) for k in range(2)]
    try:
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
    finally:
        for rig in rigs:
            rig.server.stop()  # type: ignore[attr-defined]
    (s0, e0), (s1, e1) = spans[0], spans[1]
    assert s1 < e0 and s0 < e1  # overlapping: the locks are per controller


def test_a_held_lock_is_busy_after_the_wait(tmp_path: Path, lock_url: str) -> None:
    with (
        redis_controller_lock(lock_url, "cell-a", ttl_s=30, wait_s=0.1),
        pytest.raises(Busy),
        redis_controller_lock(lock_url, "cell-a", ttl_s=30, wait_s=0.2),
    ):
        pass
    with (
        file_controller_lock(tmp_path, "cell-a", wait_s=0.1),
        pytest.raises(Busy),
        file_controller_lock(tmp_path, "cell-a", wait_s=0.2),
    ):
        pass
    # released: free again
    with redis_controller_lock(lock_url, "cell-a", ttl_s=30, wait_s=0.1):
        pass


def test_a_crashed_holder_frees_the_redis_lock_after_its_ttl(lock_url: str) -> None:
    client = redis.Redis.from_url(lock_url)
    client.set("aligner:controller-lock:cell-z", "dead-holder", px=300)  # like a crashed worker
    client.close()
    with pytest.raises(Busy), redis_controller_lock(lock_url, "cell-z", ttl_s=30, wait_s=0.05):
        pass
    with redis_controller_lock(lock_url, "cell-z", ttl_s=30, wait_s=2.0):
        pass
