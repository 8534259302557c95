"""Backoff numbers and the checks done before anything is sent."""

from __future__ import annotations

import random

import pytest

from services.common.paths import UnsafePathError
from services.robot_gateway.uploader import RetryPolicy, UploadTarget, prepare


def test_backoff_doubles_is_capped_and_jittered() -> None:
    policy = RetryPolicy(base_delay_s=1.0, max_delay_s=8.0, jitter=0.5)
    rng = random.Random(7)
    for attempt, capped in [(1, 1.0), (2, 2.0), (3, 4.0), (4, 8.0), (5, 8.0), (9, 8.0)]:
        delays = [policy.delay(attempt, rng) for _ in range(200)]
        assert min(delays) >= capped * 0.5 and max(delays) <= capped
        assert max(delays) - min(delays) > capped * 0.3  # really spread, not lockstep
    assert RetryPolicy(jitter=0.0).delay(3, rng) == 4.0


def test_prepare_checks_every_module_and_the_task() -> None:
    target = UploadTarget("c", "rws1", "$home/trim")
    good = "MODULE M1\nENDMODULE\n"
    [file] = prepare([("M1", good)], target)
    assert (file.final_path, file.temp_path, file.data) == (
        "$home/trim/M1.mod", "$home/trim/M1.tmp", good.encode(),
    )  # fmt: skip
    with pytest.raises(UnsafePathError, match="no module"):
        prepare([], target)
    with pytest.raises(UnsafePathError, match="RAPID task"):
        prepare([("M1", good)], UploadTarget("c", "rws1", "$home/trim", rapid_task="T/ROB1"))
    with pytest.raises(UnsafePathError, match="bad segment"):
        prepare([("M1", good)], UploadTarget("c", "rws1", "$home/../trim"))
    with pytest.raises(UnsafePathError, match="declares MODULE 'M1', not 'M2'"):
        prepare([("M1", good), ("M2", good)], target)
