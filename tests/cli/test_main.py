"""The CLI's log lines: standard error only (standard output holds the results), warnings and
errors by default, progress with -v, JSON with ALIGNER_LOG_FORMAT=json."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from aligner_cli.main import EXIT_BAD_INPUT
from tests.support.processes import REPO_ROOT, service_env


def aligner(*argv: str, **env: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "aligner_cli", *argv],
        cwd=REPO_ROOT, env=service_env(**env), capture_output=True, text=True, timeout=120,
    )  # fmt: skip


def test_the_cli_is_quiet_by_default_and_logs_to_stderr_with_v(tmp_path: Path) -> None:
    quiet = aligner("migrate", "--data-dir", str(tmp_path / "a"))
    assert quiet.returncode == 0, quiet.stderr
    assert quiet.stdout.startswith("database at head: sqlite:///") and quiet.stderr == ""

    verbose = aligner("-v", "migrate", "--data-dir", str(tmp_path / "b"))
    assert verbose.returncode == 0, verbose.stderr
    assert verbose.stdout.startswith("database at head: ")
    assert "[info" in verbose.stderr and "alembic.runtime.migration" in verbose.stderr

    as_json = aligner("-v", "migrate", "--data-dir", str(tmp_path / "c"), ALIGNER_LOG_FORMAT="json")
    lines = [json.loads(line) for line in as_json.stderr.splitlines()]
    assert lines and all(line["level"] == "info" and "timestamp" in line for line in lines)
    assert as_json.stdout.startswith("database at head: ")


def test_a_command_that_logs_nothing_never_loads_the_log_pipeline() -> None:
    """Setting up structlog and the settings classes costs more than a whole registration: a
    command pays for it only when a record is logged (above, the same lines when one is)."""
    probe = (
        "import logging, sys\n"
        "from aligner_cli.main import configure_cli_logging\n"
        "configure_cli_logging(0)\n"
        "logging.getLogger('aligner_engine.x').info('below the level: not a record')\n"
        "print(sorted(m for m in ('structlog', 'services.common.settings') if m in sys.modules))\n"
        "logging.getLogger('aligner_engine.x').warning('one record')\n"
        "print(sorted(m for m in ('structlog', 'services.common.settings') if m in sys.modules))\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", probe], cwd=REPO_ROOT, env=service_env(), capture_output=True,
        text=True, timeout=60,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert done.stdout.splitlines() == ["[]", "['services.common.settings', 'structlog']"]
    assert "one record" in done.stderr and "below the level" not in done.stderr


def test_version_is_printed_on_standard_output() -> None:
    done = aligner("--version")
    assert done.returncode == 0 and done.stderr == ""
    assert done.stdout.startswith("aligner ") and len(done.stdout.split()) == 2


def test_commands_run_one_openmp_thread_unless_told_otherwise() -> None:
    probe = (
        "import os; from aligner_cli.main import main\n"
        "try:\n    main(['register', '--help'])\nexcept SystemExit:\n    pass\n"
        "print(os.environ['OMP_NUM_THREADS'])\n"
    )
    unset = {k: v for k, v in service_env().items() if k != "OMP_NUM_THREADS"}
    for env, expected in ((unset, "1"), (service_env(OMP_NUM_THREADS="2"), "2")):
        done = subprocess.run(
            [sys.executable, "-c", probe], cwd=REPO_ROOT, env=env, capture_output=True,
            text=True, timeout=60,
        )  # fmt: skip
        assert done.returncode == 0, done.stderr
        assert done.stdout.splitlines()[-1] == expected


def test_only_a_one_job_command_leaves_without_returning(tmp_path: Path) -> None:
    """A service command (here `migrate`) returns and exits as Python does; `register`, one
    job, exits from inside main with its status (nothing after main runs)."""
    probe = (
        "import sys; from aligner_cli.main import main\n"
        "code = main(sys.argv[1:], leave_at_once=True)\n"
        "print('returned', code)\n"
    )
    migrate = ["migrate", "--data-dir", str(tmp_path / "data")]
    register = ["register", str(tmp_path / "missing.ply"), str(tmp_path / "missing.csv")]
    runs = []
    for argv in (migrate, register):
        runs.append(
            subprocess.run(
                [sys.executable, "-c", probe, *argv],
                cwd=REPO_ROOT,
                env=service_env(),
                capture_output=True,
                text=True,
                timeout=60,
            )
        )
    assert runs[0].returncode == 0 and runs[0].stdout.endswith("returned 0\n"), runs[0].stderr
    assert runs[1].returncode == EXIT_BAD_INPUT and "returned" not in runs[1].stdout
    assert "missing.ply" in runs[1].stderr
