"""End to end: a job submitted to the API with a real scan ends with its module on the mocked
controller, over each of the four protocols, loaded into T_ROB1 for RWS, and the upload in the
job's record. Real PostgreSQL, real Redis broker, a real compute worker and a real gateway
worker (separate processes); only the ABB controllers are mocked (in this process).
"""

from __future__ import annotations

import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from services.api.app import create_app
from services.api.settings import ApiSettings
from services.common import keys
from services.common.db import make_engine, make_session_factory
from tests.conftest import REPO_ROOT, scan_paths
from tests.services.robot_gateway.conftest import PASSWORD, USERNAME, Rig, start_rig
from tests.support.processes import (
    WorkerProcess,
    service_env,
    terminate,
    wait_for,
    write_case,
)

PROTOCOLS = ("ftp", "sftp", "rws1", "rws2")


@pytest.fixture
def rigs(tmp_path: Path) -> Iterator[dict[str, Rig]]:
    started = {p: start_rig(p, tmp_path / f"controller-{p}") for p in PROTOCOLS}
    yield started
    for rig in started.values():
        rig.server.stop()  # type: ignore[attr-defined]


def test_jobs_end_on_the_mocked_controllers_over_all_four_protocols(
    postgres_db: str,
    redis_db: str,
    rigs: dict[str, Rig],
    dental_dir: Path,
    tmp_path: Path,
) -> None:
    data_dir = tmp_path / "data"
    env = service_env(
        ALIGNER_DATABASE_URL=postgres_db, ALIGNER_BROKER_URL=redis_db,
        ALIGNER_DATA_DIR=str(data_dir), ALIGNER_QUEUES="compute",
        ALIGNER_UPLOAD_BACKOFF_BASE_S="0.2", ALIGNER_ROBOT_E2E_USER=USERNAME,
        ALIGNER_ROBOT_E2E_PASSWORD=PASSWORD,
    )  # fmt: skip
    settings = ApiSettings(
        database_url=postgres_db, broker_url=redis_db, data_dir=data_dir, run_sweeper=False
    )
    engine = make_engine(postgres_db)
    with make_session_factory(engine)() as session:
        _, admin_key = keys.create_key(session, name="admin", role="admin")
        _, op_key = keys.create_key(session, name="op", role="operator")
        _, mes_key = keys.create_key(session, name="mes", role="mes")
    engine.dispose()
    admin = {"Authorization": f"Bearer {admin_key}"}
    operator = {"Authorization": f"Bearer {op_key}"}
    mes = {"Authorization": f"Bearer {mes_key}"}
    model_path, curve_path = write_case(scan_paths()[0], tmp_path / "case")

    worker = WorkerProcess(env, tmp_path / "worker.log")
    gateway_log = tmp_path / "gateway.log"
    gateway = None
    with TestClient(create_app(settings), raise_server_exceptions=False) as client:
        for protocol, rig in rigs.items():
            record = {
                "name": f"cell-{protocol}", "protocol": protocol, "host": rig.endpoint.host,
                "port": rig.endpoint.port, "remote_dir": rig.remote_dir,
                "username_env": "ALIGNER_ROBOT_E2E_USER",
                "password_env": "ALIGNER_ROBOT_E2E_PASSWORD",
                "tls_fingerprint_sha256": rig.endpoint.tls.fingerprint_sha256,
            }  # fmt: skip
            response = client.post("/api/v1/controllers", json=record, headers=admin)
            assert response.status_code == 201, response.text
        try:
            worker.start()
            with gateway_log.open("ab") as log:
                gateway = subprocess.Popen(
                    [sys.executable, "-m", "aligner_cli", "gateway", "--concurrency", "4"],
                    cwd=REPO_ROOT, env=env, stdout=log, stderr=subprocess.STDOUT,
                )  # fmt: skip
            wait_for(lambda: b"ready." in gateway_log.read_bytes(), 60, "gateway worker ready")
            job_ids = {}
            for protocol in PROTOCOLS:
                with model_path.open("rb") as model, curve_path.open("rb") as curve:
                    response = client.post(
                        "/api/v1/jobs",
                        data={"order_id": f"E2E-{protocol}", "case_id": "CASE-E2E",
                              "arch": "upper", "stage": "1", "controller": f"cell-{protocol}"},
                        files={"model": ("model.ply", model, "application/octet-stream"),
                               "curve": ("curve.csv", curve, "text/csv")},
                        headers=mes,
                    )  # fmt: skip
                assert response.status_code == 202, response.text
                job_ids[protocol] = response.json()["id"]

            def state(job_id: str) -> str:
                return str(client.get(f"/api/v1/jobs/{job_id}", headers=operator).json()["state"])

            deadline = time.monotonic() + 600
            while time.monotonic() < deadline:
                states = {p: state(j) for p, j in job_ids.items()}
                for protocol, job_state in states.items():
                    if job_state == "needs_review":  # the operator looks and releases it
                        approved = client.post(
                            f"/api/v1/jobs/{job_ids[protocol]}/approve", headers=operator
                        )
                        assert approved.status_code == 200, approved.text
                if all(s in ("done", "failed", "cancelled") for s in states.values()):
                    break
                time.sleep(1.0)
            assert states == dict.fromkeys(PROTOCOLS, "done"), (
                states, worker.log(), gateway_log.read_text()[-4000:]
            )  # fmt: skip

            for protocol, job_id in job_ids.items():
                rig = rigs[protocol]
                uploads = client.get(f"/api/v1/jobs/{job_id}/uploads", headers=mes).json()
                ok = [u for u in uploads if u["result"] == "ok"]
                assert len(ok) == 1 and ok[0]["protocol"] == protocol, uploads
                main_name = ok[0]["remote_path"].rsplit("/", 1)[-1]
                on_controller = (rig.home_subdir / main_name).read_bytes()
                artifact = client.get(f"/api/v1/jobs/{job_id}/artifacts/{main_name}", headers=mes)
                assert artifact.status_code == 200 and artifact.content == on_controller
                assert [p.name for p in rig.home_subdir.glob("*.tmp")] == []
                if protocol.startswith("rws"):
                    assert main_name.removesuffix(".mod") in rig.controller.modules["T_ROB1"]
                    assert rig.controller.mastership_holder is None
                    assert "T_ROB1" in ok[0]["controller_answer"]
                for text in (str(uploads), gateway_log.read_text()):
                    assert PASSWORD not in text
        finally:
            if gateway is not None:
                terminate(gateway)
            worker.stop()
