"""The boundaries the design depends on, checked on every run."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
ENGINE_DIR = REPO_ROOT / "aligner_engine"


def test_engine_imports_no_service_database_broker_or_web_code() -> None:
    # import-linter contract in pyproject.toml ([tool.importlinter]).
    lint_imports = Path(sys.executable).with_name("lint-imports")
    result = subprocess.run(
        [str(lint_imports), "--no-cache"], cwd=REPO_ROOT, capture_output=True, text=True
    )
    assert result.returncode == 0, result.stdout + result.stderr


def test_engine_reads_no_environment_variables() -> None:
    pattern = re.compile(r"\bos\.environ\b|\bgetenv\s*\(")
    offenders = [
        f"{path.relative_to(REPO_ROOT)}:{number}"
        for path in ENGINE_DIR.rglob("*.py")
        for number, line in enumerate(path.read_text().splitlines(), start=1)
        if pattern.search(line)
    ]
    assert offenders == []


def test_no_shared_folder_at_repo_root() -> None:
    # ../shared is the team's; the repository must never carry a copy of it.
    assert not (REPO_ROOT / "shared").exists()


def test_layout_of_the_design() -> None:
    for name in (
        "aligner_engine",
        "services/api",
        "services/worker",
        "services/robot_gateway",
        "migrations",
        "tests",
        "docker-compose.yml",
        "pyproject.toml",
        "README.md",
    ):
        assert (REPO_ROOT / name).exists(), name
