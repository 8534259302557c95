"""`aligner serve` as a person runs it: one command, a temporary --data-dir, no server to
install (SQLite + kombu's SQLAlchemy transport), a real Celery worker; submit a real scan over
HTTP and fetch the RAPID module."""

from __future__ import annotations

import contextlib
import os
import signal
import stat
import subprocess
import sys
from pathlib import Path

import httpx

from tests.support.chaos import processes_using
from tests.support.processes import REPO_ROOT, free_port, service_env, wait_for, write_case

ALIGNER = [sys.executable, "-m", "aligner_cli"]


def test_serve_embedded_from_post_to_the_module(dental_dir: Path, tmp_path: Path) -> None:
    data_dir = tmp_path / "data"
    model, curve = write_case(dental_dir / "iosseg_003_upper.ply", tmp_path / "case", seed=3)
    env = service_env(ALIGNER_SWEEP_INTERVAL_S="0.5")
    created = subprocess.run(
        [*ALIGNER, "keys", "create", "--role", "mes", "--name", "mes-1",
         "--data-dir", str(data_dir)],
        cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert created.returncode == 0, created.stderr
    key = created.stdout.strip()
    port = free_port()
    log = (tmp_path / "serve.log").open("wb")
    serve = subprocess.Popen(
        [*ALIGNER, "serve", "--port", str(port), "--data-dir", str(data_dir)],
        cwd=REPO_ROOT, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
    )  # fmt: skip
    base = f"http://127.0.0.1:{port}"
    try:
        with httpx.Client(base_url=base, headers={"X-API-Key": key}, timeout=30) as client:

            def ready() -> bool:
                try:
                    return client.get("/readyz").status_code == 200
                except httpx.HTTPError:
                    return False

            wait_for(ready, 90, "aligner serve to be ready", step=0.5)
            response = client.post(
                "/api/v1/jobs",
                data={"order_id": "ORD-EMB", "case_id": "iosseg_003", "arch": "upper",
                      "stage": "5"},
                files={"model": ("model.ply", model.read_bytes()),
                       "curve": ("curve.csv", curve.read_bytes())},
            )  # fmt: skip
            assert response.status_code == 202, response.text
            location = response.headers["location"]

            def finished() -> dict | None:  # type: ignore[type-arg]
                body = client.get(location).json()
                return body if body["state"] in ("done", "failed", "needs_review") else None

            final = wait_for(finished, 180, "the embedded job to finish", step=0.5)
            assert final["state"] in ("done", "needs_review"), final  # type: ignore[index]
            mod = next(a for a in final["artifacts"] if a["name"].endswith(".mod"))  # type: ignore[index]
            module = client.get(mod["url"])
            assert module.status_code == 200 and "ENDMODULE" in module.text
        # The state is the service user's only, whatever the caller's umask.
        for path, mode in (
            (data_dir, 0o700),
            (data_dir / "aligner.db", 0o600),
            (data_dir / "broker.db", 0o600),
            (data_dir / "secrets" / "session", 0o600),
            (data_dir / "artifacts", 0o700),
        ):
            assert stat.S_IMODE(path.stat().st_mode) == mode, path
        stored = [p for p in (data_dir / "artifacts").rglob("*") if p.is_file()]
        assert stored and all(stat.S_IMODE(p.stat().st_mode) & 0o077 == 0 for p in stored)
    finally:
        serve.send_signal(signal.SIGTERM)
        try:
            serve.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(serve.pid, signal.SIGKILL)
            serve.wait()
        log.close()
        leftovers = processes_using(data_dir)
        for pid in leftovers:  # never leave a worker behind, even when the check below fails
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
    # SIGTERM stops the service and every worker it started.
    assert leftovers == [], f"processes left running: {leftovers}"
