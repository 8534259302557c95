"""Real processes and databases for the service tests: fresh databases, a private Redis, real
worker processes, and a realistic case made from a real scan with the engine's case generator."""

from __future__ import annotations

import contextlib
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import psycopg
from sqlalchemy.engine import make_url

REPO_ROOT = Path(__file__).resolve().parents[2]


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def wait_for(
    predicate: Callable[[], object], timeout: float, what: str, step: float = 0.1
) -> object:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(step)
    raise AssertionError(f"timed out after {timeout}s waiting for {what}")


@contextlib.contextmanager
def fresh_postgres_database(base_url: str) -> Iterator[str]:
    """A new empty database on the server of ``base_url``; dropped afterwards."""
    url = make_url(base_url)
    name = "aligner_t_" + secrets.token_hex(4)
    admin = url.set(drivername="postgresql").render_as_string(hide_password=False)
    with psycopg.connect(admin, autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    try:
        yield url.set(database=name).render_as_string(hide_password=False)
    finally:
        with psycopg.connect(admin, autocommit=True) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


class PrivateRedis:
    """A redis-server of our own on a free port: restartable without touching the shared one
    (it keeps nothing on disk, like the shared one)."""

    def __init__(self, workdir: Path) -> None:
        self.port = free_port()
        self.workdir = workdir
        self.proc: subprocess.Popen[bytes] | None = None

    @property
    def url(self) -> str:
        return f"redis://127.0.0.1:{self.port}/0"

    def start(self) -> None:
        binary = shutil.which("redis-server")
        assert binary, "redis-server is not installed"
        self.proc = subprocess.Popen(
            [binary, "--port", str(self.port), "--bind", "127.0.0.1", "--save", "",
             "--appendonly", "no", "--dir", str(self.workdir)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )  # fmt: skip
        wait_for(lambda: port_open("127.0.0.1", self.port, 0.2), 10, "private redis")

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)
        self.proc = None


def terminate(proc: subprocess.Popen[bytes], timeout: float = 30.0) -> None:
    """Stop ``proc`` as a service is stopped: SIGTERM, then SIGKILL if it has not exited
    within ``timeout`` seconds; reaped either way."""
    if proc.poll() is not None:
        return
    proc.terminate()
    try:
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def port_open(host: str, port: int, timeout: float = 0.5) -> bool:
    try:
        with socket.create_connection((host, port), timeout=timeout):
            return True
    except OSError:
        return False


def service_env(**values: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("ALIGNER_")}
    env.update(values)
    env["PYTHONPATH"] = str(REPO_ROOT)
    return env


class WorkerProcess:
    """A real Celery worker (prefork) consuming the compute queue."""

    def __init__(self, env: dict[str, str], log_path: Path, queues: str = "compute") -> None:
        self.env = env
        self.log_path = log_path
        self.queues = queues
        self.proc: subprocess.Popen[bytes] | None = None
        # Its node name, kept across restarts (as a supervisor restarts a worker on its host).
        self.name = f"t{secrets.token_hex(3)}@{socket.gethostname()}"

    def start(self, wait: bool = True) -> None:
        """Start the worker; unless ``wait`` is false (then see ``wait_ready``), until it is
        ready."""
        log = self.log_path.open("ab")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "celery", "-A", "services.worker.main", "worker",
             "-Q", self.queues, "-c", "1", "--pool", "prefork", "--without-gossip",
             "--without-mingle", "--without-heartbeat", "-n", self.name,
             "--loglevel", "INFO"],
            cwd=REPO_ROOT, env=self.env, stdout=log, stderr=subprocess.STDOUT,
        )  # fmt: skip
        log.close()
        if wait:
            self.wait_ready()

    def wait_ready(self, timeout: float = 60) -> None:
        wait_for(lambda: b"ready." in self.log_path.read_bytes(), timeout, "celery worker ready")

    def children(self) -> list[int]:
        assert self.proc is not None
        path = Path(f"/proc/{self.proc.pid}/task/{self.proc.pid}/children")
        return [int(p) for p in path.read_text().split()] if path.exists() else []

    def stop(self) -> None:
        if self.proc is None:
            return
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.kill()
        self.proc = None

    def kill(self) -> None:
        """kill -9 the whole worker (main process and pool children)."""
        if self.proc is None:
            return
        for pid in [*self.children(), self.proc.pid]:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        self.proc.wait(timeout=10)
        self.proc = None

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")[-4000:]


def post_job(client: httpx.Client, order_id: str, model: bytes, curve: bytes) -> httpx.Response:
    """POST one job as the MES does: its form fields, a PLY model and a CSV curve."""
    return client.post(
        "/api/v1/jobs",
        data={"order_id": order_id, "case_id": order_id, "arch": "upper", "stage": "1"},
        files={"model": ("model.ply", model), "curve": ("curve.csv", curve)},
    )


def write_case(scan: Path, out_dir: Path, seed: int = 7, **spec: float) -> tuple[Path, Path]:
    """A realistic case from a real scan (the engine's generator): model in the machining frame,
    trim line in another frame (``spec``: CaseSpec damage, e.g. noise_sigma_mm). Returns
    (model .ply, curve .csv)."""
    from aligner_engine import cases, io

    mesh, labels = cases.load_scan(scan)
    case = cases.make_case(mesh, labels, cases.CaseSpec(seed=seed, **spec), name=scan.stem)  # type: ignore[arg-type]
    out_dir.mkdir(parents=True, exist_ok=True)
    model_path = out_dir / "model.ply"
    curve_path = out_dir / "curve.csv"
    io.write_mesh_ply(model_path, case.mesh.points, case.mesh.triangles, case.mesh.normals)
    io.write_curve_csv(curve_path, case.curve)
    return model_path, curve_path


ALIGNER = [sys.executable, "-m", "aligner_cli"]
WORKER_MARK = b"services.worker.main"


@dataclass
class Service:
    """``aligner serve`` on a free port with a data dir of its own (embedded, or on PostgreSQL +
    Redis through ``env``), in its own process group; its output and its workers' (they
    inherit it) in ``log_path``, and the stderr of every ``aligner`` command run on its data
    dir too. ``argv`` runs the command (default: this interpreter on the source tree), from
    ``cwd``. ``start`` makes an operator key first (``key``, which ``client`` sends)."""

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
        with self.log_path.open("a") as log:
            log.write(done.stderr)
        assert done.returncode == 0, done.stdout + done.stderr
        return done

    def create_key(self, role: str, name: str) -> str:
        return self.aligner("keys", "create", "--role", role, "--name", name).stdout.strip()

    def start(self, timeout: float = 120) -> None:
        self.key = self.create_key("operator", "suite-operator")
        port = free_port()
        self.base_url = f"http://127.0.0.1:{port}"
        with self.log_path.open("ab") as log:
            self.proc = subprocess.Popen(
                [*self.argv, "serve", "--port", str(port), "--data-dir", str(self.data_dir)],
                cwd=self.cwd, env=self.env, stdout=log, stderr=subprocess.STDOUT,
                start_new_session=True,
            )  # fmt: skip
        wait_for(lambda: self.ready() == 200, timeout, "aligner serve ready", step=0.25)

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
        for pid in children(self.proc.pid):
            line = _cmdline(pid)
            if WORKER_MARK in line and b"compute" in line:
                return pid
        return None

    def pool(self) -> list[int]:
        main = self.compute_worker()
        return children(main) if main else []

    def stop(self) -> list[int]:
        """SIGTERM, the process group SIGKILLed after a minute; then every process still
        naming the data dir is killed: those are returned (and kept in ``leftovers``)."""
        if self.proc is None:
            return self.leftovers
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
        return self.leftovers

    def log(self, tail: int | None = None) -> str:
        text = self.log_path.read_text(errors="replace")
        return text[-tail:] if tail else text


def children(pid: int) -> list[int]:
    """Child processes of ``pid``, whichever of its threads forked them (billiard forks pool
    processes from a thread of its own)."""
    found = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            found += [int(p) for p in (task / "children").read_text().split()]
        except OSError:
            continue
    return found


@contextlib.contextmanager
def stopped(pids: list[int]) -> Iterator[None]:
    """The processes stopped (SIGSTOP) for the block, let go (SIGCONT) after it, whatever
    happens (a worker's task processes, while a backlog is submitted)."""
    for pid in pids:
        os.kill(pid, signal.SIGSTOP)
    try:
        yield
    finally:
        for pid in pids:
            os.kill(pid, signal.SIGCONT)


def _cmdline(pid: int) -> bytes:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return b""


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


def judged_curves(case_dir: Path, curve: Path) -> dict[str, Path]:
    """The real trim line, and two made from it that the engine judges differently: three
    stray points 1.5 mm off (distance over the limit: needs_review, still plannable) and 1 mm
    of noise on every point (no fit: failed)."""
    import numpy as np

    from aligner_engine import io

    points = io.read_curve(curve)
    stray = points.copy()
    stray[np.linspace(0, len(points) - 1, 3).astype(int)] += [0.0, 0.0, 1.5]
    review = case_dir / "curve_stray.csv"
    io.write_curve_csv(review, stray)
    noisy = case_dir / "curve_noisy.csv"
    io.write_curve_csv(noisy, points + np.random.default_rng(1).normal(0.0, 1.0, points.shape))
    return {"ok": curve, "review": review, "failed": noisy}


def interruptible() -> None:
    """``preexec_fn`` of a child a test stops with SIGINT (Ctrl-C): a shell that runs the suite
    in the background starts it with SIGINT ignored, and an ignored signal is inherited."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
