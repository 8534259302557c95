"""Chaos against a running ``aligner serve``: jobs submitted over HTTP while the compute
worker's pool and main processes are killed with SIGKILL, again and again. Used by the suite
(short) and by ``bench/chaos.py`` (long).

What must hold afterwards: every job ended, once (one end-state event), either ``done`` or
``failed`` at the attempt cap with that reason; none left queued or running.
"""

from __future__ import annotations

import contextlib
import os
import random
import signal
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import httpx

from tests.support.processes import Service, post_job, service_env, wait_for

END_STATES = {"done", "failed", "needs_review", "cancelled"}


@contextlib.contextmanager
def running_service(
    tmp_path: Path, *, lease_s: float = 6.0, max_attempts: int = 3, **env: str
) -> Iterator[Service]:
    service = Service(
        data_dir=tmp_path / "data",
        log_path=tmp_path / "serve.log",
        env=service_env(
            ALIGNER_JOB_LEASE_S=str(lease_s),
            ALIGNER_JOB_MAX_ATTEMPTS=str(max_attempts),
            ALIGNER_SWEEP_INTERVAL_S="0.5",
            ALIGNER_SUPERVISOR_BACKOFF_S="0.5",
            ALIGNER_STALL_AFTER_S=str(2 * lease_s),
            **env,
        ),
    )
    service.start()
    try:
        yield service
    finally:
        service.stop()


@dataclass
class ChaosReport:
    submitted: list[str]
    kills: list[tuple[float, str, int]] = field(default_factory=list)  # (t, pool|main, pid)
    states: dict[str, str] = field(default_factory=dict)
    errors: dict[str, str | None] = field(default_factory=dict)
    end_events: dict[str, int] = field(default_factory=dict)
    redelivered: dict[str, int] = field(default_factory=dict)  # stages taken over after a kill
    elapsed_s: float = 0.0

    def hit(self) -> list[str]:
        """The jobs a kill landed on: a stage of theirs was taken over, or they failed at the
        attempt cap (which ``check_report`` holds to that reason)."""
        return [
            job_id
            for job_id in self.submitted
            if self.redelivered.get(job_id) or self.states.get(job_id) == "failed"
        ]

    def counts(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for state in self.states.values():
            out[state] = out.get(state, 0) + 1
        return out


def submit_jobs(client: httpx.Client, model: Path, curve: Path, n: int, prefix: str) -> list[str]:
    ids = []
    model_bytes, curve_bytes = model.read_bytes(), curve.read_bytes()
    for i in range(n):
        response = post_job(client, f"{prefix}-{i}", model_bytes, curve_bytes)
        assert response.status_code == 202, response.text
        ids.append(response.json()["id"])
    return ids


def run_chaos(
    service: Service,
    model: Path,
    curve: Path,
    *,
    jobs: int,
    kills: int,
    every_s: float,
    main_every: int,
    settle_s: float,
    seed: int = 1,
) -> ChaosReport:
    """Submit ``jobs``, then SIGKILL a pool process every ``every_s`` (every ``main_every``-th
    kill the worker's main process instead), ``kills`` times; then wait up to ``settle_s`` for
    every job to end."""
    rng = random.Random(seed)
    started = time.monotonic()
    with service.client() as client:
        report = ChaosReport(submit_jobs(client, model, curve, jobs, f"CHAOS{seed}"))
        for n in range(1, kills + 1):
            time.sleep(every_s * (0.5 + rng.random()))
            target = "main" if main_every and n % main_every == 0 else "pool"
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline:  # a process just killed is being replaced
                pids = [service.compute_worker()] if target == "main" else service.pool()
                pids = [p for p in pids if p]
                if pids:
                    pid = rng.choice(pids)
                    with contextlib.suppress(ProcessLookupError):
                        os.kill(pid, signal.SIGKILL)
                        report.kills.append((time.monotonic() - started, target, pid))
                    break
                time.sleep(0.05)

        def all_ended() -> bool:
            for job_id in report.submitted:
                if report.states.get(job_id) in END_STATES:
                    continue
                body = client.get(f"/api/v1/jobs/{job_id}").json()
                report.states[job_id] = body["state"]
                report.errors[job_id] = body.get("error")
                if body["state"] not in END_STATES:
                    return False
            return True

        with contextlib.suppress(AssertionError):
            wait_for(all_ended, settle_s, "every job to end", step=1.0)
        for job_id in report.submitted:
            body = client.get(f"/api/v1/jobs/{job_id}").json()
            report.states[job_id] = body["state"]
            report.errors[job_id] = body.get("error")
            events = client.get(f"/api/v1/jobs/{job_id}/events").json()
            report.end_events[job_id] = sum(
                1
                for e in events
                if e["to_state"] in END_STATES and e["from_state"] != e["to_state"]
            )
            report.redelivered[job_id] = sum(
                1 for e in events if (e["reason"] or "").startswith("redelivered")
            )
    report.elapsed_s = time.monotonic() - started
    return report


def check_report(report: ChaosReport, *, max_attempts: int) -> list[str]:
    """The problems found (none: every job ended once, done or failed at the cap)."""
    problems = []
    for job_id in report.submitted:
        state, error = report.states.get(job_id), report.errors.get(job_id) or ""
        if state not in ("done", "failed"):
            problems.append(f"{job_id} is {state}")
        elif state == "failed" and f"started {max_attempts} times without finishing" not in error:
            problems.append(f"{job_id} failed for another reason: {error}")
        if report.end_events.get(job_id) != 1:
            problems.append(f"{job_id} ended {report.end_events.get(job_id)} times")
    return problems
