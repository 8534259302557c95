"""Dashboard page times with 10,000 jobs in the database (target: the list < 200 ms server-side).

Seeds a fresh PostgreSQL database (and, with --sqlite, an embedded SQLite one) migrated to head
with N jobs spread over 30 days in every state (registration and tool-path rows for those past
registration, upload records for those that reached a controller), then times each dashboard
view through the ASGI app in-process (no network, no browser: the server's own time), against
a baseline measured in the same run: the REST API's list of the same page size (JSON).

    .venv/bin/python bench/dashboard.py [--jobs 10000] [--repeat 30] [--sqlite]
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import random
import secrets
import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))

from fastapi.testclient import TestClient  # noqa: E402
from sqlalchemy import insert  # noqa: E402

from services.api.app import create_app  # noqa: E402
from services.api.dashboard.routes import DashboardConfig  # noqa: E402
from services.api.settings import ApiSettings  # noqa: E402
from services.common import keys as keys_service  # noqa: E402
from services.common.db import make_engine, make_session_factory, upgrade_to_head  # noqa: E402
from services.common.models import (  # noqa: E402
    Controller,
    Job,
    JobEvent,
    RegistrationRecord,
    ToolpathRecord,
    Upload,
)
from tests.services.api.dashboard.conftest import csrf_of  # noqa: E402
from tests.support.processes import fresh_postgres_database  # noqa: E402

POSTGRES = "postgresql+psycopg://postgres@127.0.0.1:5432/test"
TARGET_MS = 200.0
STATE_WEIGHTS = {
    "done": 70,
    "failed": 8,
    "needs_review": 5,
    "cancelled": 3,
    "queued": 4,
    "registering": 2,
    "planning": 2,
    "ready": 3,
    "uploading": 3,
}
CONTROLLERS = ("cell1-irc5", "cell2-irc5", "cell3-omnicore", "cell4-omnicore")
ERRORS = (
    "input: curve file has 3 points; a trim line needs at least 8",
    "registration failed: no_fit",
    "upload to cell2-irc5 failed: controller rejected the request (-1073445879): busy",
    "path_planning: interference could not be cleared at loop points 120-135",
)


def seed(url: str, n_jobs: int, rng: random.Random) -> None:
    engine = make_engine(url)
    now = dt.datetime.now(dt.UTC)
    states = list(STATE_WEIGHTS)
    weights = list(STATE_WEIGHTS.values())
    with engine.begin() as conn:
        conn.execute(
            insert(Controller),
            [
                {"name": name, "host": f"10.0.0.{i + 10}", "port": 21 if "irc5" in name else 443,
                 "protocol": "ftp" if "irc5" in name else "rws2", "remote_dir": "/hd0a/jobs",
                 "rapid_task": "T_ROB1", "load_after_upload": True, "tls_verify": "verify",
                 "connect_timeout_s": 5.0, "io_timeout_s": 30.0, "created_at": now}
                for i, name in enumerate(CONTROLLERS)
            ],
        )  # fmt: skip
        jobs, regs, paths, events, uploads = [], [], [], [], []
        for i in range(n_jobs):
            state = rng.choices(states, weights)[0]
            created = now - dt.timedelta(seconds=rng.uniform(0, 30 * 86400))
            job_id = "J" + secrets.token_hex(10).upper()
            registered = state not in ("queued", "registering") and rng.random() > 0.05
            reg_status = (
                "needs_review" if state == "needs_review" else ("ok" if registered else None)
            )
            error = rng.choice(ERRORS) if state == "failed" else None
            controller = rng.choice(CONTROLLERS)
            jobs.append(
                {"id": job_id, "order_id": f"ORD-{i // 2:06d}", "case_id": f"CASE-{i // 8:05d}",
                 "arch": "upper" if i % 2 else "lower", "stage": i % 40, "controller": controller,
                 "priority": 5, "request_sha256": "0" * 64, "state": state,
                 "progress_stage": state, "progress_pct": 100.0 if registered else 35.0,
                 "registration_status": reg_status,
                 "upload_state": "done" if state == "done" else None,
                 "error_kind": error.split(":")[0] if error else None, "error": error,
                 "attempts": 1, "upload_attempts": 1 if state == "done" else 0,
                 "model_filename": "model.ply", "curve_filename": "curve.csv",
                 "model_sha256": "1" * 64, "curve_sha256": "2" * 64,
                 "timings_s": {"registration": rng.uniform(2, 12), "planning": rng.uniform(1, 4)},
                 "created_at": created, "updated_at": created + dt.timedelta(seconds=30),
                 "started_at": created + dt.timedelta(seconds=2),
                 "finished_at": created + dt.timedelta(seconds=30) if state in (
                     "done", "failed", "cancelled", "needs_review") else None}
            )  # fmt: skip
            events.append(
                {"job_id": job_id, "at": created, "from_state": None, "to_state": "queued",
                 "reason": "submitted", "actor": "mes:erp"}
            )  # fmt: skip
            if registered:
                regs.append(
                    {"job_id": job_id, "status": reg_status, "mean_mm": rng.uniform(0.01, 0.3),
                     "max_mm": rng.uniform(0.1, 1.5), "p95_mm": rng.uniform(0.05, 0.8),
                     "inlier_fraction": rng.uniform(0.8, 1.0), "best_dz_mm": 1.0,
                     "reasons": [], "trust": {}, "T_model_curve": [], "chosen_state": {},
                     "layers": [], "timings_s": {}, "result": {}, "created_at": created}
                )  # fmt: skip
                paths.append(
                    {"job_id": job_id, "cycle_time_s": rng.uniform(12, 60), "n_points": 600,
                     "modules": ["T1"], "summary": {}, "created_at": created}
                )  # fmt: skip
            if state == "done":
                uploads.append(
                    {"job_id": job_id, "controller_id": CONTROLLERS.index(controller) + 1,
                     "attempt": 1, "protocol": "ftp", "started_at": created, "duration_s": 1.2,
                     "finished_at": created, "result": "ok" if rng.random() > 0.03 else "failed"}
                )  # fmt: skip
        for table, rows in (
            (Job, jobs),
            (JobEvent, events),
            (RegistrationRecord, regs),
            (ToolpathRecord, paths),
            (Upload, uploads),
        ):
            for start in range(0, len(rows), 2000):
                conn.execute(insert(table), rows[start : start + 2000])
    if url.startswith("postgresql"):
        # As autovacuum would after a day of submissions: the planner needs the statistics.
        with engine.connect().execution_options(isolation_level="AUTOCOMMIT") as conn:
            conn.exec_driver_sql("ANALYZE")
    engine.dispose()


def timed(call: Callable[[], object], repeat: int) -> tuple[float, float]:
    """(p50, p95) in ms after one warm-up call."""
    call()
    samples = []
    for _ in range(repeat):
        started = time.perf_counter()
        call()
        samples.append((time.perf_counter() - started) * 1000)
    samples.sort()
    return statistics.median(samples), samples[min(len(samples) - 1, int(0.95 * len(samples)))]


@contextmanager
def database(backend: str) -> Iterator[str]:
    if backend == "postgresql":
        with fresh_postgres_database(POSTGRES) as url:
            upgrade_to_head(url)
            yield url
    else:
        with tempfile.TemporaryDirectory() as tmp:
            url = f"sqlite:///{Path(tmp) / 'aligner.db'}"
            upgrade_to_head(url)
            yield url


def run(
    backend: str, n_jobs: int, repeat: int, counters_ttl_s: float
) -> list[tuple[str, str, float, float]]:
    rng = random.Random(7)
    with database(backend) as url, tempfile.TemporaryDirectory() as data:
        started = time.perf_counter()
        seed(url, n_jobs, rng)
        print(f"[{backend}] seeded {n_jobs} jobs in {time.perf_counter() - started:.1f} s")
        settings = ApiSettings(data_dir=Path(data), database_url=url, run_sweeper=False)
        app = create_app(settings)
        app.state.dashboard_config = DashboardConfig(counters_ttl_s=counters_ttl_s)
        with make_session_factory(make_engine(url))() as session:
            _, key = keys_service.create_key(session, name="bench", role="operator")
        with TestClient(app) as client:
            token = csrf_of(client.get("/login").text)
            client.post("/login", data={"api_key": key, "csrf_token": token})
            first = client.get("/dashboard/jobs?limit=50")
            assert first.status_code == 200 and f"{n_jobs} jobs" in first.text, first.text[:300]
            older = first.text.split('" id="older"')[0].rsplit('href="', 1)[1].replace("&amp;", "&")
            some_id = first.text.split('<tr id="job-', 1)[1].split('"', 1)[0]
            active = [r.split('"')[0] for r in first.text.split('<tr id="job-')[1:]]

            def get(path: str, **kw: object) -> Callable[[], object]:
                def call() -> object:
                    response = client.get(path, **kw)  # type: ignore[arg-type]
                    assert response.status_code == 200, (path, response.status_code)
                    return response

                return call

            views = [
                ("API list (baseline)", get("/api/v1/jobs?limit=50", headers={"X-API-Key": key})),
                ("list, no filter", get("/dashboard/jobs?limit=50")),
                ("list, 2 states", get("/dashboard/jobs?state=failed&state=needs_review")),
                ("list, controller + time", get(
                    "/dashboard/jobs?controller=cell2-irc5&created_from=2026-01-01T00:00")),
                ("list, free text", get("/dashboard/jobs?q=interference")),
                ("list, next page (cursor)", get(older)),
                ("list, 200 rows", get("/dashboard/jobs?limit=200")),
                ("live rows + counters (50 ids)", get(
                    "/dashboard/jobs/live?" + "&".join(f"id={j}" for j in active))),
                ("job page", get(f"/dashboard/jobs/{some_id}")),
                ("controllers page", get("/dashboard/controllers")),
            ]  # fmt: skip
            return [(backend, name, *timed(call, repeat)) for name, call in views]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--jobs", type=int, default=10_000)
    parser.add_argument("--repeat", type=int, default=30)
    parser.add_argument("--sqlite", action="store_true", help="also time the embedded SQLite")
    parser.add_argument(
        "--counters-ttl",
        type=float,
        default=0.0,
        help="seconds the header counters are shared (service default 5; 0: every request)",
    )
    args = parser.parse_args()
    results = []
    for backend in ("postgresql", *(("sqlite",) if args.sqlite else ())):
        results += run(backend, args.jobs, args.repeat, args.counters_ttl)
    print(
        f"\n{args.jobs} jobs, {args.repeat} requests per view, in-process ASGI (server time), "
        f"counters shared for {args.counters_ttl:g} s"
    )
    header = f"{'backend':<11} {'view':<32} {'p50 ms':>8} {'p95 ms':>8} {'x API':>7}"
    print(header + f" {'p50<200':>7}")
    baseline = {b: p50 for b, name, p50, _ in results if name.startswith("API list")}
    worst = 0.0
    for backend, name, p50, p95 in results:
        ratio = p50 / baseline[backend]
        ok = "yes" if p50 < TARGET_MS else "NO"
        if name.startswith("list"):
            worst = max(worst, p50)
        print(f"{backend:<11} {name:<32} {p50:8.1f} {p95:8.1f} {ratio:7.2f} {ok:>7}")
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    print(f"\nslowest list view p50: {worst:.1f} ms (target < {TARGET_MS:.0f} ms)")
    print(f"load average {load} on {os.cpu_count()} CPUs (times grow with other work)")
    return 0 if worst < TARGET_MS else 1


if __name__ == "__main__":
    raise SystemExit(main())
