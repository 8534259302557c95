"""Entry point of the `aligner` console script.

Each command group lives in its own module with a ``register(subparsers)`` function. Those
modules import only the standard library at module level, so ``aligner --help`` and every
command start fast; heavy imports happen inside the command that needs them.

Results go to standard output, log lines to standard error: warnings and errors only unless
``-v`` (INFO) or ``-vv`` (DEBUG); ``ALIGNER_LOG_FORMAT=json`` for JSON lines. The service
commands (``serve``, ``worker``, ``gateway``) log as their services do (``ALIGNER_LOG_LEVEL``).
"""

from __future__ import annotations

import argparse
import gc
import importlib
import logging
import os
import sys
from collections.abc import Sequence
from typing import Any, NoReturn

from services.common.threads import use_one_openmp_thread

# Exit codes shared by all commands.
EXIT_OK = 0
EXIT_ERROR = 1
EXIT_BAD_INPUT = 2
EXIT_NEEDS_REVIEW = 3
EXIT_FAILED = 4
# A registration's status as the exit code of `aligner register` and `aligner process`.
EXIT_BY_STATUS = {"ok": EXIT_OK, "needs_review": EXIT_NEEDS_REVIEW, "failed": EXIT_FAILED}

COMMAND_MODULES = (
    "aligner_cli.cases_commands",  # aligner cases make
    "aligner_cli.register_command",  # aligner register
    "aligner_cli.process_command",  # aligner process
    "aligner_cli.service_commands",  # aligner serve | keys | migrate
    "aligner_cli.gateway_commands",  # aligner gateway | controllers | mock-controller
    "aligner_cli.jobs_command",  # aligner jobs submit | list | show | wait | fetch | actions
)
DISTRIBUTION = "aligner-cam"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="aligner",
        description="CAM service for clear-aligner trimming.",
    )
    parser.add_argument(
        "-v",
        "--verbose",
        action="count",
        default=0,
        help="log more to stderr: -v progress (INFO), -vv debugging (DEBUG)",
    )
    parser.add_argument("--version", action=_VersionAction)
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module_name in COMMAND_MODULES:
        importlib.import_module(module_name).register(subparsers)
    return parser


class _FirstRecordHandler(logging.Handler):
    """Stands in for the log pipeline until the first record reaches it; then sets the
    pipeline up (services.common.logs) and hands it that record. Setting it up costs more than
    a whole ``aligner register`` run: a command that logs nothing (the usual case at the
    default level) never pays for it, one that logs gets the same lines as before."""

    def __init__(self, level: str) -> None:
        super().__init__()
        self.set_name("aligner")  # the pipeline's own handler replaces it by this name
        self._level = level

    def emit(self, record: logging.LogRecord) -> None:
        from services.common.logs import configure_logging
        from services.common.settings import LogSettings

        configure_logging(LogSettings(), level=self._level)
        for handler in logging.getLogger().handlers:
            if handler is not self and handler.get_name() == "aligner":
                handler.handle(record)


def configure_cli_logging(verbose: int) -> None:
    level = ("WARNING", "INFO", "DEBUG")[min(verbose, 2)]
    root = logging.getLogger()
    for old in [h for h in root.handlers if h.get_name() == "aligner"]:
        root.removeHandler(old)
    root.addHandler(_FirstRecordHandler(level))
    root.setLevel(level)
    logging.captureWarnings(True)  # as the pipeline does: a warning is a record too


class _VersionAction(argparse.Action):
    """``--version``: the installed distribution's version, looked up only when asked for
    (importlib.metadata costs every other command tens of milliseconds)."""

    def __init__(self, option_strings: Sequence[str], dest: str, **kwargs: Any) -> None:
        kwargs.setdefault("help", "show the version and exit")
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, **kwargs)

    def __call__(self, parser: argparse.ArgumentParser, *_: Any) -> None:
        print(f"{parser.prog} {_version()}")  # standard output, as argparse's own action
        parser.exit()


def _version() -> str:
    import importlib.metadata

    try:
        return importlib.metadata.version(DISTRIBUTION)
    except importlib.metadata.PackageNotFoundError:  # a source tree that was never installed
        return "(not installed)"


def main(argv: Sequence[str] | None = None, *, leave_at_once: bool = False) -> int:
    """Run one command and return its exit code. With ``leave_at_once`` (the console script
    and ``python -m aligner_cli``), a command that runs one job start to end (its parser sets
    ``one_job``) runs without the cyclic garbage collector and leaves without tearing the
    interpreter down; see `_leave`."""
    use_one_openmp_thread()
    parser = build_parser()
    args = parser.parse_args(argv)
    configure_cli_logging(args.verbose)
    one_job = leave_at_once and getattr(args, "one_job", False)
    if one_job:
        # One job's objects are arrays and records that reference counting frees; the
        # collector's passes over every imported module's objects cost 3-4 % of the run.
        gc.disable()
    try:
        code = int(args.handler(args))
    except KeyboardInterrupt:
        code = 130
    if one_job:
        _leave(code)
    return code


def run() -> NoReturn:
    """The console script's entry point."""
    sys.exit(main(leave_at_once=True))


def _leave(code: int) -> NoReturn:
    """Exit at once: the interpreter's teardown (clearing numpy's, scipy's and the engine's
    modules, a last collection) takes 50-60 ms, a tenth of an `aligner process` run, and
    frees nothing the operating system would not. The command has closed its files; the log
    handlers and the standard streams are flushed here, which is all a normal exit would
    still write."""
    logging.shutdown()
    try:
        sys.stdout.flush()
        sys.stderr.flush()
    except OSError:  # e.g. the reader of a pipe has gone: what was not written is lost anyway
        code = code or EXIT_ERROR
    os._exit(code)


if __name__ == "__main__":
    run()
