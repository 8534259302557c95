"""`aligner controllers add|list|test` and `aligner mock-controller`, as a cell is set up by
script: the real console script in a subprocess, an embedded data dir, the mocked controller."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.services.robot_gateway.conftest import PASSWORD, USERNAME, Rig, start_rig
from tests.support.processes import interruptible


def aligner(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "aligner_cli", *args],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, **(env or {})},
    )


@pytest.fixture
def rws2(tmp_path: Path) -> Iterator[Rig]:
    rig = start_rig("rws2", tmp_path / "controller")
    yield rig
    rig.server.stop()  # type: ignore[attr-defined]


def test_add_list_test_a_pinned_rws2_controller(tmp_path: Path, rws2: Rig) -> None:
    data = str(tmp_path / "data")
    env = {"ALIGNER_ROBOT_CELL_USER": USERNAME, "ALIGNER_ROBOT_CELL_PASSWORD": PASSWORD}
    fingerprint = rws2.endpoint.tls.fingerprint_sha256 or ""
    added = aligner(
        "controllers", "add", "cell-a", "--protocol", "rws2", "--host", rws2.endpoint.host,
        "--port", str(rws2.endpoint.port), "--remote-dir", "$home/trim", "--task", "T_ROB1",
        "--load", "--username-env", "ALIGNER_ROBOT_CELL_USER",
        "--password-env", "ALIGNER_ROBOT_CELL_PASSWORD",
        "--tls-fingerprint", fingerprint, "--data-dir", data, env=env,
    )  # fmt: skip
    assert added.returncode == 0, added.stderr
    assert "tls=pinned" in added.stdout
    listed = aligner("controllers", "list", "--data-dir", data)
    assert listed.returncode == 0 and re.search(r"cell-a\s+rws2", listed.stdout)
    as_json = aligner("controllers", "list", "--json", "--data-dir", data)
    assert as_json.returncode == 0, as_json.stderr
    [record] = json.loads(as_json.stdout)
    assert (record["name"], record["protocol"], record["port"]) == (
        "cell-a", "rws2", rws2.endpoint.port,
    )  # fmt: skip
    assert (record["tls_fingerprint_sha256"], record["password_env"]) == (
        fingerprint, "ALIGNER_ROBOT_CELL_PASSWORD",
    )  # fmt: skip
    rws2.controller.home.joinpath("trim").mkdir()
    rws2.controller.home.joinpath("trim", "OLD.mod").write_text("MODULE OLD\nENDMODULE\n")
    tested = aligner("controllers", "test", "cell-a", "--data-dir", data, env=env)
    assert tested.returncode == 0, tested.stderr
    assert "RAPID execution: stopped" in tested.stdout and "OLD.mod" in tested.stdout
    for output in (added, listed, tested):
        assert PASSWORD not in output.stdout + output.stderr


def test_bad_flags_are_one_line_errors_and_nothing_is_added(tmp_path: Path) -> None:
    data = str(tmp_path / "data")
    base = ["controllers", "add", "c1", "--host", "10.0.0.2", "--data-dir", data]
    cases = [
        ([*base, "--protocol", "ftp", "--port", "21", "--load"], "cannot load"),
        (
            [*base, "--protocol", "rws1", "--port", "80", "--remote-dir", "$home/../x"],
            "bad segment",
        ),
        ([*base, "--protocol", "rws1", "--port", "80", "--task", "1TASK"], "RAPID identifier"),
        ([*base, "--protocol", "rws2", "--port", "443", "--tls-fingerprint", "zz"], "64 hex"),
        ([*base, "--protocol", "rws1", "--port", "99999"], "port"),
        (
            [*base, "--protocol", "rws1", "--port", "80", "--password-env", "HOME"],
            "credential variables must start with 'ALIGNER_ROBOT_'",
        ),
    ]
    for args, message in cases:
        result = aligner(*args)
        assert result.returncode == 2, (args, result.stderr)
        assert message in result.stderr and "Traceback" not in result.stderr
        assert len(result.stderr.strip().splitlines()) == 1
    both = aligner(*base, "--protocol", "rws2", "--port", "443", "--insecure-tls",
                   "--tls-fingerprint", "ab" * 32)  # fmt: skip
    assert both.returncode == 2 and "not allowed with" in both.stderr
    assert "c1" not in aligner("controllers", "list", "--data-dir", data).stdout
    unknown = aligner("controllers", "test", "nope", "--data-dir", data)
    assert unknown.returncode == 2 and "no controller named 'nope'" in unknown.stderr


def test_controller_test_reports_an_unreachable_controller(tmp_path: Path) -> None:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    data = str(tmp_path / "data")
    assert aligner("controllers", "add", "gone", "--protocol", "ftp", "--host", "127.0.0.1",
                   "--port", str(port), "--data-dir", data).returncode == 0  # fmt: skip
    result = aligner("controllers", "test", "gone", "--data-dir", data)
    assert result.returncode == 4 and "unreachable" in result.stderr


def test_mock_controller_command_serves_all_four_protocols(tmp_path: Path) -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "aligner_cli", "mock-controller", "--protocols",
         "ftp,rws1,rws2,sftp", "--home", str(tmp_path / "home")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=interruptible,
    )  # fmt: skip
    try:
        lines: list[str] = []
        deadline = time.monotonic() + 60
        while not any("Ctrl-C" in line for line in lines) and time.monotonic() < deadline:
            assert proc.stdout is not None
            lines.append(proc.stdout.readline())
        text = "".join(lines)
        ports = dict(re.findall(r"^\s+(ftp|sftp|rws1|rws2)\s+\S+://127\.0\.0\.1:(\d+)", text, re.M))
        assert set(ports) == {"ftp", "sftp", "rws1", "rws2"}, text
        import httpx

        answer = httpx.get(f"http://127.0.0.1:{ports['rws1']}/rw/rapid/execution")
        assert answer.status_code == 401 and "Digest" in answer.headers["WWW-Authenticate"]
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()  # never leave it running; the check below fails
            proc.wait()
    assert proc.returncode == 0
