"""The gateway service on SQLite and PostgreSQL against the mocked controller: who may be sent,
what is recorded, what the job becomes; credentials kept out of records and logs."""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path

import pytest
from sqlalchemy.orm import Session, sessionmaker

from services.common import controllers
from services.common.repositories import uploads as uploads_repo
from services.common.storage import LocalArtifactStore
from services.jobs import actions
from services.jobs import repository as jobs_repo
from services.robot_gateway import service
from services.robot_gateway.settings import GatewaySettings
from tests.services.robot_gateway.conftest import (
    BROKEN_MODULE,
    PASSWORD,
    RULES,
    USERNAME,
    VALID_MODULE,
    Rig,
    add_gateway_controller,
    job_module,
    start_rig,
)
from tests.support import jobs as factory
from tests.support.fixtures import Sent

MODULES = {"JOB42": VALID_MODULE}


@pytest.fixture
def gateway_settings(tmp_path: Path, db_url: str) -> GatewaySettings:
    return GatewaySettings(
        data_dir=tmp_path / "gw",
        database_url=db_url,
        upload_retry_attempts=2,
        upload_backoff_base_s=0.0,
        lock_wait_s=1.0,
    )


@pytest.fixture
def creds(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ALIGNER_ROBOT_TEST_USER", USERNAME)
    monkeypatch.setenv("ALIGNER_ROBOT_TEST_PASSWORD", PASSWORD)


@pytest.fixture(params=["ftp", "ftps", "rws1"])
def cell(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Rig]:
    rig = start_rig(request.param, tmp_path / "controller")
    yield rig
    rig.server.stop()  # type: ignore[attr-defined]


def register(sessions: sessionmaker[Session], rig: Rig, **extra: object) -> None:
    if rig.endpoint.tls.fingerprint_sha256:  # the mocks' self-signed certificates are pinned
        extra.setdefault("tls_fingerprint_sha256", rig.endpoint.tls.fingerprint_sha256)
    add_gateway_controller(
        sessions, name="cell-a", protocol=rig.protocol, host=rig.endpoint.host,
        port=rig.endpoint.port, remote_dir=rig.remote_dir, username_env="ALIGNER_ROBOT_TEST_USER",
        password_env="ALIGNER_ROBOT_TEST_PASSWORD", **extra,
    )  # fmt: skip


def send(sessions, store, settings, job_id):  # type: ignore[no-untyped-def]
    return service.send_job(
        sessions, store, settings, job_id, dispatch=Sent(), sleep=lambda s: None
    )


def test_ok_job_ends_on_the_controller_with_its_upload_record(
    sessions: sessionmaker[Session],
    store: LocalArtifactStore,
    gateway_settings: GatewaySettings,
    cell: Rig,
    creds: None,
) -> None:
    register(sessions, cell)
    job = factory.built(sessions, store, controller="cell-a", modules=MODULES)
    assert job.state == "ready"
    result, outcome = send(sessions, store, gateway_settings, job.id)
    assert result == "done" and outcome is not None and outcome.ok
    assert (cell.home_subdir / "JOB42.mod").read_text() == VALID_MODULE
    if cell.protocol == "rws1":
        assert "JOB42" in cell.controller.modules["T_ROB1"]
    with sessions() as session:
        assert jobs_repo.require(session, job.id).state == "done"
        [row] = uploads_repo.for_job(session, job.id)
        assert (row.result, row.protocol, row.attempt) == ("ok", cell.protocol, 1)
        assert row.remote_path == f"{cell.remote_dir}/JOB42.mod"
        assert row.bytes == len(VALID_MODULE) and row.duration_s and row.duration_s > 0
    # a redelivered message for a done job is refused: nothing is sent again
    events_before = len(cell.controller.events)
    assert send(sessions, store, gateway_settings, job.id)[0] == "refused"
    assert len(cell.controller.events) == events_before


def test_jobs_in_a_row_replace_each_other_in_the_task(
    sessions: sessionmaker[Session],
    store: LocalArtifactStore,
    gateway_settings: GatewaySettings,
    tmp_path: Path,
    creds: None,
) -> None:
    """Which modules are the gateway's comes from its upload records: the first job's module
    is unloaded for the second; a prefixed module it never loaded stays."""
    rig = start_rig("rws1", tmp_path / "c1")
    try:
        register(sessions, rig)
        rig.controller.preload("T_ROB1", job_module("TRIM_TOOLS", "trim_tool"))
        first = factory.built(sessions, store, controller="cell-a",
                         modules={"TRIM_A": job_module("TRIM_A")}, order_id="ORD-A")  # fmt: skip
        assert send(sessions, store, gateway_settings, first.id)[0] == "done"
        second = factory.built(sessions, store, controller="cell-a",
                          modules={"TRIM_B": job_module("TRIM_B")}, order_id="ORD-B")  # fmt: skip
        assert send(sessions, store, gateway_settings, second.id)[0] == "done"
        assert set(rig.controller.modules["T_ROB1"]) == {"TRIM_TOOLS", "TRIM_B"}
        with sessions() as session:
            [row] = uploads_repo.for_job(session, second.id)
            assert (row.controller_answer or "").startswith("unloadmod TRIM_A from T_ROB1")
            controller_id = row.controller_id
            assert service.gateway_module_names(session, controller_id) == {"TRIM_A", "TRIM_B"}

        # With no prefix the gateway unloads nothing: the controller refuses the clash.
        no_unload = gateway_settings.model_copy(update={"owned_module_prefix": ""})
        third = factory.built(sessions, store, controller="cell-a",
                         modules={"TRIM_C": job_module("TRIM_C")}, order_id="ORD-C")  # fmt: skip
        assert send(sessions, store, no_unload, third.id)[0] == "failed"
        assert set(rig.controller.modules["T_ROB1"]) == {"TRIM_TOOLS", "TRIM_B"}
        assert rig.controller.mastership_holder is None
        with sessions() as session:
            [row] = uploads_repo.for_job(session, third.id)
            assert (row.result, row.error_kind) == ("failed", "rejected")
            assert "ambiguous name MAIN" in (row.error or "") and "TRIM_B" in (row.error or "")
    finally:
        rig.server.stop()  # type: ignore[attr-defined]


def test_unreviewed_and_failed_jobs_never_reach_the_robot(
    sessions: sessionmaker[Session],
    store: LocalArtifactStore,
    gateway_settings: GatewaySettings,
    cell: Rig,
    creds: None,
) -> None:
    register(sessions, cell)
    review = factory.built(sessions, store, controller="cell-a", status="needs_review",
                      modules=MODULES, order_id="ORD-R")  # fmt: skip
    failed = factory.built(sessions, store, controller="cell-a", status="failed",
                      modules=MODULES, order_id="ORD-F")  # fmt: skip
    assert (review.state, failed.state) == ("needs_review", "failed")
    for job in (review, failed):
        assert send(sessions, store, gateway_settings, job.id) == ("refused", None)
    assert cell.controller.events == []
    assert not cell.home_subdir.exists()
    with sessions() as session:
        assert uploads_repo.for_job(session, review.id) == []
        # approval releases it
        actions.perform(session, "approve", review.id, actor="operator:op", dispatch=Sent())
    assert send(sessions, store, gateway_settings, review.id)[0] == "done"
    assert (cell.home_subdir / "JOB42.mod").exists()


def test_broken_module_fails_the_job_with_the_controllers_message(
    sessions: sessionmaker[Session],
    store: LocalArtifactStore,
    gateway_settings: GatewaySettings,
    tmp_path: Path,
    creds: None,
) -> None:
    rig = start_rig("rws2", tmp_path / "c2")
    try:
        register(sessions, rig, tls_fingerprint_sha256=rig.endpoint.tls.fingerprint_sha256)
        job = factory.built(sessions, store, controller="cell-a", modules={"JOB42": BROKEN_MODULE})
        result, _ = send(sessions, store, gateway_settings, job.id)
    finally:
        rig.server.stop()  # type: ignore[attr-defined]
    assert result == "failed"
    with sessions() as session:
        failed = jobs_repo.require(session, job.id)
        assert failed.state == "failed" and "no ENDPROC" in (failed.error or "")
        [row] = uploads_repo.for_job(session, job.id)
        assert row.result == "failed" and row.error_kind == "rejected"


def test_busy_controller_sends_the_job_back_to_ready(
    sessions: sessionmaker[Session],
    store: LocalArtifactStore,
    gateway_settings: GatewaySettings,
    tmp_path: Path,
    creds: None,
) -> None:
    rig = start_rig("rws1", tmp_path / "c1")
    rig.controller.execution_state = "running"
    try:
        register(sessions, rig)
        job = factory.built(sessions, store, controller="cell-a", modules=MODULES)
        result, _ = send(sessions, store, gateway_settings, job.id)
        assert result == "retry"
        with sessions() as session:
            assert jobs_repo.require(session, job.id).state == "ready"
            rows = uploads_repo.for_job(session, job.id)
            assert [(r.attempt, r.result, r.error_kind) for r in rows] == [
                (1, "retrying", "busy"), (2, "failed", "busy"),
            ]  # fmt: skip
        rig.controller.execution_state = "stopped"
        assert send(sessions, store, gateway_settings, job.id)[0] == "done"
        with sessions() as session:
            assert [r.attempt for r in uploads_repo.for_job(session, job.id)] == [1, 2, 3]
    finally:
        rig.server.stop()  # type: ignore[attr-defined]


def test_a_crashing_transport_never_leaves_the_job_uploading(
    sessions: sessionmaker[Session],
    store: LocalArtifactStore,
    gateway_settings: GatewaySettings,
    cell: Rig,
    creds: None,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    class Broken(cell.transport_class):  # type: ignore[name-defined,misc]
        def connect(self) -> None:
            raise RuntimeError("bug in a transport")

    register(sessions, cell)
    job = factory.built(sessions, store, controller="cell-a", modules=MODULES)
    monkeypatch.setattr(service, "transport_class", lambda protocol: Broken)
    assert send(sessions, store, gateway_settings, job.id) == ("retry", None)
    with sessions() as session:
        again = jobs_repo.require(session, job.id)
        assert again.state == "ready" and again.upload_state == "retrying"


def test_credentials_stay_out_of_records_and_logs(
    sessions: sessionmaker[Session],
    store: LocalArtifactStore,
    gateway_settings: GatewaySettings,
    cell: Rig,
    creds: None,
    caplog: pytest.LogCaptureFixture,
) -> None:
    caplog.set_level(logging.DEBUG)
    register(sessions, cell)
    cell.controller.faults.auth_failure = True
    job = factory.built(sessions, store, controller="cell-a", modules=MODULES)
    assert send(sessions, store, gateway_settings, job.id)[0] == "failed"
    with sessions() as session:
        rows = uploads_repo.for_job(session, job.id)
        assert [r.error_kind for r in rows] == ["auth_failed"]
        stored = " ".join(str(getattr(r, c.name)) for r in rows for c in r.__table__.columns) + str(
            jobs_repo.require(session, job.id).error
        )
        controller = controllers.require_controller(session, "cell-a")
        stored += " ".join(str(getattr(controller, c.name)) for c in controller.__table__.columns)
    assert PASSWORD not in stored
    assert PASSWORD not in caplog.text
    assert "auth" in caplog.text or rows  # something was logged or recorded about it


def test_missing_credentials_refuse_without_contacting(
    sessions: sessionmaker[Session],
    store: LocalArtifactStore,
    gateway_settings: GatewaySettings,
    cell: Rig,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("ALIGNER_ROBOT_TEST_USER", USERNAME)
    monkeypatch.delenv("ALIGNER_ROBOT_TEST_PASSWORD", raising=False)
    register(sessions, cell)
    job = factory.built(sessions, store, controller="cell-a", modules=MODULES)
    assert send(sessions, store, gateway_settings, job.id) == ("refused", None)
    assert cell.controller.events == []
    check_session = sessions()
    try:
        check = service.check_controller(check_session, "cell-a", RULES)
    finally:
        check_session.close()
    assert not check.ok and check.error_kind == "credentials"
    assert "ALIGNER_ROBOT_TEST_PASSWORD" in (check.error or "")


def test_a_record_naming_a_forbidden_secret_is_refused_at_use_without_contacting(
    sessions: sessionmaker[Session],
    store: LocalArtifactStore,
    gateway_settings: GatewaySettings,
    cell: Rig,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A record stored before the rules (or written past the API) still never connects."""
    from services.common.models import Controller

    monkeypatch.setenv("ALIGNER_WEBHOOK_SECRET", "the-server-secret")
    outside = gateway_settings.data_dir / "outside.json"
    outside.write_text('{"username": "u", "password": "the-file-secret"}')
    outside.chmod(0o600)
    records = ({"password_env": "ALIGNER_WEBHOOK_SECRET"}, {"secrets_file": str(outside)})
    for n, fields in enumerate(records):
        with sessions() as session:
            session.query(Controller).delete()
            session.add(Controller(name="cell-a", protocol=cell.protocol, host=cell.endpoint.host,
                                   port=cell.endpoint.port, remote_dir=cell.remote_dir,
                                   tls_fingerprint_sha256=cell.endpoint.tls.fingerprint_sha256,
                                   tls_verify="pinned" if cell.endpoint.tls.fingerprint_sha256
                                   else "verify", **fields))  # fmt: skip
            session.commit()
        job = factory.built(
            sessions, store, controller="cell-a", modules=MODULES, order_id=f"ORD-{n}"
        )
        assert send(sessions, store, gateway_settings, job.id) == ("refused", None)
        with sessions() as session:
            check = service.check_controller(
                session, "cell-a", controllers.CredentialRules.of(gateway_settings)
            )
        assert not check.ok and check.error_kind == "credentials"
        assert "is refused" in (check.error or "")
        assert "the-server-secret" not in str(check) and "the-file-secret" not in str(check)
        assert cell.controller.events == []


def test_controller_check_lists_and_reports_state(
    sessions: sessionmaker[Session],
    cell: Rig,
    creds: None,
) -> None:
    register(sessions, cell)
    with sessions() as session:
        check = service.check_controller(session, "cell-a", RULES)
        assert check.ok, check.error
        if cell.protocol == "rws1":
            assert check.status is not None and check.status.execution_state == "stopped"
        assert controllers.require_controller(session, "cell-a").last_contact_at is not None


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"protocol": "ftp", "load_after_upload": True}, "cannot load"),
        ({"remote_dir": "/HOME/../etc"}, "bad segment"),
        ({"rapid_task": "T ROB1"}, "RAPID identifier"),
        ({"tls_verify": "pinned"}, "needs tls_fingerprint"),
        ({"tls_fingerprint_sha256": "abc"}, "64 hex"),
        ({"password_env": "MY-PASS"}, "environment variable"),
        ({"port": 0}, "greater than or equal to 1"),
        ({"name": "../x"}, "name"),
    ],
)
def test_bad_controller_records_are_refused(fields: dict[str, object], message: str) -> None:
    base: dict[str, object] = {"name": "c", "protocol": "rws2", "host": "10.0.0.5", "port": 443}
    with pytest.raises(ValueError, match=message):
        controllers.ControllerSpec(**{**base, **fields})


def test_controller_defaults_per_protocol() -> None:
    rws = controllers.ControllerSpec(name="a", protocol="rws1", host="h", port=80)
    ftp = controllers.ControllerSpec(name="b", protocol="ftp", host="h", port=21)
    assert (rws.remote_dir, rws.load_after_upload) == ("$home/trim", True)
    assert (ftp.remote_dir, ftp.load_after_upload) == ("/HOME/trim", False)
    pinned = controllers.ControllerSpec(
        name="c", protocol="rws2", host="h", port=443, tls_fingerprint_sha256="AB:" * 31 + "AB"
    )
    assert pinned.tls_verify == "pinned" and pinned.tls_fingerprint_sha256 == "ab" * 32
