"""The real service for the browser tests: uvicorn (API + dashboard) and a real Celery worker
(compute and upload queues, as the embedded `aligner serve` runs it) on a fresh PostgreSQL
database and a private Redis (no other test's worker takes its tasks), a mocked FTP controller
on loopback, real jobs submitted through the REST API and processed by the worker; and headless
Chromium (Debian's /usr/bin/chromium) driven by Playwright."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest

from mock_controller.ftp_server import MockFtpServer
from mock_controller.state import MockController
from services.common import controllers
from services.common import keys as keys_service
from services.common.db import make_engine, make_session_factory, upgrade_to_head
from tests.conftest import REPO_ROOT, missing
from tests.support.processes import (
    PrivateRedis,
    WorkerProcess,
    free_port,
    fresh_postgres_database,
    judged_curves,
    service_env,
    terminate,
    wait_for,
    write_case,
)

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
ARTIFACTS = REPO_ROOT / "test-artifacts"
DOCS_IMAGES = REPO_ROOT / "docs" / "images"
SETTLED = {"done", "needs_review", "failed", "cancelled"}


CONTROLLER = "mock-ftp"
FTP_USER, FTP_PASSWORD = "robot", "browser-test-secret"


@dataclass
class LiveService:
    url: str
    operator_key: str
    jobs: dict[str, str]  # role in the test -> job id
    api: httpx.Client
    controller_home: Path  # the mocked controller's disk
    model: Path  # the real scan's model, and the curves of the three jobs by role
    curves: dict[str, Path]

    def job(self, job_id: str) -> dict[str, object]:
        response = self.api.get(f"/api/v1/jobs/{job_id}")
        response.raise_for_status()
        return dict(response.json())

    def submit(self, order_id: str, role: str = "ok") -> str:
        """Another job through the REST API, with the curve of that role's job."""
        return _submit(self.api, order_id, self.model, self.curves[role], None)


def _submit(
    api: httpx.Client, order_id: str, model: Path, curve: Path, controller: str | None
) -> str:
    fields = {"order_id": order_id, "case_id": "CASE-" + order_id, "arch": "upper", "stage": "3"}
    if controller:
        fields["controller"] = controller
    with model.open("rb") as m, curve.open("rb") as c:
        response = api.post(
            "/api/v1/jobs", files={"model": (model.name, m), "curve": (curve.name, c)}, data=fields
        )
    assert response.status_code == 202, response.text
    return str(response.json()["id"])


@pytest.fixture(scope="session")
def chromium() -> Path:
    if not CHROMIUM.exists():
        missing("Chromium is not installed: run scripts/install_system_deps.sh browser")
    return CHROMIUM


@pytest.fixture(scope="module")
def live_service(
    postgres_url: str, dental_dir: Path, vendored_static: None
) -> Iterator[LiveService]:
    with (
        tempfile.TemporaryDirectory(prefix="aligner-browser-") as tmp,
        fresh_postgres_database(postgres_url) as db_url,
    ):
        tmp_path = Path(tmp)
        upgrade_to_head(db_url)
        ftp = MockFtpServer(
            MockController(tmp_path / "controller", username=FTP_USER, password=FTP_PASSWORD)
        )
        ftp.start()
        engine = make_engine(db_url)
        with make_session_factory(engine)() as session:
            _, key = keys_service.create_key(session, name="ann", role="operator")
            controllers.add_controller(
                session,
                controllers.ControllerSpec(
                    name=CONTROLLER, protocol="ftp", host="127.0.0.1", port=ftp.port,
                    remote_dir="/trim", username_env="ALIGNER_ROBOT_MOCK_FTP_USER",
                    password_env="ALIGNER_ROBOT_MOCK_FTP_PASSWORD", connect_timeout_s=3,
                    io_timeout_s=10,
                ),
                controllers.CredentialRules("ALIGNER_ROBOT_", tmp_path / "robot-credentials"),
            )  # fmt: skip
        engine.dispose()
        redis = PrivateRedis(tmp_path)
        redis.start()
        env = service_env(
            ALIGNER_DATA_DIR=str(tmp_path / "data"),
            ALIGNER_DATABASE_URL=db_url,
            ALIGNER_BROKER_URL=redis.url,
            ALIGNER_RUN_SWEEPER="false",
            ALIGNER_QUEUES="compute,upload",
            ALIGNER_ROBOT_MOCK_FTP_USER=FTP_USER,
            ALIGNER_ROBOT_MOCK_FTP_PASSWORD=FTP_PASSWORD,
        )
        port = free_port()
        log = (tmp_path / "api.log").open("wb")
        api_proc = subprocess.Popen(
            [sys.executable, "-m", "uvicorn", "--factory", "services.api.main:app_from_env",
             "--host", "127.0.0.1", "--port", str(port)],
            cwd=REPO_ROOT, env=env, stdout=log, stderr=subprocess.STDOUT,
        )  # fmt: skip
        worker = WorkerProcess(env, tmp_path / "worker.log", queues="compute,upload")
        url = f"http://127.0.0.1:{port}"
        api = httpx.Client(base_url=url, headers={"X-API-Key": key}, timeout=30)
        try:
            wait_for(lambda: _up(url), 60, "the API on " + url)
            worker.start()
            model, curve = write_case(dental_dir / "iosseg_001_upper.ply", tmp_path / "case")
            curves = judged_curves(tmp_path / "case", curve)
            # The needs_review job names the controller: approving it sends it to the robot.
            jobs = {
                role: _submit(api, f"B{i}", model, path, CONTROLLER if role == "review" else None)
                for i, (role, path) in enumerate(curves.items())
            }
            wait_for(
                lambda: all(
                    api.get(f"/api/v1/jobs/{j}").json()["state"] in SETTLED for j in jobs.values()
                ),
                240,
                "the worker to finish the three jobs",
                step=0.5,
            )
            yield LiveService(
                url, key, jobs, api, tmp_path / "controller", model=model, curves=curves
            )
        finally:
            api.close()
            worker.stop()
            redis.stop()
            ftp.stop()
            terminate(api_proc, timeout=20)
            log.close()
            for name in ("api.log", "worker.log"):
                if (tmp_path / name).exists():
                    ARTIFACTS.mkdir(exist_ok=True)
                    shutil.copy(tmp_path / name, ARTIFACTS / f"browser_{name}")


def _up(url: str) -> bool:
    try:
        return httpx.get(url + "/healthz", timeout=1).status_code == 200
    except httpx.HTTPError:
        return False


@pytest.fixture
def browser_page(chromium: Path, tmp_path: Path) -> Iterator[object]:
    """A page of a fresh Chromium profile; dialogs (the action confirmations) are accepted."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        context = pw.chromium.launch_persistent_context(
            str(tmp_path / "profile"),
            executable_path=str(chromium),
            headless=True,
            args=CHROMIUM_ARGS,
            viewport={"width": 1400, "height": 1000},
        )
        page = context.new_page()
        page.set_default_timeout(20_000)
        page.on("dialog", lambda dialog: dialog.accept())
        try:
            yield page
        finally:
            context.close()


def save_screenshot(page: object, name: str, *, full_page: bool = True) -> Path:
    """Into test-artifacts/; also into docs/images/ when ALIGNER_UPDATE_DOCS_IMAGES=1."""
    ARTIFACTS.mkdir(exist_ok=True)
    path = ARTIFACTS / name
    page.screenshot(path=str(path), full_page=full_page)  # type: ignore[attr-defined]
    if os.environ.get("ALIGNER_UPDATE_DOCS_IMAGES") == "1":
        DOCS_IMAGES.mkdir(parents=True, exist_ok=True)
        shutil.copy(path, DOCS_IMAGES / name)
    return path
