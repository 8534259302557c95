"""`aligner serve` as a person runs it: one command, a temporary --data-dir, no server to
install (SQLite + kombu's SQLAlchemy transport), a real Celery worker; submit a real scan over
HTTP and fetch the RAPID module."""

from __future__ import annotations

import stat
from pathlib import Path

import httpx

from tests.support.processes import Service, service_env, wait_for, write_case


def test_serve_embedded_from_post_to_the_module(dental_dir: Path, tmp_path: Path) -> None:
    data_dir = tmp_path / "data"
    model, curve = write_case(dental_dir / "iosseg_003_upper.ply", tmp_path / "case", seed=3)
    service = Service(
        data_dir=data_dir,
        log_path=tmp_path / "serve.log",
        env=service_env(ALIGNER_SWEEP_INTERVAL_S="0.5"),
    )
    key = service.create_key("mes", "mes-1")
    service.start()
    try:
        with httpx.Client(
            base_url=service.base_url, headers={"X-API-Key": key}, timeout=30
        ) as client:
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
        service.stop()  # never leaves a worker behind, even when a check above fails
    # SIGTERM stops the service and every worker it started.
    assert service.leftovers == [], f"processes left running: {service.leftovers}"
