"""Service load: N jobs from C concurrent clients with real 5-10 MB models, W worker processes.

Starts the real stack on this machine — the API under uvicorn (A processes), a Celery worker
with W prefork processes, a fresh PostgreSQL database on the local server, a private Redis —
and submits N jobs from C client threads (models: dense clouds from the real scans by the
engine's case generator, binary PLY spread over 5-10 MB, every job's bytes distinct as every
scan is). In the same run:

1. the floor: bench/upload_floor.py, a bare ASGI app that only streams the body through
   SHA-256 into a file and fsyncs it, on the same uvicorn, hit by the same clients with the
   same bodies (N/2 of them): what any server must do to accept these uploads durably here;
2. the service, workers idle: N/2 submissions while no worker runs (the queue fills);
3. the service, workers busy: the other N/2 while the W workers (niced, as deployed) run;
4. every job to its end; each completed exactly once (one registration row, one tool-path row,
   one .mod); throughput against the engine alone (read, register, plan and post) in a loop in
   W processes, before and after.

The clients send ready-made multipart bodies, so the client threads (on the same two cores as
the server here; on the shop floor the MES is another machine) spend as little CPU as they can.
One warm-up submission per API process is sent first and not counted.

    .venv/bin/python bench/service_load.py [--jobs 200] [--clients 20] [--workers 2]

Targets: POST p99 < 300 ms; service throughput within 20 % of the engine alone.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import os
import secrets
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))

import httpx  # noqa: E402
import psycopg  # noqa: E402
from sqlalchemy import func, select  # noqa: E402
from sqlalchemy.engine import make_url  # noqa: E402
from sqlalchemy.orm import Session, sessionmaker  # noqa: E402

from services.common import keys  # noqa: E402
from services.common.db import make_engine, make_session_factory  # noqa: E402
from services.common.models import Artifact, Job, RegistrationRecord, ToolpathRecord  # noqa: E402
from tests.support.processes import terminate  # noqa: E402

DENTAL = REPO_ROOT.parent / "shared" / "data" / "dental"
SCANS = ("iosseg_001_upper", "iosseg_010_lower", "iosseg_042_lower", "iosseg_064_upper")
PG = os.environ.get(
    "ALIGNER_TEST_POSTGRES_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test"
)


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def wait_port(port: int, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return
        except OSError:
            time.sleep(0.1)
    raise SystemExit(f"nothing listens on {port} after {timeout}s")


# Model sizes spread over the 5-10 MB range (one per scan).
TARGET_MB = (5.0, 6.7, 8.3, 10.0)
PLY_COMMENT = b"comment written by aligner_engine"


def make_cases(out: Path) -> list[tuple[Path, Path, str]]:
    import numpy as np

    from aligner_engine import cases, io

    made = []
    for i, scan in enumerate(SCANS):
        mesh, labels = cases.load_scan(DENTAL / f"{scan}.ply")
        case = cases.make_case(mesh, labels, cases.CaseSpec(seed=11 + i), name=scan)
        model = out / f"{scan}_cloud.ply"
        curve = out / f"{scan}_curve.csv"
        points, normals = case.model_cloud.points, case.model_cloud.normals
        keep = min(len(points), int(TARGET_MB[i] * 1e6 / (points.itemsize * 6)))
        pick = np.sort(np.random.default_rng(i).choice(len(points), keep, replace=False))
        io.write_point_cloud_ply(model, points[pick], None if normals is None else normals[pick])
        io.write_curve_csv(curve, case.curve)
        made.append((model, curve, "upper" if "upper" in scan else "lower"))
    return made


def engine_job(args: tuple[str, str, int]) -> float:
    """One job through the engine alone, as the worker runs it (read, register, plan, post)."""
    from aligner_engine import pipeline, registration
    from aligner_engine.cell import CellProfile
    from aligner_engine.io import read_curve, read_model

    model_path, curve_path, n = args
    started = time.perf_counter()
    model = read_model(model_path)
    result = registration.register(model, read_curve(curve_path))
    artifacts = pipeline.registration_artifacts(model, result)
    info = pipeline.ProgramInfo(job_id=f"JBASE{n:04d}", order_id="BASE", created_at="2026")
    model = read_model(model_path)  # the plan stage re-reads the model, as the worker does
    pipeline.plan_and_post(model, result.registered_curve, CellProfile(), info, registration=result)
    assert artifacts
    return time.perf_counter() - started


def submission_body(
    payloads: list[tuple[bytes, bytes, str]], n: int, order: str = "LOAD"
) -> tuple[dict[str, str], bytes]:
    """Job n's multipart body, encoded by httpx before the clock starts."""
    model, curve, arch = payloads[n % len(payloads)]
    # Every job a different scan, as on the shop floor: no two models share bytes, so the
    # content-addressed store writes each one.
    model = model.replace(PLY_COMMENT, PLY_COMMENT + b" for job %d" % n, 1)
    request = httpx.Request(
        "POST",
        "http://x/",
        data={"order_id": f"{order}-{n:04d}", "case_id": f"C{n % 4}", "arch": arch, "stage": "1"},
        files={"model": ("model.ply", model), "curve": ("curve.csv", curve)},
    )
    body = request.read()
    return {"content-type": request.headers["content-type"]}, body


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(q / 100 * (len(ordered) - 1)))]


@dataclass
class Phase:
    """One batch of submissions: latencies in ms, the job ids, the wall time."""

    name: str
    latencies_ms: list[float]
    job_ids: list[str]
    wall_s: float

    def row(self) -> str:
        p50, p95, p99 = (percentile(self.latencies_ms, q) for q in (50, 95, 99))
        rate = len(self.latencies_ms) / self.wall_s
        return f"| {self.name} | {p50:.0f} / {p95:.0f} / {p99:.0f} ms | {rate:.1f} POST/s |"

    @property
    def p99(self) -> float:
        return percentile(self.latencies_ms, 99)


def submit_batch(
    name: str,
    base: str,
    key: str,
    payloads: list[tuple[bytes, bytes, str]],
    numbers: list[int],
    clients: int,
) -> Phase:
    """Submit jobs ``numbers`` from ``clients`` threads, each sending one job after another."""

    def client_run(client_no: int) -> list[tuple[float, str]]:
        out = []
        with httpx.Client(base_url=base, headers={"X-API-Key": key}, timeout=120) as http:
            for n in numbers[client_no::clients]:
                headers, body = submission_body(payloads, n)
                t0 = time.perf_counter()
                response = http.post("/api/v1/jobs", content=body, headers=headers)
                latency = time.perf_counter() - t0
                assert response.status_code == 202, response.text
                out.append((latency * 1000, str(response.json().get("id", ""))))
        return out

    print(f"{name}: {len(numbers)} submissions from {clients} clients ...", flush=True)
    started = time.perf_counter()
    with cf.ThreadPoolExecutor(clients) as pool:
        results = [r for chunk in pool.map(client_run, range(clients)) for r in chunk]
    wall_s = time.perf_counter() - started
    phase = Phase(name, [r[0] for r in results], [r[1] for r in results], wall_s)
    print(phase.row(), flush=True)
    return phase


def warm_up(base: str, key: str, payloads: list[tuple[bytes, bytes, str]], n: int) -> None:
    """One submission per API process, not counted (imports, first connections)."""
    with httpx.Client(base_url=base, headers={"X-API-Key": key}, timeout=60) as http:
        for i in range(n):
            headers, body = submission_body(payloads, 90_000 + i, order="WARM")
            assert http.post("/api/v1/jobs", content=body, headers=headers).status_code == 202


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--jobs", type=int, default=200)
    parser.add_argument("--clients", type=int, default=20)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--baseline-jobs", type=int, default=12)
    parser.add_argument("--timeout", type=float, default=3600)
    parser.add_argument("--api-workers", type=int, default=2, help="uvicorn worker processes")
    parser.add_argument(
        "--submit-only", action="store_true",
        help="no compute worker, no engine baseline: the floor and the API's submissions alone",
    )  # fmt: skip
    args = parser.parse_args()
    if not DENTAL.is_dir():
        raise SystemExit(f"the real scans are not in {DENTAL}")

    tmp = Path(tempfile.mkdtemp(prefix="aligner-load-"))
    procs: list[subprocess.Popen[bytes]] = []
    url = make_url(PG)
    admin = url.set(drivername="postgresql").render_as_string(hide_password=False)
    db_name = "aligner_load_" + secrets.token_hex(4)
    with psycopg.connect(admin, autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{db_name}"')
    db_url = url.set(database=db_name).render_as_string(hide_password=False)

    def start(cmd: list[str], env: dict[str, str], log: Path) -> subprocess.Popen[bytes]:
        with log.open("ab") as out:
            proc = subprocess.Popen(cmd, env=env, cwd=REPO_ROOT, stdout=out, stderr=out)
        procs.append(proc)
        return proc

    def stop(proc: subprocess.Popen[bytes]) -> None:
        terminate(proc)

    try:
        print("making cases from the real scans ...", flush=True)
        cases = make_cases(tmp)
        sizes = [c[0].stat().st_size / 1e6 for c in cases]
        print(f"models: {', '.join(f'{s:.1f} MB' for s in sizes)}", flush=True)
        payloads = [(c[0].read_bytes(), c[1].read_bytes(), c[2]) for c in cases]

        # Baseline: the engine alone in W processes, before and after the service run (the
        # machine is shared, so the load may change; both are reported, their mean is used).
        work = [(str(cases[i % len(cases)][0]), str(cases[i % len(cases)][1]), i)
                for i in range(args.baseline_jobs)]  # fmt: skip

        def baseline() -> tuple[float, list[float]]:
            started = time.perf_counter()
            with get_context("spawn").Pool(args.workers) as pool:
                times = pool.map(engine_job, work)
            return len(work) / (time.perf_counter() - started) * 60, times

        engine_rate_before, engine_times = (0.0, [])
        if not args.submit_only:
            engine_rate_before, engine_times = baseline()
            print(f"engine alone: {engine_rate_before:.1f} jobs/min", flush=True)

        base_env = {k: v for k, v in os.environ.items() if not k.startswith("ALIGNER_")}
        uvicorn_cmd = [sys.executable, "-m", "uvicorn", "--host", "127.0.0.1",
                       "--log-level", "warning", "--workers", str(args.api_workers)]  # fmt: skip
        half = args.jobs if args.submit_only else args.jobs // 2
        first, second = list(range(half)), list(range(half, args.jobs))

        # The floor: the bare durable-accept server, same uvicorn, clients and bodies.
        floor_dir = tmp / "floor"
        floor_dir.mkdir()
        floor_port = free_port()
        floor = start(
            [*uvicorn_cmd, "--port", str(floor_port), "--app-dir", str(REPO_ROOT / "bench"),
             "upload_floor:app"],
            {**base_env, "FLOOR_DIR": str(floor_dir)}, tmp / "floor.log",
        )  # fmt: skip
        wait_port(floor_port, 60)
        floor_base = f"http://127.0.0.1:{floor_port}"
        warm_up(floor_base, "-", payloads, args.api_workers)
        floor_phase = submit_batch(
            "floor: bare ASGI, SHA-256 + write + fsync", floor_base, "-", payloads, first,
            args.clients,
        )  # fmt: skip
        stop(floor)

        redis_port = free_port()
        start(["redis-server", "--port", str(redis_port), "--bind", "127.0.0.1", "--save", "",
               "--appendonly", "no", "--dir", str(tmp)], base_env, tmp / "redis.log")  # fmt: skip
        wait_port(redis_port, 10)
        env = {
            **base_env,
            "ALIGNER_DATABASE_URL": db_url,
            "ALIGNER_BROKER_URL": f"redis://127.0.0.1:{redis_port}/0",
            "ALIGNER_DATA_DIR": str(tmp / "data"),
            "ALIGNER_REQUEUE_AFTER_S": "3600",  # no re-enqueue under a deliberately deep queue
            "PYTHONPATH": str(REPO_ROOT),
        }
        subprocess.run([sys.executable, "-m", "aligner_cli", "migrate"], env=env, check=True,
                       cwd=REPO_ROOT, capture_output=True)  # fmt: skip
        engine = make_engine(db_url)
        sessions = make_session_factory(engine)
        with sessions() as session:
            _, key = keys.create_key(session, name="load", role="mes")
        api_port = free_port()
        start([*uvicorn_cmd, "--port", str(api_port), "--factory",
               "services.api.main:app_from_env"], env, tmp / "api.log")  # fmt: skip
        wait_port(api_port, 60)
        base = f"http://127.0.0.1:{api_port}"
        warm_up(base, key, payloads, args.api_workers)

        # Phase 1: the queue fills while no worker runs; phase 2: the same clients submit
        # while the workers (niced, as deployed) are busy with phase 1's jobs.
        idle_phase = submit_batch("service, workers idle", base, key, payloads, first, args.clients)
        phases = [floor_phase, idle_phase]
        if args.submit_only:
            print_report(args, sizes, phases, None)
            return 0
        workers_started = time.perf_counter()
        start([sys.executable, "-m", "celery", "-A", "services.worker.main", "worker", "-Q",
               "compute", "-c", str(args.workers), "--pool", "prefork", "--without-gossip",
               "--without-mingle", "--loglevel", "WARNING"], env, tmp / "worker.log")  # fmt: skip
        deadline = time.monotonic() + 120
        while not count_started(sessions):
            if time.monotonic() > deadline:
                raise SystemExit("the workers did not start a job in 120 s")
            time.sleep(0.2)
        busy_phase = submit_batch(
            "service, workers busy", base, key, payloads, second, args.clients
        )
        phases.append(busy_phase)
        job_ids = idle_phase.job_ids + busy_phase.job_ids

        deadline = time.monotonic() + args.timeout
        while True:
            with sessions() as session:
                open_jobs = session.scalar(
                    select(func.count())
                    .select_from(Job)
                    .where(Job.state.not_in(["done", "failed", "needs_review", "cancelled"]))
                )
            if not open_jobs:
                break
            if time.monotonic() > deadline:
                raise SystemExit(f"{open_jobs} jobs still open after {args.timeout}s")
            time.sleep(1)
        work_wall = time.perf_counter() - workers_started
        with sessions() as session:
            states = dict(
                session.execute(select(Job.state, func.count()).group_by(Job.state)).all()
            )  # type: ignore[arg-type]
            once = completed_once(session, job_ids)
            timings = session.scalars(select(Job.timings_s)).all()
        engine.dispose()
        engine_rate_after, more_times = baseline()
        engine_times += more_times
        engine_rate = (engine_rate_before + engine_rate_after) / 2
        # Every job the workers ran (the warm-up ones too) over the time they ran.
        service_rate = sum(states.values()) / work_wall * 60
        stage_s = [sum(float(v) for v in t.values()) for t in timings if t]
        throughput = Throughput(
            states, once, service_rate, work_wall, engine_rate_before, engine_rate_after,
            statistics.mean(engine_times), len(work), statistics.mean(stage_s), engine_rate,
        )  # fmt: skip
        print_report(args, sizes, phases, throughput)
        return 0 if once else 1
    finally:
        for proc in reversed(procs):
            stop(proc)
        shutil.rmtree(tmp, ignore_errors=True)
        with psycopg.connect(admin, autocommit=True) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{db_name}" WITH (FORCE)')


def count_started(sessions: sessionmaker[Session]) -> int:
    with sessions() as session:
        return int(
            session.scalar(select(func.count()).select_from(Job).where(Job.state != "queued")) or 0
        )


def completed_once(session: Session, job_ids: list[str]) -> bool:
    """One registration row, one tool-path row and one .mod for every job."""

    def per_job(stmt: Any) -> dict[str, int]:
        return dict(session.execute(stmt).all())  # type: ignore[arg-type]

    regs = per_job(
        select(RegistrationRecord.job_id, func.count()).group_by(RegistrationRecord.job_id)
    )
    paths = per_job(select(ToolpathRecord.job_id, func.count()).group_by(ToolpathRecord.job_id))
    mods = per_job(
        select(Artifact.job_id, func.count())
        .where(Artifact.name.like("%.mod"))
        .group_by(Artifact.job_id)
    )
    return all(regs.get(j) == 1 and paths.get(j) == 1 and mods.get(j) == 1 for j in job_ids)


@dataclass
class Throughput:
    states: dict[str, int]
    once: bool
    service_rate: float
    work_wall_s: float
    engine_before: float
    engine_after: float
    engine_mean_job_s: float
    baseline_jobs: int
    stage_mean_s: float
    engine_rate: float


def print_report(
    args: argparse.Namespace, sizes: list[float], phases: list[Phase], tp: Throughput | None
) -> None:
    floor = phases[0]
    print()
    print(f"{args.clients} clients, {args.api_workers} API processes, models "
          f"{min(sizes):.1f}-{max(sizes):.1f} MB, {args.workers} worker processes")  # fmt: skip
    print()
    print("| submissions | POST p50 / p95 / p99 | rate |")
    print("|---|---|---|")
    for phase in phases:
        print(phase.row())
    for phase in phases[1:]:
        print(f"| {phase.name}: p99 / floor p99 | {phase.p99 / floor.p99:.2f} | |")
    if tp is None:
        return
    print()
    print("| measure | value |")
    print("|---|---|")
    print(f"| end states | {tp.states} |")
    print(f"| every job completed exactly once | {tp.once} |")
    print(f"| service throughput | {tp.service_rate:.1f} jobs/min ({tp.work_wall_s:.0f} s) |")
    print(f"| engine alone, {args.workers} processes, before / after | "
          f"{tp.engine_before:.1f} / {tp.engine_after:.1f} jobs/min "
          f"(mean {tp.engine_mean_job_s:.2f} s/job, 2x{tp.baseline_jobs} jobs) |")  # fmt: skip
    print(f"| worker stage time, mean | {tp.stage_mean_s:.2f} s/job |")
    print(f"| ratio service / engine alone | {tp.service_rate / tp.engine_rate:.2f} |")
    p99 = max(phase.p99 for phase in phases[1:])
    ok = p99 < 300 and tp.once and tp.service_rate >= 0.8 * tp.engine_rate
    print(f"| targets met (p99 < 300 ms, once, >= 80 % of engine) | {ok} |")


if __name__ == "__main__":
    sys.exit(main())
