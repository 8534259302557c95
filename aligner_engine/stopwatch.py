"""Seconds per named step of a piece of work, as the engine, the CLI and the worker report them."""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass, field


@dataclass
class Stopwatch:
    """``lap(step)`` adds the time since the previous lap (or the start) to ``timings[step]``."""

    timings: dict[str, float] = field(default_factory=dict)
    _last: float = field(default_factory=time.perf_counter)

    def lap(self, step: str) -> None:
        now = time.perf_counter()
        self.timings[step] = self.timings.get(step, 0.0) + now - self._last
        self._last = now

    def add(self, steps: Mapping[str, float]) -> None:
        """Steps timed elsewhere (e.g. the engine's own), covering the time up to now."""
        self.timings.update({k: float(v) for k, v in steps.items()})
        self._last = time.perf_counter()
