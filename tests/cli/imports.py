"""Which of some modules a CLI command imports, run in a fresh interpreter."""

from __future__ import annotations

import json
import subprocess
import sys

from tests.conftest import REPO_ROOT


def exit_code_and_imported(argv: list[str], modules: tuple[str, ...]) -> tuple[int, list[str]]:
    """Run ``aligner *argv`` in a new process: its exit code and which of ``modules`` it
    imported."""
    code = (
        "import json, sys; from aligner_cli.main import main; "
        f"code = main({argv!r}); "
        f"print(json.dumps([code, sorted(x for x in {modules!r} if x in sys.modules)]))"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO_ROOT, capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    exit_code, imported = json.loads(proc.stdout.strip().splitlines()[-1])
    return int(exit_code), list(imported)
