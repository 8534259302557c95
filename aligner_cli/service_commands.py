"""`aligner serve | keys create | migrate | worker | cells add`: the job service's commands.

Every command that touches the service's state takes ``--data-dir DIR`` (environment
``ALIGNER_DATA_DIR``, default ``./data``); ``ALIGNER_DATABASE_URL`` and ``ALIGNER_BROKER_URL``
switch from the embedded SQLite files to PostgreSQL and Redis. Only the standard library is
imported here; the service code is imported inside the handlers.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from aligner_cli.cells_command import add_check

REPO_ROOT = Path(__file__).resolve().parents[1]
WORKER_APP = "services.worker.main"
GATEWAY_APP = "services.robot_gateway.main"


def _add_data_dir(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--data-dir",
        help="service state directory (default: $ALIGNER_DATA_DIR or ./data)",
    )


def _apply_data_dir(args: argparse.Namespace) -> None:
    # Through the environment so worker subprocesses share the same database and broker.
    if getattr(args, "data_dir", None):
        os.environ["ALIGNER_DATA_DIR"] = str(Path(args.data_dir).expanduser().resolve())


def _fail(message: str) -> int:
    print(f"aligner: error: {message}", file=sys.stderr)
    return 2


def migrate_to_head() -> None:
    """Upgrade the configured database to the newest schema (Alembic)."""
    from alembic import command
    from alembic.config import Config

    cfg = Config(str(REPO_ROOT / "alembic.ini"))
    cfg.set_main_option("script_location", str(REPO_ROOT / "migrations"))
    cfg.attributes["configure_logging"] = False
    command.upgrade(cfg, "head")


def cmd_migrate(args: argparse.Namespace) -> int:
    _apply_data_dir(args)
    from services.common.settings import BaseServiceSettings

    settings = BaseServiceSettings()
    settings.ensure_dirs()
    migrate_to_head()
    print(f"database at head: {_redact(settings.db_url)}")
    return 0


def _redact(url: str) -> str:
    from sqlalchemy.engine import make_url

    return make_url(url).render_as_string(hide_password=True)


def cmd_keys_create(args: argparse.Namespace) -> int:
    _apply_data_dir(args)
    from services.common import keys
    from services.common.db import make_engine, make_session_factory
    from services.common.settings import BaseServiceSettings

    settings = BaseServiceSettings()
    settings.ensure_dirs()
    migrate_to_head()
    engine = make_engine(settings.db_url)
    try:
        with make_session_factory(engine)() as session:
            row, key = keys.create_key(session, name=args.name, role=args.role)
    except keys.KeyRequestError as exc:
        return _fail(str(exc))
    finally:
        engine.dispose()
    print(key)
    print(f"created {row.role} key {row.id} ({row.name}); it is shown only once", file=sys.stderr)
    return 0


def cmd_cells_add(args: argparse.Namespace) -> int:
    _apply_data_dir(args)
    from services.common import cells
    from services.common.db import make_engine, make_session_factory
    from services.common.settings import BaseServiceSettings

    path = Path(args.file)
    try:
        content = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        return _fail(f"cannot read cell profile {path}: {exc}")
    settings = BaseServiceSettings()
    settings.ensure_dirs()
    migrate_to_head()
    engine = make_engine(settings.db_url)
    try:
        with make_session_factory(engine)() as session:
            row, created = cells.upsert_cell(
                session, name=args.name, filename=path.name, content=content
            )
    except cells.CellProfileError as exc:
        return _fail(str(exc))
    finally:
        engine.dispose()
    print(f"{'added' if created else 'updated'} cell {row.name} ({row.sha256[:12]})")
    return 0


def worker_command(queues: str, concurrency: int, hostname: str = "compute@%h") -> list[str]:
    return [
        sys.executable,
        "-m",
        "celery",
        "-A",
        WORKER_APP,
        "worker",
        "-Q",
        queues,
        "-c",
        str(concurrency),
        "--pool",
        "prefork",
        "-n",
        hostname,
        "--without-gossip",
        "--without-mingle",
        "--loglevel",
        "INFO",
    ]


def cmd_worker(args: argparse.Namespace) -> int:
    _apply_data_dir(args)
    os.environ["ALIGNER_QUEUES"] = args.queues
    cmd = worker_command(args.queues, args.concurrency)
    os.execv(cmd[0], cmd)
    return 0  # not reached


def cmd_serve(args: argparse.Namespace) -> int:
    """API + dashboard + a real Celery worker (and the gateway worker when it exists)."""
    _apply_data_dir(args)
    import uvicorn

    from services.api.app import create_app
    from services.api.settings import ApiSettings

    settings = ApiSettings(host=args.host, port=args.port)
    settings.ensure_dirs()
    migrate_to_head()
    workers: list[subprocess.Popen[bytes]] = []
    compute_queues = "compute" if _gateway_available() else "compute,upload"
    ready_file = settings.data_dir / "compute-worker.ready"
    ready_file.unlink(missing_ok=True)
    env = {**os.environ, "ALIGNER_QUEUES": compute_queues, "ALIGNER_READY_FILE": str(ready_file)}
    commands = [(worker_command(compute_queues, args.concurrency), env)]
    if _gateway_available():
        from services.robot_gateway.main import worker_argv

        commands.append((worker_argv(1), os.environ.copy()))
    # uvicorn re-raises SIGTERM after its graceful shutdown; turn it into SystemExit so the
    # workers below are always stopped.
    signal.signal(signal.SIGTERM, _exit_on_signal)
    try:
        for cmd, cmd_env in commands:
            # Each worker in a session of its own: stopping its group reaches its pool too.
            workers.append(subprocess.Popen(cmd, env=cmd_env, start_new_session=True))
        _wait_for_worker(workers[0], ready_file)
        print(
            f"aligner service on http://{settings.host}:{settings.port} "
            f"(data in {settings.data_dir}); OpenAPI at /docs",
            file=sys.stderr,
        )
        uvicorn.run(create_app(settings), host=settings.host, port=settings.port)
    finally:
        _stop_workers(workers)
    return 0


def _wait_for_worker(
    worker: subprocess.Popen[bytes], ready_file: Path, timeout_s: float = 60.0
) -> None:
    """Until the compute worker consumes its queue (it writes ready_file): an API that accepts
    jobs before that makes the first one wait for the worker's start-up. After timeout_s the
    API opens anyway (jobs queue up); a worker that exited is an error."""
    deadline = time.monotonic() + timeout_s
    while not ready_file.exists() and time.monotonic() < deadline:
        if worker.poll() is not None:
            raise SystemExit(f"aligner: error: the compute worker exited ({worker.returncode})")
        time.sleep(0.02)


def _exit_on_signal(signum: int, _frame: object) -> None:
    raise SystemExit(128 + signum)


def _stop_workers(workers: list[subprocess.Popen[bytes]], grace_s: float = 20.0) -> None:
    """SIGTERM each worker's process group (warm shutdown), SIGKILL what is left after grace."""
    for proc in workers:
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGTERM)
    for proc in workers:
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout=grace_s)
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)  # the pool processes too
        proc.wait()


def _gateway_available() -> bool:
    try:
        return importlib.util.find_spec(GATEWAY_APP) is not None
    except ModuleNotFoundError:
        return False


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    serve = subparsers.add_parser("serve", help="run the API, the dashboard and a worker")
    serve.add_argument("--host", default="127.0.0.1")
    serve.add_argument("--port", type=int, default=8000)
    serve.add_argument("--concurrency", type=int, default=1, help="compute worker processes")
    _add_data_dir(serve)
    serve.set_defaults(handler=cmd_serve)

    migrate = subparsers.add_parser("migrate", help="upgrade the database schema to head")
    _add_data_dir(migrate)
    migrate.set_defaults(handler=cmd_migrate)

    worker = subparsers.add_parser("worker", help="run a compute worker (Celery)")
    worker.add_argument("--queues", default="compute")
    worker.add_argument("--concurrency", type=int, default=1)
    _add_data_dir(worker)
    worker.set_defaults(handler=cmd_worker)

    keys = subparsers.add_parser("keys", help="API keys")
    keys_sub = keys.add_subparsers(dest="keys_command", metavar="ACTION", required=True)
    create = keys_sub.add_parser("create", help="create a key and print it once")
    create.add_argument("--role", required=True, choices=("mes", "operator", "admin"))
    create.add_argument("--name", required=True)
    _add_data_dir(create)
    create.set_defaults(handler=cmd_keys_create)

    cells = subparsers.add_parser("cells", help="cell profiles")
    cells_sub = cells.add_subparsers(dest="cells_command", metavar="ACTION", required=True)
    add = cells_sub.add_parser("add", help="add or replace a cell profile (TOML file)")
    add.add_argument("name")
    add.add_argument("file")
    _add_data_dir(add)
    add.set_defaults(handler=cmd_cells_add)
    add_check(cells_sub)
