"""The transport contract: the same tests against FTP, SFTP, RWS 1.0 and RWS 2.0 + the mock.

After every fault the controller holds either the complete verified module under its final
name or nothing: never a partial final file, never a leftover temporary file.
"""

from __future__ import annotations

import itertools
from pathlib import Path

import pytest

from services.common.paths import UnsafePathError
from services.robot_gateway.transport import (
    AuthFailed,
    ConnectionLost,
    NoSpace,
    Rejected,
    TimedOut,
    Unreachable,
)
from services.robot_gateway.uploader import UploadOutcome, sha256_hex, upload_module
from tests.services.robot_gateway.conftest import (
    BROKEN_MODULE,
    FAST_RETRY,
    VALID_MODULE,
    Rig,
    job_module,
)


def upload(
    rig: Rig, text: str = VALID_MODULE, load: bool | None = None, **kw
) -> tuple[UploadOutcome, list[float]]:
    delays: list[float] = []
    connect = kw.pop("connect", rig.connect)
    outcome = upload_module(
        connect,
        rig.target(load),
        "JOB42",
        text,
        policy=kw.pop("policy", FAST_RETRY),
        sleep=delays.append,
        **kw,
    )
    return outcome, delays


def assert_clean(rig: Rig, expect_final: bool, text: str = VALID_MODULE) -> None:
    """Nothing half-written: the final file is the whole module or absent; no temp file."""
    names = sorted(p.name for p in rig.home_subdir.iterdir()) if rig.home_subdir.exists() else []
    assert [n for n in names if n.endswith(".tmp")] == []
    final = rig.home_subdir / "JOB42.mod"
    if expect_final:
        assert final.read_bytes() == text.encode()
    else:
        assert not final.exists()


# --- the happy path ---------------------------------------------------------------------------
def test_upload_verifies_renames_and_records(rig: Rig) -> None:
    outcome, delays = upload(rig)
    assert outcome.ok, outcome.error
    assert outcome.remote_path == f"{rig.remote_dir}/JOB42.mod"
    assert outcome.sha256 == sha256_hex(VALID_MODULE.encode())
    [record] = outcome.attempts
    assert (record.result, record.error_kind, record.bytes) == ("ok", None, len(VALID_MODULE))
    assert record.duration_s > 0
    assert delays == []
    assert_clean(rig, expect_final=True)
    with rig.connect() as transport:
        listed = {e.name: e for e in transport.list_dir(rig.remote_dir)}
    assert set(listed) == {"JOB42.mod"}
    assert listed["JOB42.mod"].size in (len(VALID_MODULE), -1)


def test_upload_replaces_an_older_module(rig: Rig) -> None:
    rig.home_subdir.mkdir(parents=True)
    (rig.home_subdir / "JOB42.mod").write_text("MODULE JOB42\nENDMODULE\n! old\n")
    outcome, _ = upload(rig)
    assert outcome.ok, outcome.error
    assert_clean(rig, expect_final=True)


def test_transport_primitives(rig: Rig) -> None:
    with rig.connect() as transport:
        transport.make_dir(f"{rig.remote_dir}/sub")
        transport.make_dir(f"{rig.remote_dir}/sub")  # exists: no error
        transport.put_file(f"{rig.remote_dir}/sub/a.tmp", b"abc")
        assert transport.read_file(f"{rig.remote_dir}/sub/a.tmp") == b"abc"
        transport.rename(f"{rig.remote_dir}/sub/a.tmp", "a.mod")
        assert [e.name for e in transport.list_dir(f"{rig.remote_dir}/sub")] == ["a.mod"]
        transport.delete(f"{rig.remote_dir}/sub/a.mod")
        assert transport.list_dir(f"{rig.remote_dir}/sub") == []
        with pytest.raises(Rejected):
            transport.read_file(f"{rig.remote_dir}/sub/missing.mod")
        assert transport.status().reachable


def test_a_split_program_lands_parts_first_and_loads_only_the_main(rig: Rig) -> None:
    from services.robot_gateway.uploader import upload_modules

    part = VALID_MODULE.replace("JOB42", "JOB42_P01").replace("PROC main()", "PROC JOB42_R01()")
    outcome = upload_modules(
        rig.connect, rig.target(), [("JOB42", VALID_MODULE), ("JOB42_P01", part)],
        policy=FAST_RETRY, sleep=lambda s: None,
    )  # fmt: skip
    assert outcome.ok, outcome.error
    assert outcome.attempts[0].bytes == len(VALID_MODULE) + len(part)
    assert (rig.home_subdir / "JOB42_P01.mod").read_text() == part
    assert_clean(rig, expect_final=True)
    writes = [e[1] for e in rig.controller.events if e[0] in ("ftp_stor", "sftp_write", "fs_put")]
    assert [w.rsplit("/", 1)[-1] for w in writes] == ["JOB42_P01.tmp", "JOB42.tmp"]
    if rig.transport_class.can_load:
        assert set(rig.controller.modules["T_ROB1"]) == {"JOB42"}


# --- loading (RWS) ----------------------------------------------------------------------------
def test_rws_loads_module_into_task_and_releases_mastership(rws_rig: Rig) -> None:
    outcome, _ = upload(rws_rig, load=True)
    assert outcome.ok, outcome.error
    assert outcome.loaded
    assert "T_ROB1" in (outcome.attempts[0].controller_answer or "")
    assert "JOB42" in rws_rig.controller.modules["T_ROB1"]
    assert rws_rig.controller.mastership_holder is None
    with rws_rig.connect() as transport:
        assert transport.list_modules("T_ROB1") == ["JOB42"]
    kinds = [event[0] for event in rws_rig.controller.events]
    assert kinds.index("mastership_request") < kinds.index("loadmod")
    assert kinds.index("loadmod") < kinds.index("mastership_release")


def test_rws_rejects_a_broken_module_with_the_controllers_message(rws_rig: Rig) -> None:
    outcome, delays = upload(rws_rig, text=BROKEN_MODULE, load=True)
    assert not outcome.ok
    assert outcome.error_kind == "rejected"
    assert "no ENDPROC" in (outcome.error or "")
    assert str(rws_rig.controller.codes["syntax_error"]) in (outcome.error or "")
    assert len(outcome.attempts) == 1 and delays == []  # rejected: no retry
    assert rws_rig.controller.mastership_holder is None  # released on error too
    assert rws_rig.controller.modules["T_ROB1"] == {}


def test_rws_never_loads_over_a_running_program(rws_rig: Rig) -> None:
    rws_rig.controller.execution_state = "running"
    outcome, delays = upload(rws_rig, load=True)
    assert not outcome.ok and outcome.error_kind == "busy"
    assert [a.result for a in outcome.attempts] == ["retrying"] * 3 + ["failed"]
    assert len(delays) == 3
    kinds = [event[0] for event in rws_rig.controller.events]
    assert "mastership_request" not in kinds and "loadmod" not in kinds
    assert_clean(rws_rig, expect_final=True)  # the file itself is verified and in place


def test_rws_program_stops_then_load_succeeds(rws_rig: Rig) -> None:
    rws_rig.controller.execution_state = "running"

    def sleep_and_stop(seconds: float) -> None:
        rws_rig.controller.execution_state = "stopped"  # the operator stops the program

    outcome = upload_module(
        rws_rig.connect,
        rws_rig.target(True),
        "JOB42",
        VALID_MODULE,
        policy=FAST_RETRY,
        sleep=sleep_and_stop,
    )
    assert outcome.ok and [a.result for a in outcome.attempts] == ["retrying", "ok"]
    assert "JOB42" in rws_rig.controller.modules["T_ROB1"]


def test_rws_mastership_held_elsewhere_is_busy_and_retried(rws_rig: Rig) -> None:
    rws_rig.controller.faults.mastership_held_elsewhere = True
    outcome, _delays = upload(rws_rig, load=True)
    assert not outcome.ok and outcome.error_kind == "busy"
    assert "mastership" in (outcome.error or "")
    assert len(outcome.attempts) == FAST_RETRY.max_attempts
    assert rws_rig.controller.modules["T_ROB1"] == {}


def test_rws_manual_mode_without_rmmp_is_busy_not_loaded(rws_rig: Rig) -> None:
    # The gateway never asks for RMMP (a person must grant it at the pendant): in manual mode
    # it waits and retries until the cell is back in AUTO.
    rws_rig.controller.operation_mode = "MANR"
    outcome, _ = upload(rws_rig, load=True)
    assert not outcome.ok and outcome.error_kind == "busy" and "RMMP" in (outcome.error or "")
    assert rws_rig.controller.modules["T_ROB1"] == {}
    rws_rig.controller.operation_mode = "AUTO"
    assert upload(rws_rig, load=True)[0].ok


def test_rws_answers_xhtml_by_default_and_json_on_request(rws_rig: Rig) -> None:
    import httpx

    from services.robot_gateway.rws_base import controller_error

    with rws_rig.connect() as transport:
        client = transport.client  # type: ignore[attr-defined]
        plain = client.get("/rw/rapid/execution", headers={"Accept": "*/*"})
        assert "xhtml" in plain.headers["content-type"]
        assert '<span class="ctrlexecstate">stopped</span>' in plain.text
        error = client.post(
            "/rw/rapid/tasks/T_ROB1" + ("?action=loadmod" if rws_rig.protocol == "rws1" else
                                        "/loadmod"),
            content=b"modulepath=%24home%2Fnone.mod", headers={"Accept": "*/*"},
        )  # fmt: skip
        assert error.status_code == 400
        code, message = controller_error(error)  # parsed from the XHTML status document
        assert code == str(rws_rig.controller.codes["mastership_required"])
        assert message == "Rapid Mastership Required"
        wanted = (
            {"params": {"json": "1"}}
            if rws_rig.protocol == "rws1"
            else {"headers": {"Accept": "application/hal+json;v=2.0"}}
        )
        doc = client.get("/rw/rapid/execution", **wanted).json()
        items = doc["_embedded"]["_state"] if rws_rig.protocol == "rws1" else doc["state"]
        assert items[0]["ctrlexecstate"] == "stopped"
    assert isinstance(plain, httpx.Response)


# --- one job after another in the same task ---------------------------------------------------
# Every job's module has its own global PROC main; a task cannot hold two. The gateway unloads
# the modules it loaded for earlier jobs (prefix AND upload records) and nothing else.
SYSTEM_MODULE = """MODULE BASE
  PROC base_helper()
    TPWrite "base";
  ENDPROC
ENDMODULE
"""
FOREIGN_MAIN = """MODULE USERMAIN
  ! a person's program loaded at the pendant: also a global PROC main
  PROC main()
    TPWrite "user";
  ENDPROC
ENDMODULE
"""


def split_job(name: str) -> list[tuple[str, str]]:
    """A main module plus one part, as the RAPID writer lays out a long program."""
    return [(name, job_module(name)), (f"{name}_P01", job_module(f"{name}_P01", f"{name}_R01"))]


def upload_job(
    rig: Rig, modules: list[tuple[str, str]], owned: set[str], records: list | None = None
) -> UploadOutcome:
    from dataclasses import replace

    from services.robot_gateway.uploader import upload_modules

    target = replace(rig.target(True), owned_module_prefix="TRIM_", owned_modules=frozenset(owned))
    return upload_modules(
        rig.connect, target, modules, policy=FAST_RETRY, sleep=lambda s: None,
        on_attempt=None if records is None else records.append,
    )  # fmt: skip


def test_rws_two_jobs_in_a_row_the_second_replaces_the_first(rws_rig: Rig) -> None:
    controller = rws_rig.controller
    # Modules the gateway must leave alone: a system module, a person's module, and one that
    # has the prefix but is not in the gateway's upload records.
    controller.preload("T_ROB1", SYSTEM_MODULE, system=True)
    controller.preload("T_ROB1", job_module("USERTOOLS", "user_tool"))
    controller.preload("T_ROB1", job_module("TRIM_TOOLS", "trim_tool"))
    untouched = {"BASE", "USERTOOLS", "TRIM_TOOLS"}

    first = upload_job(rws_rig, [("TRIM_A", job_module("TRIM_A"))], owned=set())
    assert first.ok, first.error
    assert set(controller.modules["T_ROB1"]) == untouched | {"TRIM_A"}
    assert "unloadmod" not in (first.attempts[0].controller_answer or "")

    records: list = []
    second = upload_job(rws_rig, [("TRIM_B", job_module("TRIM_B"))], {"TRIM_A"}, records)
    assert second.ok and second.loaded, second.error
    assert set(controller.modules["T_ROB1"]) == untouched | {"TRIM_B"}
    [record] = records
    assert record.controller_answer is not None
    assert record.controller_answer.startswith("unloadmod TRIM_A from T_ROB1: HTTP 204; ")
    assert "loadmod $home/trim/TRIM_B.mod into T_ROB1" in record.controller_answer
    assert controller.mastership_holder is None
    kinds = [event[0] for event in controller.events]
    last_request = len(kinds) - 1 - kinds[::-1].index("mastership_request")
    assert kinds[last_request:] == ["mastership_request", "unloadmod", "loadmod",
                                    "mastership_release"]  # fmt: skip
    assert [e for e in controller.events if e[0] == "unloadmod"] == [
        ("unloadmod", "T_ROB1", "TRIM_A")
    ]
    with rws_rig.connect() as transport:
        assert transport.list_modules("T_ROB1") == sorted(untouched | {"TRIM_B"})
    # Both files stay on the controller's disk; only the task changed.
    assert {"TRIM_A.mod", "TRIM_B.mod"} <= {p.name for p in rws_rig.home_subdir.iterdir()}


def test_rws_same_job_again_is_replaced_not_unloaded(rws_rig: Rig) -> None:
    assert upload_job(rws_rig, [("TRIM_A", job_module("TRIM_A"))], owned=set()).ok
    again = upload_job(rws_rig, [("TRIM_A", job_module("TRIM_A", "main2"))], owned={"TRIM_A"})
    assert again.ok, again.error
    assert "PROC main2()" in rws_rig.controller.modules["T_ROB1"]["TRIM_A"]
    assert "unloadmod" not in [event[0] for event in rws_rig.controller.events]


def test_rws_split_programs_in_a_row_unload_the_old_main_and_its_parts(rws_rig: Rig) -> None:
    controller = rws_rig.controller
    first = upload_job(rws_rig, split_job("TRIM_A"), owned=set())
    assert first.ok, first.error
    assert set(controller.modules["T_ROB1"]) == {"TRIM_A"}  # the main loads its parts itself
    # TRIM_A ran and was stopped before its own UnLoad: its part is still in the task.
    controller.preload("T_ROB1", (rws_rig.home_subdir / "TRIM_A_P01.mod").read_text())

    second = upload_job(rws_rig, split_job("TRIM_B"), owned={"TRIM_A"})
    assert second.ok, second.error
    assert set(controller.modules["T_ROB1"]) == {"TRIM_B"}
    answer = second.attempts[0].controller_answer or ""
    assert "unloadmod TRIM_A from" in answer and "unloadmod TRIM_A_P01 from" in answer
    assert (rws_rig.home_subdir / "TRIM_B_P01.mod").read_text() == split_job("TRIM_B")[1][1]
    assert controller.mastership_holder is None


def test_rws_refuses_a_module_clashing_with_a_foreign_one_the_gateway_keeps(
    rws_rig: Rig,
) -> None:
    controller = rws_rig.controller
    controller.codes["ambiguous_name"] = -1073499999  # UNVERIFIED code: whatever it is, kept
    controller.preload("T_ROB1", FOREIGN_MAIN)
    records: list = []
    outcome = upload_job(rws_rig, [("TRIM_B", job_module("TRIM_B"))], {"TRIM_A"}, records)
    assert not outcome.ok and outcome.error_kind == "rejected"
    assert "(-1073499999)" in (outcome.error or "")
    assert "MAIN" in (outcome.error or "") and "USERMAIN" in (outcome.error or "")
    [record] = records  # rejected: one attempt, recorded, not retried
    assert (record.result, record.error_kind) == ("failed", "rejected")
    assert record.error == outcome.error
    assert controller.mastership_holder is None  # released after the refusal
    assert set(controller.modules["T_ROB1"]) == {"USERMAIN"}  # the foreign module stays
    assert "unloadmod" not in [event[0] for event in controller.events]

    # The transport's typed error carries the controller's code and message.
    with rws_rig.connect() as transport:
        transport.request_mastership()
        try:
            with pytest.raises(Rejected) as refused:
                transport.load_module(f"{rws_rig.remote_dir}/TRIM_B.mod", "T_ROB1")
        finally:
            transport.release_mastership()
    assert refused.value.code == "-1073499999"
    assert refused.value.controller_message.startswith("ambiguous name MAIN in ")
    assert "USERMAIN" in refused.value.controller_message


def test_rws_unload_before_a_refused_load_is_in_the_record(rws_rig: Rig) -> None:
    # The old module has to go before the new one can be loaded; when the controller then
    # refuses the new one, the record says the task lost the old one.
    assert upload_job(rws_rig, [("TRIM_A", job_module("TRIM_A"))], owned=set()).ok
    broken = BROKEN_MODULE.replace("JOB42", "TRIM_B")
    records: list = []
    outcome = upload_job(rws_rig, [("TRIM_B", broken)], {"TRIM_A"}, records)
    assert not outcome.ok and outcome.error_kind == "rejected"
    [record] = records
    assert record.controller_answer == "unloadmod TRIM_A from T_ROB1: HTTP 204"
    assert str(rws_rig.controller.codes["syntax_error"]) in (record.error or "")
    assert rws_rig.controller.modules["T_ROB1"] == {}
    assert rws_rig.controller.mastership_holder is None


def test_rws_unloadmod_needs_mastership_and_a_loaded_module(rws_rig: Rig) -> None:
    rws_rig.controller.preload("T_ROB1", job_module("TRIM_A"))
    with rws_rig.connect() as transport:
        with pytest.raises(Rejected) as no_mastership:
            transport.unload_module("TRIM_A", "T_ROB1")
        assert no_mastership.value.code == str(rws_rig.controller.codes["mastership_required"])
        transport.request_mastership()
        try:
            with pytest.raises(Rejected, match="no module NOPE"):
                transport.unload_module("NOPE", "T_ROB1")
            assert "HTTP 204" in transport.unload_module("TRIM_A", "T_ROB1")
        finally:
            transport.release_mastership()
    assert rws_rig.controller.modules["T_ROB1"] == {}


def test_gateway_modules_are_recognised_by_prefix_and_records_only() -> None:
    from services.robot_gateway.uploader import is_gateway_module

    owned = {"TRIM_A"}
    assert is_gateway_module("TRIM_A", "TRIM_", owned)
    assert is_gateway_module("trim_a", "TRIM_", owned)  # RAPID names ignore case
    assert is_gateway_module("TRIM_A_P07", "TRIM_", owned)
    assert not is_gateway_module("TRIM_A_P7", "TRIM_", owned)
    assert not is_gateway_module("TRIM_AB", "TRIM_", owned)
    assert not is_gateway_module("TRIM_TOOLS", "TRIM_", owned)  # prefix, but not ours
    assert not is_gateway_module("USER", "TRIM_", {"USER"})  # ours by record, not by prefix
    assert not is_gateway_module("TRIM_A", "", owned)  # no prefix: never unload


def test_load_on_a_file_only_protocol_fails_clearly(file_rig: Rig) -> None:
    outcome, _ = upload(file_rig, load=True)
    assert not outcome.ok and outcome.error_kind == "not_supported"


# --- faults -----------------------------------------------------------------------------------
def test_refused_connections_are_retried_with_backoff(rig: Rig) -> None:
    rig.controller.faults.refuse_connections = 2
    outcome, delays = upload(rig)
    assert outcome.ok, outcome.error
    assert [a.result for a in outcome.attempts] == ["retrying", "retrying", "ok"]
    assert {a.error_kind for a in outcome.attempts[:2]} == {"unreachable"}
    # exponential: attempt 2 waits about twice attempt 1 (jitter <= 50 %)
    assert 0.25 <= delays[0] <= 0.5 and 0.5 <= delays[1] <= 1.0
    assert_clean(rig, expect_final=True)


def test_nothing_listening_fails_after_all_attempts(rig: Rig, closed_port: int) -> None:
    outcome, delays = upload(rig, connect=rig.connector(port=closed_port))
    assert not outcome.ok and outcome.error_kind == "unreachable"
    assert len(outcome.attempts) == FAST_RETRY.max_attempts
    assert [a.result for a in outcome.attempts][-1] == "failed"
    assert len(delays) == FAST_RETRY.max_attempts - 1
    assert all(later >= earlier * 0.5 for earlier, later in itertools.pairwise(delays))
    assert_clean(rig, expect_final=False)


def test_drop_mid_upload_is_retried_and_leaves_no_partial_file(rig: Rig) -> None:
    rig.controller.faults.drop_mid_upload = 1
    outcome, _ = upload(rig)
    assert outcome.ok, outcome.error
    assert outcome.attempts[0].error_kind in ("connection_lost", "timeout")
    assert_clean(rig, expect_final=True)


def test_upload_dropping_every_time_leaves_nothing(rig: Rig) -> None:
    rig.controller.faults.drop_mid_upload = 100
    outcome, _ = upload(rig)
    assert not outcome.ok
    assert {a.error_kind for a in outcome.attempts} <= {"connection_lost", "timeout"}
    assert_clean(rig, expect_final=False)


def test_corrupted_read_back_is_deleted_and_retried(rig: Rig) -> None:
    rig.controller.faults.corrupt_readback = 1
    outcome, _ = upload(rig)
    assert outcome.ok, outcome.error
    assert [a.error_kind for a in outcome.attempts] == ["corrupted", None]
    assert_clean(rig, expect_final=True)


def test_read_back_always_corrupted_never_leaves_a_final_file(rig: Rig) -> None:
    rig.controller.faults.corrupt_readback = 100
    outcome, _ = upload(rig)
    assert not outcome.ok and outcome.error_kind == "corrupted"
    assert_clean(rig, expect_final=False)


def test_disk_full_fails_at_once(rig: Rig) -> None:
    rig.controller.faults.disk_full = True
    outcome, delays = upload(rig)
    assert not outcome.ok
    assert outcome.error_kind == "no_space" or (
        # RWS: the code for a full disk is UNVERIFIED; the controller's message is kept.
        outcome.error_kind == "rejected" and "space" in (outcome.error or "")
    )
    assert len(outcome.attempts) == 1 and delays == []
    assert_clean(rig, expect_final=False)


def test_auth_failure_fails_at_once_and_hides_the_password(rig: Rig) -> None:
    rig.controller.faults.auth_failure = True
    outcome, delays = upload(rig)
    assert not outcome.ok and outcome.error_kind == "auth_failed"
    assert len(outcome.attempts) == 1 and delays == []
    assert rig.endpoint.password not in repr(outcome)
    assert rig.endpoint.password not in repr(rig.endpoint)
    assert_clean(rig, expect_final=False)


def test_slow_controller_times_out_and_is_retried(rig: Rig) -> None:
    rig.controller.faults.slow_response_s = 0.6
    connect = rig.connector(io_timeout_s=0.3, connect_timeout_s=0.3)
    outcome, _ = upload(rig, connect=connect, policy=FAST_RETRY.__class__(max_attempts=2))
    assert not outcome.ok
    assert outcome.attempts[0].error_kind in ("timeout", "unreachable", "connection_lost")
    assert outcome.attempts[0].result == "retrying"
    rig.controller.faults.slow_response_s = 0.0
    outcome, _ = upload(rig)
    assert outcome.ok, outcome.error
    assert_clean(rig, expect_final=True)


def test_unsafe_names_are_refused_before_anything_is_sent(rig: Rig) -> None:
    for name in ("../JOB42", "JOB 42", "42JOB", "JOB/42", "JOB42;rm", "", "Jöb42", "A" * 40):
        with pytest.raises(UnsafePathError):
            upload_module(rig.connect, rig.target(), name, VALID_MODULE, policy=FAST_RETRY)
    with pytest.raises(UnsafePathError, match="declares MODULE"):
        upload_module(rig.connect, rig.target(), "JOB43", VALID_MODULE, policy=FAST_RETRY)
    assert rig.controller.events == []
    assert not rig.home_subdir.exists()


# --- RWS session handling ---------------------------------------------------------------------
def test_rws_session_limit_answers_busy_and_logout_frees_a_slot(rws_rig: Rig) -> None:
    limit = rws_rig.controller.session_limit
    open_transports = [rws_rig.connect() for _ in range(limit)]
    for transport in open_transports:
        transport.connect()
    from services.robot_gateway.transport import Busy

    with pytest.raises(Busy):
        rws_rig.connect().connect()
    open_transports.pop().close()  # GET /logout
    with rws_rig.connect() as transport:
        assert transport.execution_state() == "stopped"
    for transport in open_transports:
        transport.close()


def test_rws1_uses_digest_then_session_cookies(tmp_path: Path) -> None:
    import httpx

    from tests.services.robot_gateway.conftest import PASSWORD, USERNAME, start_rig

    rig = start_rig("rws1", tmp_path / "c")
    try:
        base = f"http://{rig.endpoint.host}:{rig.endpoint.port}"
        first = httpx.get(f"{base}/rw/rapid/execution?json=1")
        assert first.status_code == 401
        assert first.headers["WWW-Authenticate"].startswith("Digest ")
        with httpx.Client(base_url=base, auth=httpx.DigestAuth(USERNAME, PASSWORD)) as client:
            answer = client.get("/rw/rapid/execution")  # XHTML by default
            assert answer.status_code == 200 and 'class="ctrlexecstate"' in answer.text
            assert {"-http-session-", "ABBCX"} <= set(client.cookies.keys())
            # with the cookie, no new digest exchange: a client without auth gets through
            cookies = dict(client.cookies)
        again = httpx.get(f"{base}/rw/rapid/execution?json=1", cookies=cookies)
        assert again.json()["_embedded"]["_state"][0]["ctrlexecstate"] == "stopped"
        bad = httpx.get(f"{base}/rw/rapid/execution", auth=httpx.DigestAuth(USERNAME, "wrong"))
        assert bad.status_code == 401
    finally:
        rig.server.stop()  # type: ignore[attr-defined]


def test_rws2_pinning_refuses_another_certificate(tmp_path: Path) -> None:
    from dataclasses import replace

    from services.robot_gateway.rws2 import Rws2Transport
    from services.robot_gateway.transport import TlsPolicy
    from tests.services.robot_gateway.conftest import start_rig

    rig = start_rig("rws2", tmp_path / "c")
    try:
        wrong = replace(rig.endpoint, tls=TlsPolicy(fingerprint_sha256="00" * 32))
        with pytest.raises(Rejected, match="not the pinned one"):
            Rws2Transport(wrong).connect()
        verified = replace(rig.endpoint, tls=TlsPolicy(verify=True))
        with pytest.raises(Rejected, match="certificate"):  # self-signed: not a known CA
            Rws2Transport(verified).connect()
        insecure = replace(rig.endpoint, tls=TlsPolicy(verify=False))
        with Rws2Transport(insecure) as transport:
            assert transport.execution_state() == "stopped"
        assert rig.controller.events == []  # nothing was sent to the wrong identity
    finally:
        rig.server.stop()  # type: ignore[attr-defined]


def test_ftps_pin_is_checked_before_the_password_is_sent(tmp_path: Path) -> None:
    from dataclasses import replace

    from services.robot_gateway.ftp import FtpTransport
    from services.robot_gateway.transport import TlsPolicy
    from tests.services.robot_gateway.conftest import start_rig

    rig = start_rig("ftps", tmp_path / "c")
    try:
        wrong = replace(rig.endpoint, tls=TlsPolicy(fingerprint_sha256="11" * 32))
        with pytest.raises(Rejected, match="not the pinned one"):
            FtpTransport(wrong).connect()
        assert rig.controller.events == []  # no USER/PASS went out
        with pytest.raises(Rejected, match="certificate verify failed"):  # self-signed
            FtpTransport(replace(rig.endpoint, tls=TlsPolicy(verify=True))).connect()
        with FtpTransport(rig.endpoint) as transport:
            assert transport.status().reachable
        assert [e[0] for e in rig.controller.events] == ["ftp_login"]
    finally:
        rig.server.stop()  # type: ignore[attr-defined]


def test_typed_errors_carry_transience() -> None:
    assert Unreachable("x").transient and ConnectionLost("x").transient
    assert TimedOut("x").transient
    assert not AuthFailed("x").transient and not Rejected("1", "x").transient
    assert not NoSpace("552", "full").transient
