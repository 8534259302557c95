"""Scale-out capacity: jobs per minute with 1 and 2 worker processes, local store vs S3.

For each store (the local directory; an S3 API server on loopback, moto's S3 service, spoken
to over HTTP by the production client) and each worker count, a fresh stack on this machine: a fresh
PostgreSQL database on the local server, a private Redis, the API under uvicorn and one Celery
worker with W prefork processes (with S3 the API and the worker have data directories of their
own, as on separate hosts). J jobs (meshes made from 4 real scans by the engine's case
generator, no controller; each job's files made unique by a PLY comment and a CSV comment
naming the job, so every submission uploads new blobs as a factory's patients do rather than
finding them in the content-addressed store) are submitted at once; the figure is J / (last job
done - first POST). Then J more as a backlog: POSTed while the worker's task processes are
stopped (SIGSTOP), timed from their release to the last `done` — the worker's own capacity,
without the API's uploads and this bench's requests on the same cores. The median compute
time of one job (its registration + planning stages) is printed too, and each step's median
per store: docs/deployment.md sizes a factory from these figures. Beside the wall clock, the
CPU seconds per job the stack burnt meanwhile (API, worker and its pool, Redis; the S3 server
apart; PostgreSQL not counted), which another engineer's load on the machine disturbs far
less than the throughput.

    .venv/bin/python bench/scaleout.py [--jobs 24] [--workers 1,2] [--rounds 1]

``--rounds R`` runs each (local, S3) pair R times, alternating, and reports the median of the
pairs' ratios (a shared machine's load changes between runs). Target: the S3 store within
10 % of the local one at the same worker count.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))

import httpx  # noqa: E402
from sqlalchemy import select  # noqa: E402

from services.common import keys  # noqa: E402
from services.common.db import make_engine, make_session_factory  # noqa: E402
from services.common.models import Job  # noqa: E402
from tests.support import s3_server  # noqa: E402
from tests.support.processes import (  # noqa: E402
    children,
    free_port,
    fresh_postgres_database,
    port_open,
    post_job,
    stopped,
    wait_for,
    write_case,
)

DENTAL = REPO_ROOT.parent / "shared" / "data" / "dental"
SCANS = ("iosseg_001_upper", "iosseg_010_lower", "iosseg_042_lower", "iosseg_064_upper")
PG = os.environ.get(
    "ALIGNER_TEST_POSTGRES_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test"
)
S3_ENV = {
    "AWS_ACCESS_KEY_ID": "bench",
    "AWS_SECRET_ACCESS_KEY": "bench-secret",
    "AWS_DEFAULT_REGION": "us-east-1",
}


def wait_port(port: int, timeout: float) -> None:
    wait_for(lambda: port_open("127.0.0.1", port), timeout, f"a listener on port {port}")


class Stack:
    """Processes started for one run, stopped together."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.procs: list[subprocess.Popen[bytes]] = []
        self.names: dict[int, str] = {}

    def start(self, name: str, cmd: list[str], env: dict[str, str]) -> None:
        with (self.tmp / f"{name}.log").open("ab") as out:
            proc = subprocess.Popen(cmd, env=env, cwd=REPO_ROOT, stdout=out, stderr=out)
        self.procs.append(proc)
        self.names[proc.pid] = name

    def cpu_seconds(self) -> dict[str, float]:
        """CPU each of the stack's processes and their children (the worker's pool) burnt so
        far, by name (api, worker, redis)."""
        totals: dict[str, float] = {}
        for proc in self.procs:
            if proc.poll() is not None:
                continue
            pids, total = [proc.pid], 0.0
            while pids:
                pid = pids.pop()
                with contextlib.suppress(FileNotFoundError, ProcessLookupError):
                    total += cpu_seconds(pid)
                    children = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
                    pids += [int(c) for c in children]
            totals[self.names[proc.pid]] = total
        return totals

    def pid(self, name: str) -> int:
        """The process started as ``name``."""
        (pid,) = (p.pid for p in self.procs if self.names[p.pid] == name)
        return pid

    def stop(self) -> None:
        for proc in reversed(self.procs):
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in self.procs:
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
        self.procs = []


def make_cases(out: Path) -> list[tuple[bytes, bytes]]:
    made = []
    for scan in SCANS:
        model, curve = write_case(DENTAL / f"{scan}.ply", out / scan)
        made.append((model.read_bytes(), curve.read_bytes()))
    return made


def unique_payload(payload: tuple[bytes, bytes], k: int) -> tuple[bytes, bytes]:
    """The case's model and curve with a comment naming job ``k``: same geometry, new bytes."""
    model, curve = payload
    after_format = model.index(b"\n", model.index(b"\nformat ") + 1) + 1  # after "ply", "format"
    model = model[:after_format] + f"comment bench job {k}\n".encode() + model[after_format:]
    return model, f"# bench job {k}\n".encode() + curve


def run(store: str, workers: int, n_jobs: int, payloads: list[tuple[bytes, bytes]],
        s3_endpoint: str | None, tmp: Path) -> dict[str, float]:  # fmt: skip
    stack = Stack(tmp)
    base_env = {k: v for k, v in os.environ.items() if not k.startswith("ALIGNER_")}
    with fresh_postgres_database(PG) as db_url:
        redis_port = free_port()
        redis_cmd = ["redis-server", "--port", str(redis_port), "--bind", "127.0.0.1",
                     "--save", "", "--appendonly", "no", "--dir", str(tmp)]  # fmt: skip
        stack.start("redis", redis_cmd, base_env)
        wait_port(redis_port, 10)
        env = {
            **base_env,
            "ALIGNER_DATABASE_URL": db_url,
            "ALIGNER_BROKER_URL": f"redis://127.0.0.1:{redis_port}/0",
            "ALIGNER_DATA_DIR": str(tmp / "shared-host"),
            "ALIGNER_REQUEUE_AFTER_S": "3600",
            "PYTHONPATH": str(REPO_ROOT),
        }
        api_env, worker_env = dict(env), dict(env)
        if store == "s3":
            from services.common.storage import s3_client

            assert s3_endpoint is not None
            bucket = f"scale-{uuid.uuid4().hex[:8]}"
            s3_client(s3_endpoint).create_bucket(Bucket=bucket)
            s3 = {"ALIGNER_ARTIFACT_STORE": f"s3://{bucket}/jobs",
                  "ALIGNER_S3_ENDPOINT_URL": s3_endpoint, **S3_ENV}  # fmt: skip
            api_env.update(s3, ALIGNER_DATA_DIR=str(tmp / "api-host"))
            worker_env.update(s3, ALIGNER_DATA_DIR=str(tmp / "worker-host"))
        subprocess.run([sys.executable, "-m", "aligner_cli", "migrate"], env=env, check=True,
                       cwd=REPO_ROOT, capture_output=True)  # fmt: skip
        engine = make_engine(db_url)
        sessions = make_session_factory(engine)
        with sessions() as session:
            _, key = keys.create_key(session, name="bench", role="mes")
        api_port = free_port()
        stack.start("api", [sys.executable, "-m", "uvicorn", "--host", "127.0.0.1", "--port",
                            str(api_port), "--log-level", "warning", "--factory",
                            "services.api.main:app_from_env"], api_env)  # fmt: skip
        try:
            wait_port(api_port, 60)
            ready = tmp / "worker.ready"
            worker_env["ALIGNER_READY_FILE"] = str(ready)
            stack.start("worker", [sys.executable, "-m", "celery", "-A", "services.worker.main",
                                   "worker", "-Q", "compute", "-c", str(workers), "--pool",
                                   "prefork", "--without-gossip", "--without-mingle",
                                   "--loglevel", "INFO"], worker_env)  # fmt: skip
            # the worker's start-up is not part of the throughput (nor its pool's warm-up)
            wait_for(ready.exists, 120, "the worker ready")
            time.sleep(3.0)
            with httpx.Client(base_url=f"http://127.0.0.1:{api_port}", timeout=60,
                              headers={"Authorization": f"Bearer {key}"}) as http:  # fmt: skip

                def submit(first: int) -> None:
                    for k in range(first, first + n_jobs):
                        model, curve = unique_payload(payloads[k % len(payloads)], k)
                        response = post_job(http, f"S-{k}", model, curve)
                        if response.status_code != 202:
                            raise SystemExit(f"submission refused: {response.text}")

                started, cpu_started = time.perf_counter(), stack.cpu_seconds()
                submit(0)
                rows = wait_all_ended(sessions)
                wall = time.perf_counter() - started
                cpu_now = stack.cpu_seconds()
                cpu = {k: v - cpu_started.get(k, 0.0) for k, v in cpu_now.items()}
                # The same again as a backlog: POSTed while the worker's task processes are
                # stopped, timed from their release (the worker's own capacity, without the
                # API's uploads on the same cores).
                with stopped(children(stack.pid("worker"))):
                    submit(n_jobs)
                    time.sleep(0.5)
                released = time.perf_counter()
                rows = wait_all_ended(sessions)  # both runs' jobs, checked below
                backlog_wall = time.perf_counter() - released
            # compute time of one job: its registration and planning stages
            job_s = [sum(float(v) for v in (r.timings_s or {}).values()) for r in rows]
            ended_badly = sum(r.state == "failed" for r in rows)
            if ended_badly:
                raise SystemExit(f"{ended_badly} jobs failed; see {tmp}")
        finally:
            stack.stop()
            engine.dispose()
    return {
        "wall_s": wall,
        "jobs_per_min": n_jobs / wall * 60,
        "backlog_jobs_per_min": n_jobs / backlog_wall * 60,
        "job_s": statistics.median(job_s),
        "cpu_per_job_s": sum(cpu.values()) / n_jobs,
        **{f"cpu:{k}": v / n_jobs for k, v in cpu.items()},
        **stage_steps(tmp / "worker.log"),
    }


def wait_all_ended(sessions: Any) -> list[Any]:
    """Every job's (state, timings_s) once every job has ended (30 min at most)."""
    deadline = time.monotonic() + 1800
    while True:
        with sessions() as session:
            rows = list(session.execute(select(Job.state, Job.timings_s)).all())
        if all(r.state in ("done", "failed", "needs_review") for r in rows):
            return rows
        if time.monotonic() > deadline:
            raise SystemExit("jobs did not end in 30 min")
        time.sleep(0.2)


def stage_steps(worker_log: Path) -> dict[str, float]:
    """Median seconds of each step of each stage over the run's jobs, from the worker's
    "stage timings" lines (``register.read``, ``plan.store``, ...)."""
    steps: dict[str, list[float]] = {}
    for line in worker_log.read_text(errors="replace").splitlines():
        if "stage timings " not in line:
            continue
        record, _ = json.JSONDecoder().raw_decode(line.split("stage timings ", 1)[1])
        stage = record.pop("stage")
        record.pop("job")
        for step, value in record.items():
            if isinstance(value, (int, float)):
                steps.setdefault(f"{stage}.{step}", []).append(float(value))
    return {f"step:{k}": statistics.median(v) for k, v in steps.items()}


def split_table(
    results: dict[tuple[str, int], list[dict[str, float]]],
    counts: list[int],
    kind: str,
    title: str,
    scale: float,
    fmt: str,
) -> None:
    """The first round's ``kind:NAME`` figures, local/S3 side by side, per worker count."""
    print(f"\n{title} (local/S3; first round)")
    for workers in counts:
        local, s3 = results[("local", workers)][0], results[("s3", workers)][0]
        names = sorted(k for k in local.keys() | s3.keys() if k.startswith(f"{kind}:"))
        pairs = (
            f"{n.split(':', 1)[1]} {scale * local.get(n, 0):{fmt}}/{scale * s3.get(n, 0):{fmt}}"
            for n in names
        )
        print(f"{workers} workers: " + ", ".join(pairs))


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process so far (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--jobs", type=int, default=24)
    parser.add_argument("--workers", default="1,2", help="worker process counts to run")
    parser.add_argument("--rounds", type=int, default=1, help="(local, S3) pairs per count")
    args = parser.parse_args()
    counts = [int(w) for w in args.workers.split(",")]
    tmp = Path(tempfile.mkdtemp(prefix="aligner-scaleout-"))
    print(
        f"load before: {os.getloadavg()[0]:.2f}; making cases from the real scans ...", flush=True
    )
    payloads = make_cases(tmp)
    results: dict[tuple[str, int], list[dict[str, float]]] = {}
    os.environ.update(S3_ENV)
    with s3_server.running(tmp / "s3-server.log") as (endpoint, s3_pid):
        # Interleaved (local, s3) per worker count, so a change of machine load hits both.
        for round_no in range(args.rounds):
            for workers in counts:
                for store in ("local", "s3"):
                    run_dir = tmp / f"{store}-{workers}-{round_no}"
                    run_dir.mkdir()
                    s3_cpu = cpu_seconds(s3_pid)
                    r = run(store, workers, args.jobs, payloads, endpoint, run_dir)
                    # what the S3 server itself burnt on this machine's cores, per job (a run
                    # is two sets of jobs: at once, then as a backlog)
                    r["s3_cpu_per_job_s"] = (cpu_seconds(s3_pid) - s3_cpu) / (2 * args.jobs)
                    r["load"] = os.getloadavg()[0]
                    results.setdefault((store, workers), []).append(r)
                    print(f"  {store:5s} {workers} workers: {r['jobs_per_min']:.1f} jobs/min,"
                          f" a backlog {r['backlog_jobs_per_min']:.1f}, load {r['load']:.2f}",
                          flush=True)  # fmt: skip
    print(f"\n{args.jobs} jobs per run, load after: {os.getloadavg()[0]:.2f}\n")
    print("| round | store | workers | load (1 min) | wall s | jobs/min | median job compute s |"
          " stack CPU s/job | S3 server CPU s/job | S3 / local jobs/min | a backlog, jobs/min |"
          " S3 / local, a backlog |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for round_no in range(args.rounds):
        for workers in counts:
            local = results[("local", workers)][round_no]
            for store in ("local", "s3"):
                r = results[(store, workers)][round_no]
                s3 = store == "s3"
                ratio = f"{r['jobs_per_min'] / local['jobs_per_min']:.3f}" if s3 else ""
                backlog = r["backlog_jobs_per_min"]
                backlog_ratio = f"{backlog / local['backlog_jobs_per_min']:.3f}" if s3 else ""
                print(f"| {round_no + 1} | {store} | {workers} | {r['load']:.2f} |"
                      f" {r['wall_s']:.1f} | {r['jobs_per_min']:.1f} | {r['job_s']:.2f} |"
                      f" {r['cpu_per_job_s']:.2f} | {r['s3_cpu_per_job_s']:.3f} |"
                      f" {ratio} | {backlog:.1f} | {backlog_ratio} |")  # fmt: skip
    print()
    for workers in counts:
        pairs = list(zip(results[("local", workers)], results[("s3", workers)], strict=True))
        speed = [s["jobs_per_min"] / lo["jobs_per_min"] for lo, s in pairs]
        backlog = [s["backlog_jobs_per_min"] / lo["backlog_jobs_per_min"] for lo, s in pairs]
        cpu = statistics.median(
            (s["cpu_per_job_s"] + s["s3_cpu_per_job_s"]) / lo["cpu_per_job_s"] for lo, s in pairs
        )
        print(f"{workers} workers: S3 / local jobs/min, POSTed at once "
              f"{', '.join(f'{x:.3f}' for x in speed)} (median {statistics.median(speed):.3f}); "
              f"the worker through a backlog {', '.join(f'{x:.3f}' for x in backlog)} (median "
              f"{statistics.median(backlog):.3f}); S3 / local CPU per job, the S3 server's "
              f"included, {cpu:.3f}")  # fmt: skip
    split_table(results, counts, "cpu", "stack CPU per job by process, s", 1.0, ".3f")
    split_table(
        results, counts, "step", "median step times, ms (worker's stage timings)", 1e3, ".0f"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
