"""The service half of `make demo` (scripts/demo_service.sh) on a real case: it prints the job's
state, where the module landed on the mocked controller, the dashboard and a key that signs in;
and it stops everything it started, at the end and when interrupted."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from services.common import keys
from services.common.db import make_engine, make_session_factory
from tests.support.processes import (
    REPO_ROOT,
    interruptible,
    port_open,
    processes_using,
    service_env,
    wait_for,
    write_case,
)

SCRIPT = REPO_ROOT / "scripts" / "demo_service.sh"


@pytest.fixture(scope="module")
def case(dental_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    # The case `make demo` makes: the first scan, seed 7.
    return write_case(dental_dir / "iosseg_001_upper.ply", tmp_path_factory.mktemp("case"))


def demo(case: tuple[Path, Path], out: Path) -> subprocess.Popen[str]:
    env = service_env(BIN=str(Path(sys.executable).parent))
    return subprocess.Popen(
        [str(SCRIPT), str(case[0]), str(case[1]), str(out)],
        env=env, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True, start_new_session=True, preexec_fn=interruptible,
    )  # fmt: skip


def started_here(out: Path) -> list[int]:
    """Live processes of the demo: the service's (by data dir) and the mocked controller's."""
    mine = set(processes_using(out / "data"))
    for proc in Path("/proc").iterdir():
        try:
            if proc.name.isdigit() and str(out).encode() in (proc / "cmdline").read_bytes():
                mine.add(int(proc.name))
        except OSError:
            continue
    return sorted(mine)


def test_the_demo_runs_a_job_to_the_controller_and_stops_cleanly(
    case: tuple[Path, Path], tmp_path: Path
) -> None:
    out = tmp_path / "service"
    proc = demo(case, out)
    stdout, stderr = proc.communicate(timeout=600)
    assert proc.returncode == 0, stdout + stderr
    lines = stdout.splitlines()
    service = re.fullmatch(
        r"demo: service on (http://127\.0\.0\.1:(\d+)), mocked ABB controller demo-cell on "
        r"ftp://127\.0\.0\.1:(\d+)",
        lines[0],
    )
    assert service, stdout
    url, api_port, ftp_port = service.group(1), int(service.group(2)), int(service.group(3))
    job_id = re.fullmatch(r"demo: job (\w+) is done", lines[1]).group(1)  # type: ignore[union-attr]
    landed = re.fullmatch(
        rf"demo: module on controller demo-cell at (/trim/TRIM_{job_id}\.mod) "
        r"\(the mocked controller's disk: (.+)\)",
        lines[2],
    )
    assert landed, stdout
    module = Path(landed.group(2))
    assert module == out / "controller" / "trim" / f"TRIM_{job_id}.mod"
    text = module.read_text()
    assert text.startswith(f"MODULE TRIM_{job_id}\n") and text.rstrip().endswith("ENDMODULE")
    assert "order DEMO-ORDER-1" in text
    dashboard = re.fullmatch(
        rf"demo: dashboard {re.escape(url)}/dashboard/jobs/{job_id} "
        r"\(sign in with the operator key (alk_\S+)\)",
        lines[3],
    )
    assert dashboard, stdout
    engine = make_engine(f"sqlite:///{out / 'data' / 'aligner.db'}")
    with make_session_factory(engine)() as session:
        key = keys.authenticate(session, dashboard.group(1))
        assert key is not None and (key.role, key.name) == ("operator", "demo-operator")
    engine.dispose()
    assert lines[4].startswith("demo: service and mocked controller stopped") and len(lines) == 5
    # The progress of the job on stderr, and nothing left behind.
    assert f"job {job_id}: done" in stderr
    assert started_here(out) == []
    assert not port_open("127.0.0.1", api_port) and not port_open("127.0.0.1", ftp_port)


def test_ctrl_c_stops_everything_the_demo_started(case: tuple[Path, Path], tmp_path: Path) -> None:
    out = tmp_path / "service"
    proc = demo(case, out)
    assert proc.stdout is not None
    first = proc.stdout.readline()
    assert first.startswith("demo: service on "), first + proc.communicate(timeout=60)[1]
    os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C in the terminal sends
    stdout, _ = proc.communicate(timeout=120)
    assert proc.returncode == 130
    assert stdout.splitlines()[-1].startswith("demo: service and mocked controller stopped")
    wait_for(lambda: started_here(out) == [], 10, "the demo's processes to end")
