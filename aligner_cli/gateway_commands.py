"""`aligner gateway | controllers add|list|test | mock-controller`: the robot gateway's commands.

``--data-dir`` works as for the job service (``ALIGNER_DATA_DIR``; ``ALIGNER_DATABASE_URL``
switches to PostgreSQL). Only the standard library is imported here.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
from pathlib import Path

from aligner_cli.service_commands import apply_data_dir

EXIT_OK, EXIT_BAD_INPUT, EXIT_FAILED = 0, 2, 4


def _add_data_dir(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--data-dir", help="service state directory (default: $ALIGNER_DATA_DIR or ./data)"
    )


def _error(message: str, code: int = EXIT_BAD_INPUT) -> int:
    print(f"aligner: error: {message}", file=sys.stderr)
    return code


def _sessions():  # type: ignore[no-untyped-def]
    """The gateway's database sessions and the rules of where credentials may come from."""
    from aligner_cli.service_commands import migrate_to_head
    from services.common.controllers import CredentialRules
    from services.common.db import make_engine, make_session_factory
    from services.robot_gateway.settings import GatewaySettings

    settings = GatewaySettings()
    settings.ensure_dirs()
    migrate_to_head()
    return make_session_factory(make_engine(settings.db_url)), CredentialRules.of(settings)


def cmd_gateway(args: argparse.Namespace) -> int:
    apply_data_dir(args)
    from services.robot_gateway.main import worker_argv
    from services.robot_gateway.settings import GatewaySettings

    settings = GatewaySettings()
    settings.ensure_dirs()
    argv = worker_argv(args.concurrency or settings.concurrency)
    os.execv(argv[0], argv)
    return EXIT_OK  # not reached


def cmd_controllers_add(args: argparse.Namespace) -> int:
    apply_data_dir(args)
    from pydantic import ValidationError

    from services.common import controllers

    fields: dict[str, object] = {
        "name": args.name, "protocol": args.protocol, "host": args.host, "port": args.port,
        "rapid_task": args.task, "username_env": args.username_env,
        "password_env": args.password_env,
    }  # fmt: skip
    if args.remote_dir is not None:
        fields["remote_dir"] = args.remote_dir
    if args.load is not None:
        fields["load_after_upload"] = args.load
    if args.insecure_tls:
        fields["tls_verify"] = "insecure"
    if args.tls_fingerprint:
        fields["tls_fingerprint_sha256"] = args.tls_fingerprint
    try:
        spec = controllers.ControllerSpec(**fields)  # type: ignore[arg-type]
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in e['loc']) or 'controller'}: "
            + e["msg"].removeprefix("Value error, ")
            for e in exc.errors()
        )
        return _error(problems)
    sessions, rules = _sessions()
    with sessions() as session:
        try:
            row = controllers.add_controller(session, spec, rules)
        except controllers.ControllerError as exc:
            return _error(str(exc))
        print(
            f"added controller {row.name}: {row.protocol}://{row.host}:{row.port} "
            f"dir {row.remote_dir} task {row.rapid_task} load={row.load_after_upload} "
            f"tls={row.tls_verify}"
        )
    return EXIT_OK


def cmd_controllers_list(args: argparse.Namespace) -> int:
    apply_data_dir(args)
    from services.common import controllers

    sessions, _ = _sessions()
    with sessions() as session:
        rows = controllers.all_controllers(session)
        if args.json:
            print(json.dumps([_controller_json(row) for row in rows], indent=2, sort_keys=True))
            return EXIT_OK
        print(f"{'name':<20} {'protocol':<8} {'address':<28} {'remote dir':<20} task   load")
        for row in rows:
            address = f"{row.host}:{row.port}"
            print(
                f"{row.name:<20} {row.protocol:<8} {address:<28} {row.remote_dir:<20} "
                f"{row.rapid_task:<6} {'yes' if row.load_after_upload else 'no'}"
            )
    return EXIT_OK


def _controller_json(row: object) -> dict[str, object]:
    # The record as the API shows it: connection settings and credential names, no secret.
    names = ("name", "protocol", "host", "port", "remote_dir", "rapid_task", "load_after_upload",
             "tls_verify", "tls_fingerprint_sha256", "username_env", "password_env",
             "secrets_file")  # fmt: skip
    return {name: getattr(row, name) for name in names}


def cmd_controllers_test(args: argparse.Namespace) -> int:
    apply_data_dir(args)
    from services.common.controllers import ControllerError
    from services.robot_gateway import service

    sessions, rules = _sessions()
    with sessions() as session:
        try:
            check = service.check_controller(session, args.name, rules)
        except ControllerError as exc:
            return _error(str(exc))
    if not check.ok:
        return _error(f"controller {args.name}: {check.error_kind}: {check.error}", EXIT_FAILED)
    status = check.status
    print(f"controller {args.name}: reachable")
    if status is not None and status.controller_state:
        print(f"  controller state: {status.controller_state}")
    if status is not None and status.execution_state:
        print(f"  RAPID execution: {status.execution_state}")
    print(f"  remote directory: {len(check.entries)} entries")
    for entry in check.entries:
        size = "" if entry.is_dir or entry.size < 0 else str(entry.size)
        print(f"    {entry.name}{'/' if entry.is_dir else ''}  {size}")
    return EXIT_OK


def cmd_mock_controller(args: argparse.Namespace) -> int:
    import tempfile

    try:
        from mock_controller import MockController
        from mock_controller.run import start_servers
    except ModuleNotFoundError as exc:
        return _error(
            f"the mocked controller needs its optional dependencies ({exc.name} is missing): "
            "pip install -e '.[mock-controller]'"
        )

    wanted = [p.strip() for p in args.protocols.split(",") if p.strip()]
    unknown = sorted(set(wanted) - {"ftp", "sftp", "rws1", "rws2"})
    if unknown or not wanted:
        return _error(f"--protocols takes ftp,sftp,rws1,rws2; not {','.join(unknown) or '(none)'}")
    home = Path(args.home) if args.home else Path(tempfile.mkdtemp(prefix="mock-controller-"))
    password = os.environ.get(args.password_env, "robotics") if args.password_env else "robotics"
    controller = MockController(home, username=args.username, password=password)
    servers = start_servers(controller, wanted, host=args.host, base_port=args.base_port)
    print(f"mocked ABB controller, HOME in {controller.home} (user {args.username!r})")
    for line in servers.describe():
        print("  " + line)
    print("Ctrl-C (or SIGTERM) stops it.", flush=True)
    # SIGTERM (docker stop, a script's trap) closes the servers as Ctrl-C does; Ctrl-C works
    # even when a background shell started this with SIGINT ignored.
    signal.signal(signal.SIGTERM, lambda signum, _frame: sys.exit(128 + signum))
    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass
    finally:
        servers.stop()
    return EXIT_OK


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    gateway = subparsers.add_parser("gateway", help="run the robot gateway worker (upload queue)")
    _add_data_dir(gateway)
    gateway.add_argument("--concurrency", type=int, help="uploads in parallel (default 4)")
    gateway.set_defaults(handler=cmd_gateway)

    controllers = subparsers.add_parser("controllers", help="robot controllers (add, list, test)")
    sub = controllers.add_subparsers(dest="controllers_command", metavar="ACTION", required=True)

    add = sub.add_parser("add", help="register a controller")
    add.add_argument("name")
    add.add_argument("--protocol", required=True, choices=("ftp", "ftps", "sftp", "rws1", "rws2"))
    add.add_argument("--host", required=True)
    add.add_argument("--port", required=True, type=int)
    add.add_argument("--remote-dir", help="default: $home/trim (RWS), /HOME/trim (FTP, SFTP)")
    add.add_argument("--task", default="T_ROB1", help="RAPID task to load into (T_ROB1)")
    add.add_argument(
        "--load", action=argparse.BooleanOptionalAction, default=None,
        help="load the module after upload (default: yes for RWS, no for FTP/SFTP)",
    )  # fmt: skip
    add.add_argument("--username-env", metavar="VAR", help="env variable holding the user name")
    add.add_argument("--password-env", metavar="VAR", help="env variable holding the password")
    tls = add.add_mutually_exclusive_group()
    tls.add_argument(
        "--insecure-tls", action="store_true", help="accept any certificate or host key"
    )
    tls.add_argument(
        "--tls-fingerprint", metavar="SHA256",
        help="pin the certificate (RWS 2.0) or SSH host key (SFTP) by its SHA-256",
    )  # fmt: skip
    _add_data_dir(add)
    add.set_defaults(handler=cmd_controllers_add)

    listing = sub.add_parser("list", help="list the registered controllers")
    listing.add_argument("--json", action="store_true", help="print the records as JSON")
    _add_data_dir(listing)
    listing.set_defaults(handler=cmd_controllers_list)

    test = sub.add_parser("test", help="connect, list the remote directory, report the state")
    test.add_argument("name")
    _add_data_dir(test)
    test.set_defaults(handler=cmd_controllers_test)

    mock = subparsers.add_parser(
        "mock-controller", help="start a mocked ABB controller (FTP, SFTP, RWS 1.0, RWS 2.0)"
    )
    mock.add_argument("--protocols", default="ftp,rws1,rws2,sftp")
    mock.add_argument("--host", default="127.0.0.1")
    mock.add_argument(
        "--base-port", type=int, default=0,
        help="ftp=base, sftp=base+1, rws1=base+2, rws2=base+3 (default: free ports)",
    )  # fmt: skip
    mock.add_argument("--home", help="the controller's HOME directory (default: a temp dir)")
    mock.add_argument("--username", default="Default User")
    mock.add_argument(
        "--password-env", metavar="VAR", help="env variable with the password (default robotics)"
    )
    mock.set_defaults(handler=cmd_mock_controller)
