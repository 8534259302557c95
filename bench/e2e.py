"""A job through the whole service, as the MES sees it: POST accepted -> `done`, cold and warm.

For each backend — the embedded default (`aligner serve`: SQLite + kombu's SQLAlchemy
transport) and PostgreSQL + Redis (`aligner serve` with ALIGNER_DATABASE_URL and
ALIGNER_BROKER_URL: a fresh database on the local server, a private redis-server) — this:

1. starts `aligner serve` and times it until /readyz answers;
2. submits the first job at once (cold: the first job after start), then --jobs more, one at a
   time (warm), each a mesh case made from a different real scan (distinct bytes);
3. reads each job's end time from the database (``finished_at``: the moment it became
   `done`), so polling adds nothing to the figure; POST -> done is that minus the moment the
   request was sent;
4. prints per stage where the time went, as the worker recorded it (the registration row's
   timings_s, the tool-path summary's timings_s, and the worker's "stage timings" log line
   for store and commit, which end after the stage's transaction).

With --throughput N: N jobs through `aligner serve --concurrency 2`, against the bare engine
(read, register, plan and post, pictures) over the same cases in 2 processes: the worker
through a backlog of N (its task processes stopped while the jobs are POSTed, then let go),
and the whole service under a burst of N POSTs; and the peak RSS of the worker's task
processes.

    .venv/bin/python bench/e2e.py [--jobs 5] [--backends embedded,postgres] [--throughput 40]
                                  [--rounds 3]

Targets: POST -> done <= 1.0 s median warm, <= 1.5 s for the first job after start (both
backends); throughput with 2 worker processes >= 90 % of the bare engine; worker RSS < 500 MB.
The machine is shared: read the figures with the load average printed beside them.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import re
import secrets
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))

from services.common.threads import use_one_openmp_thread  # noqa: E402

use_one_openmp_thread()  # as the CLI and the worker run the engine

import httpx  # noqa: E402
import psycopg  # noqa: E402
from sqlalchemy import select  # noqa: E402
from sqlalchemy.engine import make_url  # noqa: E402

from services.common.db import make_engine, make_session_factory  # noqa: E402
from services.common.models import Job, RegistrationRecord, ToolpathRecord  # noqa: E402
from tests.support.processes import post_job, stopped  # noqa: E402

DENTAL = REPO_ROOT.parent / "shared" / "data" / "dental"
SCANS = (
    "iosseg_001_upper", "iosseg_003_upper", "iosseg_008_upper", "iosseg_010_lower",
    "iosseg_016_lower", "iosseg_042_lower", "iosseg_064_upper", "iosseg_076_lower",
)  # fmt: skip
PG = os.environ.get(
    "ALIGNER_TEST_POSTGRES_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test"
)
ALIGNER = [sys.executable, "-m", "aligner_cli"]
# Rows of the stage table: (label, stage, key); stage "register" | "plan".
STAGES = (
    ("queue wait", "register", "queue_wait"),
    ("read", "register", "read"),
    ("prepare", "register", "prepare"),
    ("search", "register", "search"),
    ("ICP", "register", "icp"),
    ("refine", "register", "refine"),
    ("score", "register", "score"),
    ("pictures (registration)", "register", "pictures"),
    ("store", "register", "store"),
    ("commit", "register", "commit"),
    ("queue wait (plan)", "plan", "queue_wait"),
    ("read (plan)", "plan", "read"),
    ("path", "plan", "path"),
    ("robot (joints)", "plan", "robot"),
    ("post", "plan", "post"),
    ("tables", "plan", "tables"),
    ("pictures (frames, joints, fit)", "plan", "pictures"),
    ("store (plan)", "plan", "store"),
    ("commit (plan)", "plan", "commit"),
)
TIMING_LINE = re.compile(r"stage timings (\{.*\})")


@dataclass
class JobRun:
    job_id: str
    sent_at: float  # wall clock (time.time) when the POST was sent
    accepted_s: float  # POST round trip
    done_s: float = float("nan")  # POST sent -> finished_at
    state: str = ""
    stages: dict[str, dict[str, float]] = field(default_factory=dict)


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def make_cases(out: Path, count: int) -> list[tuple[Path, Path]]:
    """``count`` mesh cases (binary PLY mesh + CSV curve), each from a scan or seed of its own."""
    from aligner_engine import cases, io

    made = []
    for k in range(count):
        scan = DENTAL / f"{SCANS[k % len(SCANS)]}.ply"
        mesh, labels = cases.load_scan(scan)
        case = cases.make_case(mesh, labels, cases.CaseSpec(seed=11 + k), name=scan.stem)
        folder = out / f"case{k}"
        folder.mkdir(parents=True)
        io.write_mesh_ply(folder / "model.ply", case.mesh.points, case.mesh.triangles,
                          case.mesh.normals)  # fmt: skip
        io.write_curve_csv(folder / "curve.csv", case.curve)
        made.append((folder / "model.ply", folder / "curve.csv"))
    return made


class Service:
    """`aligner serve` in its own process group, its output in a log file."""

    def __init__(self, env: dict[str, str], data_dir: Path, concurrency: int, log: Path) -> None:
        self.env, self.data_dir, self.log = env, data_dir, log
        created = subprocess.run(
            [*ALIGNER, "keys", "create", "--role", "mes", "--name", "bench",
             "--data-dir", str(data_dir)],
            cwd=env["PYTHONPATH"], env=env, capture_output=True, text=True, check=True,
        )  # fmt: skip
        self.key = created.stdout.strip()
        self.port = free_port()
        self.started = time.perf_counter()
        with log.open("ab") as out:
            self.proc = subprocess.Popen(
                [*ALIGNER, "serve", "--port", str(self.port), "--data-dir", str(data_dir),
                 "--concurrency", str(concurrency)],
                cwd=env["PYTHONPATH"], env=env, stdout=out, stderr=subprocess.STDOUT,
                start_new_session=True,
            )  # fmt: skip
        self.client = httpx.Client(
            base_url=f"http://127.0.0.1:{self.port}", headers={"X-API-Key": self.key}, timeout=30
        )

    def wait_ready(self, timeout: float = 120) -> float:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                if self.client.get("/readyz").status_code == 200:
                    return time.perf_counter() - self.started
            except httpx.HTTPError:
                pass
            time.sleep(0.05)
        raise SystemExit(f"aligner serve not ready after {timeout} s; see {self.log}")

    def submit(self, model: Path, curve: Path, order: str) -> JobRun:
        model_bytes, curve_bytes = model.read_bytes(), curve.read_bytes()
        sent = time.time()
        t = time.perf_counter()
        response = post_job(self.client, order, model_bytes, curve_bytes)
        accepted = time.perf_counter() - t
        if response.status_code != 202:
            raise SystemExit(f"POST refused: {response.status_code} {response.text}")
        return JobRun(response.json()["id"], sent, accepted)

    def stop(self) -> None:
        self.client.close()
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()

    def worker_pool_rss_mb(self) -> list[float]:
        """Peak RSS (VmHWM) of the compute worker's task processes (children of its main)."""
        peaks = []
        for pid in _descendants(self.proc.pid):
            try:
                cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ")
                status = Path(f"/proc/{pid}/status").read_text()
            except OSError:
                continue
            if b"services.worker.main" not in cmdline:
                continue
            hwm = re.search(r"VmHWM:\s+(\d+) kB", status)
            if hwm:
                peaks.append(int(hwm.group(1)) / 1024)
        return peaks


def _descendants(pid: int) -> list[int]:
    out = subprocess.run(["ps", "-e", "-o", "pid=,ppid="], capture_output=True, text=True)
    children: dict[int, list[int]] = {}
    for line in out.stdout.splitlines():
        p, pp = (int(v) for v in line.split())
        children.setdefault(pp, []).append(p)
    found, todo = [], [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            found.append(child)
            todo.append(child)
    return found


def wait_done(
    sessions: Any, runs: list[JobRun], timeout: float = 300, every_s: float = 0.05
) -> None:
    """Poll the database (cheap; the figure comes from finished_at, not from the poll)."""
    deadline = time.monotonic() + timeout
    pending = {r.job_id: r for r in runs}
    while pending and time.monotonic() < deadline:
        with sessions() as session:
            rows = session.execute(
                select(Job.id, Job.state, Job.finished_at).where(Job.id.in_(list(pending)))
            ).all()
        for job_id, state, finished_at in rows:
            if state in ("done", "failed", "needs_review", "cancelled") and finished_at:
                run = pending.pop(job_id)
                run.state = state
                if finished_at.tzinfo is None:
                    finished_at = finished_at.replace(tzinfo=dt.UTC)
                run.done_s = finished_at.timestamp() - run.sent_at
        time.sleep(every_s)
    if pending:
        raise SystemExit(f"jobs not finished after {timeout} s: {sorted(pending)}")


def read_stages(sessions: Any, runs: list[JobRun], log: Path) -> None:
    """Stage timings as the worker recorded them (database) plus store/commit (its log)."""
    logged: dict[tuple[str, str], dict[str, float]] = {}
    for line in log.read_text(errors="replace").splitlines():
        m = TIMING_LINE.search(line)
        if m:
            record = json.loads(m.group(1))
            logged[(record.pop("job"), record.pop("stage"))] = record
    with sessions() as session:
        for run in runs:
            reg = session.scalars(
                select(RegistrationRecord).where(RegistrationRecord.job_id == run.job_id)
            ).first()
            path = session.scalars(
                select(ToolpathRecord).where(ToolpathRecord.job_id == run.job_id)
            ).first()
            run.stages["register"] = {
                **logged.get((run.job_id, "register"), {}),
                **((reg.timings_s or {}) if reg else {}),
            }
            run.stages["plan"] = {
                **logged.get((run.job_id, "plan"), {}),
                **(((path.summary or {}).get("timings_s") or {}) if path else {}),
            }


def run_backend(name: str, env: dict[str, str], data_dir: Path, cases: list, jobs: int, log: Path):  # type: ignore[no-untyped-def,type-arg]
    service = Service(env, data_dir, 1, log)
    try:
        ready_s = service.wait_ready()
        db_url = env.get("ALIGNER_DATABASE_URL") or f"sqlite:///{data_dir / 'aligner.db'}"
        engine = make_engine(db_url)
        sessions = make_session_factory(engine)
        runs = []
        for k in range(jobs + 1):  # the first is the cold one
            model, curve = cases[k % len(cases)]
            run = service.submit(model, curve, f"E2E-{name}-{k}")
            wait_done(sessions, [run])
            runs.append(run)
        time.sleep(0.3)  # the last stage's log line is written after its commit
        read_stages(sessions, runs, log)
        engine.dispose()
    finally:
        service.stop()
    return ready_s, runs


def engine_job(args: tuple[str, str]) -> float:
    """The bare engine on one case, in a pool process: read, register, plan and post, and the
    registration pictures (what the worker computes for a job, without the service).
    Returns the CPU seconds it took."""
    from aligner_engine import pipeline
    from aligner_engine.cell import CellProfile
    from aligner_engine.io import read_curve, read_model
    from aligner_engine.registration import register

    started = time.process_time()
    model = read_model(args[0])
    result = register(model, read_curve(args[1]))
    pipeline.registration_artifacts(model, result)
    info = pipeline.ProgramInfo("JBENCH", "bench", "2026-01-01T00:00:00+00:00")
    pipeline.plan_and_post(model, result.registered_curve, CellProfile(), info, result)
    return time.process_time() - started


def _cpu_s(pids: list[int]) -> dict[int, float]:
    tick = os.sysconf("SC_CLK_TCK")
    out = {}
    for pid in pids:
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        out[pid] = (int(fields[11]) + int(fields[12])) / tick
    return out


def _bare(work: list[tuple[str, str]]) -> tuple[float, float]:
    """Jobs per minute and CPU seconds per job of the bare engine in 2 processes."""
    with get_context("spawn").Pool(2) as pool:
        pool.map(engine_job, work[:2])  # imports, not counted
        t = time.perf_counter()
        cpu = pool.map(engine_job, work, chunksize=1)
        return len(work) / (time.perf_counter() - t) * 60, sum(cpu) / len(work)


def throughput(
    env: dict[str, str],
    data_dir: Path,
    cases: list[tuple[Path, Path]],
    n: int,
    log: Path,
    rounds: int,
) -> None:
    """N jobs through `aligner serve --concurrency 2`, against the bare engine in 2 processes
    run between the service's runs (the machine is shared and its speed drifts: each run is
    compared with the mean of the bare runs just before and just after it):

    - the worker's own throughput, ``rounds`` times: the N jobs POSTed while its task
      processes are stopped (SIGSTOP), the clock from their release (SIGCONT) to the last
      `done`, as a worker meets a backlog; the median of the rounds' ratios;
    - a burst: the N jobs POSTed at once, the clock from the first POST to the last `done`;
      the API, and this bench as the MES, share the two cores with the worker.

    Wall throughput and CPU per job of the worker's processes (in the burst), and their peak
    RSS. The bare runs happen with the service idle: it asks nothing of the CPU then."""
    work = [(str(cases[k % len(cases)][0]), str(cases[k % len(cases)][1])) for k in range(n)]
    service = Service(env, data_dir, 2, log)
    bare: list[float] = []
    bare_cpu: list[float] = []

    def bare_run() -> None:
        rate, cpu = _bare(work)
        bare.append(rate)
        bare_cpu.append(cpu)

    try:
        service.wait_ready()
        engine = make_engine(f"sqlite:///{data_dir / 'aligner.db'}")
        sessions = make_session_factory(engine)
        warm = [
            service.submit(Path(m), Path(c), f"TP-warm-{k}") for k, (m, c) in enumerate(work[:2])
        ]
        wait_done(sessions, warm)
        pids = _descendants(service.proc.pid)
        workers = [pid for pid in pids if b"services.worker.main" in _cmdline(pid)]
        drains = []
        for r in range(rounds):
            bare_run()
            drains.append(_drain(service, sessions, work, pool=workers[1:], tag=f"D{r}"))
        bare_run()
        cpu_start = _cpu_s(pids)
        t0 = time.time()
        runs = [service.submit(Path(m), Path(c), f"TP-{k}") for k, (m, c) in enumerate(work)]
        # Seldom: the bench's own queries would take CPU from the workers it measures.
        wait_done(sessions, runs, timeout=600, every_s=0.5)
        last = max(r.sent_at + r.done_s for r in runs)
        cpu_end = _cpu_s(pids)
        burst = n / (last - t0) * 60
        bare_run()
        rss = service.worker_pool_rss_mb()
        engine.dispose()
    finally:
        service.stop()
    drain_ratios = [d / ((bare[r] + bare[r + 1]) / 2) for r, d in enumerate(drains)]
    burst_ratio = burst / ((bare[-2] + bare[-1]) / 2)
    used = {pid: cpu_end.get(pid, 0.0) - cpu_start.get(pid, 0.0) for pid in cpu_start}
    worker_cpu = sum(v for pid, v in used.items() if pid in workers) / n
    main_cpu = used.get(workers[0], 0.0) / n if workers else 0.0  # the pool's parent
    other_cpu = sum(v for pid, v in used.items() if pid not in workers) / n
    engine_cpu = statistics.median(bare_cpu)
    print(
        f"\nthroughput, {n} jobs, 2 worker processes (embedded); the bare engine in 2 processes "
        f"ran {', '.join(f'{b:.1f}' for b in bare)} jobs/min, one run before and after each of "
        "the service's:\n"
        f"  worker, a backlog of {n}, {rounds} rounds: "
        f"{', '.join(f'{d:.1f}' for d in drains)} jobs/min = "
        f"{', '.join(f'{100 * x:.0f}' for x in drain_ratios)} % of the bare engine around each; "
        f"median {100 * statistics.median(drain_ratios):.0f} % (target >= 90 %)\n"
        f"  service, {n} POSTed at once: {burst:.1f} jobs/min = {100 * burst_ratio:.0f} % (the "
        "API and the submitting client on the same two cores)\n"
        f"CPU per job in the burst: worker processes {worker_cpu:.3f} s (of it the worker's main "
        f"process {main_cpu:.3f} s; API, gateway, serve {other_cpu:.3f} s), bare engine "
        f"{engine_cpu:.3f} s: the worker's work is {100 * engine_cpu / worker_cpu:.0f} % engine\n"
        f"worker processes' peak RSS {', '.join(f'{r:.0f}' for r in sorted(rss))} MB "
        f"(target < 500 MB); load average {os.getloadavg()[0]:.1f}"
    )


def _drain(
    service: Service, sessions: Any, work: list[tuple[str, str]], pool: list[int], tag: str
) -> float:
    """Jobs per minute of the worker through a backlog: the jobs are POSTed while its task
    processes (``pool``) are stopped, then let go. Its main process keeps running, so it
    holds no broker lock the API's publishes would wait for."""
    with stopped(pool):
        runs = [service.submit(Path(m), Path(c), f"TP-{tag}-{k}") for k, (m, c) in enumerate(work)]
        time.sleep(0.5)  # the last publishes settle; the main process takes its prefetch
    released = time.time()
    wait_done(sessions, runs, timeout=600, every_s=0.5)
    return len(runs) / (max(r.sent_at + r.done_s for r in runs) - released) * 60


def _cmdline(pid: int) -> bytes:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return b""


def print_table(results: dict[str, tuple[float, list[JobRun]]]) -> None:
    def fmt(v: float | None) -> str:
        return "       -" if v is None or v != v else f"{v:8.3f}"

    names = list(results)
    print(f"\n{'seconds':<26}" + "".join(f"{n + ' cold':>18}{n + ' warm':>18}" for n in names))
    for label, stage, key in STAGES:
        cells = []
        for n in names:
            runs = results[n][1]
            cold = runs[0].stages.get(stage, {}).get(key)
            warm = [r.stages.get(stage, {}).get(key) for r in runs[1:]]
            warm_v = [w for w in warm if isinstance(w, int | float)]
            cells += [fmt(cold), fmt(statistics.median(warm_v) if warm_v else None)]
        print(f"{label:<26}" + "".join(f"{c:>18}" for c in cells))
    for label, attr in (("POST round trip", "accepted_s"), ("POST -> done", "done_s")):
        cells = []
        for n in names:
            runs = results[n][1]
            cells += [fmt(getattr(runs[0], attr)),
                      fmt(statistics.median(getattr(r, attr) for r in runs[1:]))]  # fmt: skip
        print(f"{label:<26}" + "".join(f"{c:>18}" for c in cells))
    print(f"{'start -> ready':<26}" + "".join(f"{fmt(results[n][0]):>18}{'':>18}" for n in names))
    for n in names:
        states = sorted({r.state for r in results[n][1]})
        warm = sorted(r.done_s for r in results[n][1][1:])
        print(f"{n}: states {states}; warm POST -> done min {warm[0]:.3f} max {warm[-1]:.3f} s")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--jobs", type=int, default=5, help="warm jobs per backend")
    parser.add_argument("--backends", default="embedded,postgres")
    parser.add_argument("--throughput", type=int, default=0, metavar="N")
    parser.add_argument(
        "--rounds", type=int, default=3, help="with --throughput: backlogs the worker drains"
    )
    parser.add_argument(
        "--tree",
        type=Path,
        default=REPO_ROOT,
        help="the checkout whose service to run (e.g. an older revision, as a baseline; its "
        "worker may log no stage timings: those cells stay empty)",
    )
    parser.add_argument(
        "--cpu-nice",
        type=int,
        default=0,
        help="the task processes' niceness (deployed: 10). On a machine shared with other "
        "people's work a niced worker measures their load, not ours: 0 by default here",
    )
    args = parser.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="aligner-e2e-"))
    print(
        f"e2e bench in {tmp}; load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores;"
        f" worker niceness {args.cpu_nice}"
    )
    cases = make_cases(tmp / "cases", min(args.jobs + 1, len(SCANS)))
    base_env = {k: v for k, v in os.environ.items() if not k.startswith("ALIGNER_")}
    base_env["PYTHONPATH"] = str(args.tree.resolve())
    base_env["ALIGNER_CPU_NICE"] = str(args.cpu_nice)
    results: dict[str, tuple[float, list[JobRun]]] = {}
    redis = None
    databases: list[str] = []
    admin = make_url(PG).set(drivername="postgresql").render_as_string(hide_password=False)
    try:
        for backend in [b for b in args.backends.split(",") if b]:
            data_dir = tmp / backend
            env = dict(base_env)
            if backend == "postgres":
                url = make_url(PG)
                db_name = "aligner_e2e_" + secrets.token_hex(4)
                with psycopg.connect(admin, autocommit=True) as conn:
                    conn.execute(f'CREATE DATABASE "{db_name}"')
                databases.append(db_name)
                redis_port = free_port()
                redis = subprocess.Popen(
                    ["redis-server", "--port", str(redis_port), "--bind", "127.0.0.1",
                     "--save", "", "--appendonly", "no", "--dir", str(tmp)],
                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                )  # fmt: skip
                env["ALIGNER_DATABASE_URL"] = url.set(database=db_name).render_as_string(
                    hide_password=False
                )
                env["ALIGNER_BROKER_URL"] = f"redis://127.0.0.1:{redis_port}/0"
            results[backend] = run_backend(
                backend, env, data_dir, cases, args.jobs, tmp / f"{backend}.log"
            )
            print(f"{backend}: done; load average {os.getloadavg()[0]:.1f}", flush=True)
        if results:
            print_table(results)
        if args.throughput:
            throughput(
                base_env, tmp / "throughput", cases, args.throughput, tmp / "tp.log", args.rounds
            )
    finally:
        if redis is not None:
            redis.terminate()
            redis.wait()
        with psycopg.connect(admin, autocommit=True) as conn:
            for db_name in databases:
                conn.execute(f'DROP DATABASE IF EXISTS "{db_name}" WITH (FORCE)')
    return 0


if __name__ == "__main__":
    sys.exit(main())
