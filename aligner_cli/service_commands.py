"""`aligner serve | keys create | keys rotate-webhook-secret | migrate | worker | cells add`:
the job service's commands.

Every command that touches the service's state takes ``--data-dir DIR`` (environment
``ALIGNER_DATA_DIR``, default ``./data``); ``ALIGNER_DATABASE_URL`` and ``ALIGNER_BROKER_URL``
switch from the embedded SQLite files to PostgreSQL and Redis. Only the standard library is
imported here; the service code is imported inside the handlers.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

from aligner_cli.cells_command import add_check

WORKER_APP = "services.worker.main"
T = TypeVar("T")


def _add_data_dir(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--data-dir",
        help="service state directory (default: $ALIGNER_DATA_DIR or ./data)",
    )


def apply_data_dir(args: argparse.Namespace) -> None:
    # What the service writes (database, broker, secrets, artifacts, the workers' files) is
    # its user's only; the workers inherit the mask.
    os.umask(0o077)
    # Through the environment so worker subprocesses share the same database and broker.
    if getattr(args, "data_dir", None):
        os.environ["ALIGNER_DATA_DIR"] = str(Path(args.data_dir).expanduser().resolve())


def _fail(message: str) -> int:
    print(f"aligner: error: {message}", file=sys.stderr)
    return 2


def migrate_to_head() -> None:
    """Upgrade the configured database to the newest schema (Alembic)."""
    from services.common.db import upgrade_to_head

    upgrade_to_head()


def cmd_migrate(args: argparse.Namespace) -> int:
    apply_data_dir(args)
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
    from services.common import keys

    def create(session: Any, settings: Any) -> tuple[Any, str, str]:
        secret = keys.new_webhook_secret()
        row, key = keys.create_key(
            session,
            name=args.name,
            role=args.role,
            sealed_webhook_secret=settings.webhook_secret_box.seal(secret),
        )
        return row, key, secret

    done = _with_keys_db(args, create)
    if isinstance(done, int):
        return done
    row, key, secret = done
    if args.json:
        print(json.dumps({"id": row.id, "name": row.name, "role": row.role, "key": key,
                          "webhook_secret": secret}))  # fmt: skip
        return 0
    print(key)
    print(f"created {row.role} key {row.id} ({row.name}); it is shown only once", file=sys.stderr)
    print(f"its webhook signing secret (shown only once): {secret}", file=sys.stderr)
    return 0


def cmd_keys_rotate_webhook_secret(args: argparse.Namespace) -> int:
    from services.common import keys

    def rotate(session: Any, settings: Any) -> tuple[Any, str]:
        if args.finish:
            return keys.finish_webhook_rotation(session, args.key_id), ""
        return keys.rotate_webhook_secret(session, args.key_id, settings.webhook_secret_box)

    done = _with_keys_db(args, rotate)
    if isinstance(done, int):
        return done
    row, secret = done
    if args.finish:
        print(f"key {row.id}: webhooks are signed with the new secret only", file=sys.stderr)
    elif args.json:
        print(json.dumps({"id": row.id, "webhook_secret": secret}))
    else:
        print(secret)
        print(f"key {row.id}: new webhook secret (shown only once); webhooks carry signatures "
              "with both secrets until `--finish`", file=sys.stderr)  # fmt: skip
    return 0


def _with_keys_db(args: argparse.Namespace, action: Callable[[Any, Any], T]) -> T | int:
    """``action(session, settings)`` on the migrated database; a key error exits 2."""
    apply_data_dir(args)
    from services.common import keys
    from services.common.db import make_engine, make_session_factory
    from services.common.settings import BaseServiceSettings

    settings = BaseServiceSettings()
    settings.ensure_dirs()
    migrate_to_head()
    engine = make_engine(settings.db_url)
    try:
        with make_session_factory(engine)() as session:
            return action(session, settings)
    except keys.KeyRequestError as exc:
        return _fail(str(exc))
    finally:
        engine.dispose()


def cmd_cells_add(args: argparse.Namespace) -> int:
    apply_data_dir(args)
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
    apply_data_dir(args)
    os.environ["ALIGNER_QUEUES"] = args.queues
    cmd = worker_command(args.queues, args.concurrency)
    os.execv(cmd[0], cmd)
    return 0  # not reached


def cmd_serve(args: argparse.Namespace) -> int:
    """API + dashboard + a compute worker + a gateway worker, the workers supervised."""
    apply_data_dir(args)
    from pydantic import ValidationError

    from services.api.settings import ApiSettings
    from services.common.logs import configure_logging

    try:
        settings = ApiSettings(host=args.host, port=args.port)
    except ValidationError as exc:
        return _fail("; ".join(e["msg"].removeprefix("Value error, ") for e in exc.errors()))
    configure_logging(settings)
    metrics_dir = _share_metrics(settings.data_dir)
    import uvicorn

    from aligner_cli.supervisor import Child, Supervisor
    from services.api.app import create_app
    from services.common.metrics import reset_multiprocess_dir
    from services.jobs.messages import COMPUTE_QUEUE, UPLOAD_QUEUE
    from services.robot_gateway.main import worker_argv

    settings.ensure_dirs()
    reset_multiprocess_dir(metrics_dir)
    migrate_to_head()
    ready_file = settings.data_dir / "compute-worker.ready"
    ready_file.unlink(missing_ok=True)
    children = [
        Child(
            "compute worker",
            worker_command(COMPUTE_QUEUE, args.concurrency),
            {**os.environ, "ALIGNER_QUEUES": COMPUTE_QUEUE, "ALIGNER_READY_FILE": str(ready_file)},
            (COMPUTE_QUEUE,),
            watch_progress=True,
        ),
        Child("gateway worker", worker_argv(1), os.environ.copy(), (UPLOAD_QUEUE,)),
    ]
    supervisor = Supervisor(
        children,
        backoff_s=settings.supervisor_backoff_s,
        backoff_max_s=settings.supervisor_backoff_max_s,
        stall_after_s=settings.stall_after_s,
        stalled=_stall_probe(settings),
        on_exit=lambda child: _give_back_messages(settings, child.queues),
    )
    # uvicorn re-raises SIGTERM after its graceful shutdown; turn it into SystemExit so the
    # workers below are always stopped.
    signal.signal(signal.SIGTERM, _exit_on_signal)
    try:
        supervisor.start()
        _wait_for_worker(ready_file)
        print(
            f"aligner service on http://{settings.host}:{settings.port} "
            f"(data in {settings.data_dir}); OpenAPI at /docs",
            file=sys.stderr,
        )
        # log_config=None: uvicorn's lines go through this process's logging set-up.
        uvicorn.run(create_app(settings), host=settings.host, port=settings.port, log_config=None)
    finally:
        supervisor.stop()
    return 0


def _share_metrics(data_dir: Path) -> Path:
    """Every process of this service writes its metrics under one directory, so the API's
    /metrics shows the workers' too: ``$PROMETHEUS_MULTIPROC_DIR`` if set, else
    ``<data dir>/metrics``. Set before anything imports prometheus_client (it reads the
    variable once); the workers inherit it."""
    if "prometheus_client" in sys.modules:
        raise RuntimeError("prometheus_client was imported before its directory was chosen")
    path = os.environ.setdefault("PROMETHEUS_MULTIPROC_DIR", str(data_dir / "metrics"))
    return Path(path)


def _wait_for_worker(ready_file: Path, timeout_s: float = 60.0) -> None:
    """Until the compute worker consumes its queue (it writes ready_file): an API that accepts
    jobs before that makes the first one wait for the worker's start-up. After timeout_s the
    API opens anyway (jobs queue up; the supervisor restarts a worker that died)."""
    deadline = time.monotonic() + timeout_s
    while not ready_file.exists() and time.monotonic() < deadline:
        time.sleep(0.02)


def _stall_probe(settings: object) -> Callable[[], bool]:
    """True while jobs have waited ``stall_after_s`` for a compute worker and none runs."""
    import datetime as dt

    from services.api.settings import ApiSettings
    from services.common.db import make_engine, make_session_factory
    from services.common.models import utcnow
    from services.jobs import repository

    assert isinstance(settings, ApiSettings)
    sessions = make_session_factory(make_engine(settings.db_url))

    def stalled() -> bool:
        now = utcnow()
        with sessions() as session:
            return repository.idle_with_backlog(
                session, now=now, waiting_since=now - dt.timedelta(seconds=settings.stall_after_s)
            )

    return stalled


def _give_back_messages(settings: object, queues: tuple[str, ...]) -> None:
    from services.common.celery_app import restore_unacked
    from services.common.settings import BaseServiceSettings

    assert isinstance(settings, BaseServiceSettings)
    restored = restore_unacked(settings, queues)
    if restored:
        logging.getLogger("aligner.supervisor").warning(
            "%d message(s) the dead worker held are handed out again", restored
        )


def _exit_on_signal(signum: int, _frame: object) -> None:
    raise SystemExit(128 + signum)


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    serve = subparsers.add_parser(
        "serve", help="run the API, the dashboard and the workers (supervised)"
    )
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
    create.add_argument("--json", action="store_true", help="print key and webhook secret")
    _add_data_dir(create)
    create.set_defaults(handler=cmd_keys_create)
    rotate = keys_sub.add_parser(
        "rotate-webhook-secret",
        help="give a key a new webhook secret (printed once); both sign until --finish",
    )
    rotate.add_argument("key_id", help="the key's public id (alk_<id>_...)")
    rotate.add_argument(
        "--finish", action="store_true", help="end the rotation: only the new secret signs"
    )
    rotate.add_argument("--json", action="store_true")
    _add_data_dir(rotate)
    rotate.set_defaults(handler=cmd_keys_rotate_webhook_secret)

    cells = subparsers.add_parser("cells", help="cell profiles")
    cells_sub = cells.add_subparsers(dest="cells_command", metavar="ACTION", required=True)
    add = cells_sub.add_parser("add", help="add or replace a cell profile (TOML file)")
    add.add_argument("name")
    add.add_argument("file")
    _add_data_dir(add)
    add.set_defaults(handler=cmd_cells_add)
    add_check(cells_sub)
