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
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import httpx

from tests.support.processes import REPO_ROOT, free_port, service_env, wait_for

ALIGNER = [sys.executable, "-m", "aligner_cli"]
END_STATES = {"done", "failed", "needs_review", "cancelled"}
WORKER_MARK = b"services.worker.main"


def _children(pid: int) -> list[int]:
    """Child processes of ``pid``, whichever of its threads forked them (billiard forks pool
    processes from a thread of its own)."""
    found = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            found += [int(p) for p in (task / "children").read_text().split()]
        except OSError:
            continue
    return found


def _cmdline(pid: int) -> bytes:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return b""


@dataclass
class Service:
    """``aligner serve`` with its own data dir (embedded), or on PostgreSQL + Redis. ``argv``
    runs the command (default: this interpreter on the source tree), from ``cwd``."""

    data_dir: Path
    log_path: Path
    env: dict[str, str]
    argv: list[str] = field(default_factory=lambda: list(ALIGNER))
    cwd: Path = REPO_ROOT
    proc: subprocess.Popen[bytes] | None = None
    key: str = ""
    base_url: str = ""
    leftovers: list[int] = field(default_factory=list)  # what stop() had to kill

    def aligner(self, *args: str) -> subprocess.CompletedProcess[str]:
        """``aligner ARGS --data-dir`` on the service's data dir, checked."""
        done = subprocess.run(
            [*self.argv, *args, "--data-dir", str(self.data_dir)],
            cwd=self.cwd, env=self.env, capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        assert done.returncode == 0, done.stdout + done.stderr
        return done

    def create_key(self, role: str, name: str) -> str:
        return self.aligner("keys", "create", "--role", role, "--name", name).stdout.strip()

    def start(self) -> None:
        self.key = self.create_key("operator", "chaos")
        port = free_port()
        self.base_url = f"http://127.0.0.1:{port}"
        with self.log_path.open("ab") as log:
            self.proc = subprocess.Popen(
                [*self.argv, "serve", "--port", str(port), "--data-dir", str(self.data_dir)],
                cwd=self.cwd, env=self.env, stdout=log, stderr=subprocess.STDOUT,
                start_new_session=True,
            )  # fmt: skip
        wait_for(lambda: self.ready() == 200, 120, "aligner serve ready", step=0.5)

    def client(self) -> httpx.Client:
        return httpx.Client(base_url=self.base_url, headers={"X-API-Key": self.key}, timeout=30)

    def ready(self) -> int:
        try:
            return httpx.get(self.base_url + "/readyz", timeout=5).status_code
        except httpx.HTTPError:
            return 0

    def compute_worker(self) -> int | None:
        """The compute worker's main process (a child of serve)."""
        assert self.proc is not None
        for pid in _children(self.proc.pid):
            line = _cmdline(pid)
            if WORKER_MARK in line and b"compute" in line:
                return pid
        return None

    def pool(self) -> list[int]:
        main = self.compute_worker()
        return _children(main) if main else []

    def stop(self) -> None:
        if self.proc is None:
            return
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()
        self.leftovers = processes_using(self.data_dir)
        for pid in self.leftovers:  # never leave a worker behind
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        self.proc = None

    def log(self, tail: int = 6000) -> str:
        return self.log_path.read_text(errors="replace")[-tail:]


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


def processes_using(data_dir: Path) -> list[int]:
    """Live processes whose environment names this data dir (the workers serve started)."""
    marker = f"ALIGNER_DATA_DIR={data_dir.resolve()}".encode()
    found = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            mine = marker in (proc / "environ").read_bytes().split(b"\0")
            if mine and "State:\tZ" not in (proc / "status").read_text():
                found.append(int(proc.name))
        except OSError:
            continue
    return found


@dataclass
class ChaosReport:
    submitted: list[str]
    kills: list[tuple[float, str, int]] = field(default_factory=list)  # (t, pool|main, pid)
    states: dict[str, str] = field(default_factory=dict)
    errors: dict[str, str | None] = field(default_factory=dict)
    end_events: dict[str, int] = field(default_factory=dict)
    elapsed_s: float = 0.0

    def counts(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for state in self.states.values():
            out[state] = out.get(state, 0) + 1
        return out


def submit_jobs(client: httpx.Client, model: Path, curve: Path, n: int, prefix: str) -> list[str]:
    ids = []
    model_bytes, curve_bytes = model.read_bytes(), curve.read_bytes()
    for i in range(n):
        response = client.post(
            "/api/v1/jobs",
            data={"order_id": f"{prefix}-{i}", "case_id": "chaos", "arch": "upper",
                  "stage": "1"},
            files={"model": ("model.ply", model_bytes), "curve": ("curve.csv", curve_bytes)},
        )  # fmt: skip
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
