"""Metrics shared by the processes of a host: each real process writes its own files in the
multiprocess directory; one scrape adds them up, keeps what dead processes counted and drops
their live gauges."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from prometheus_client import generate_latest

from services.common import metrics
from services.common.settings import BaseServiceSettings
from tests.support.api import metric
from tests.support.processes import REPO_ROOT, free_port, service_env

# One stage observed, one upload attempt failed, one task "running"; then wait on stdin.
WORKER = """
import sys
from services.common import metrics
from services.common.settings import BaseServiceSettings
metrics.STAGE_DURATION.labels("registration").observe(float(sys.argv[1]))
metrics.UPLOAD_ATTEMPTS.labels("cell-1", "ftp").inc()
metrics.UPLOAD_FAILURES.labels("cell-1", "ftp", "auth").inc()
metrics.TASKS_RUNNING.labels("aligner.register_job").inc()
print("counted", flush=True)
sys.stdin.readline()
"""


def start_worker(directory: Path, seconds: float) -> subprocess.Popen[str]:
    env = service_env(PROMETHEUS_MULTIPROC_DIR=str(directory))
    proc = subprocess.Popen(
        [sys.executable, "-c", WORKER, str(seconds)],
        cwd=REPO_ROOT, env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    assert proc.stdout is not None and proc.stdout.readline().strip() == "counted"
    return proc


def scrape(directory: Path, monkeypatch: pytest.MonkeyPatch) -> str:
    monkeypatch.setenv(metrics.MULTIPROC_ENV, str(directory))
    return generate_latest(metrics.scrape_registry()).decode()


def test_a_scrape_adds_up_every_process_and_forgets_only_the_dead_ones_live_gauges(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    directory = tmp_path / "metrics"
    metrics.reset_multiprocess_dir(directory)
    first, second = start_worker(directory, 3.0), start_worker(directory, 40.0)
    try:
        assert first.pid != second.pid
        text = scrape(directory, monkeypatch)
        assert metric(text, "aligner_stage_duration_seconds_count", stage="registration") == 2
        assert metric(text, "aligner_stage_duration_seconds_sum", stage="registration") == 43.0
        assert metric(text, "aligner_stage_duration_seconds_bucket", le="5.0") == 1
        assert metric(text, "aligner_upload_attempts_total", controller="cell-1") == 2
        assert metric(text, "aligner_upload_failures_total", error_kind="auth") == 2
        assert metric(text, "aligner_tasks_running", task="aligner.register_job") == 2

        first.communicate("\n", timeout=30)  # the first process exits
        text = scrape(directory, monkeypatch)
        # What it counted stays (counters never go down); its running task does not.
        assert metric(text, "aligner_stage_duration_seconds_count", stage="registration") == 2
        assert metric(text, "aligner_upload_attempts_total", controller="cell-1") == 2
        assert metric(text, "aligner_tasks_running", task="aligner.register_job") == 1
        assert not list(directory.glob(f"gauge_live*_{first.pid}.db"))
    finally:
        for proc in (first, second):
            if proc.poll() is None:
                proc.communicate("\n", timeout=30)


def test_reset_removes_the_metric_files_only(tmp_path: Path) -> None:
    directory = tmp_path / "metrics"
    directory.mkdir()
    (directory / "counter_123.db").write_bytes(b"x")
    (directory / "README").write_text("kept")
    metrics.reset_multiprocess_dir(directory)
    assert [p.name for p in directory.iterdir()] == ["README"]
    metrics.reset_multiprocess_dir(tmp_path / "new" / "metrics")
    assert (tmp_path / "new" / "metrics").is_dir()


def test_without_the_directory_a_scrape_shows_this_process(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.delenv(metrics.MULTIPROC_ENV, raising=False)
    before = metric(
        generate_latest(metrics.scrape_registry()).decode(),
        "aligner_uploads_total",
        controller="cell-local",
    )
    metrics.UPLOADS.labels("cell-local", "sftp", "done").inc()
    text = generate_latest(metrics.scrape_registry()).decode()
    assert metric(text, "aligner_uploads_total", controller="cell-local") == before + 1


def test_the_worker_metrics_port_needs_the_shared_directory(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.delenv(metrics.MULTIPROC_ENV, raising=False)
    metrics.serve_metrics(BaseServiceSettings())  # no port: nothing to serve
    with pytest.raises(SystemExit):
        metrics.serve_metrics(BaseServiceSettings(metrics_port=free_port()))
