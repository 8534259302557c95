"""The submission body streamed into the store: exact bytes however the body is split, and every
malformed, oversize, unexpected or abandoned body refused with nothing left behind."""

from __future__ import annotations

import hashlib
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
import uvicorn

from services.api.app import create_app
from tests.services.api.test_jobs_api import FIELDS, assert_problem, job_count
from tests.support.api import Api
from tests.support.processes import free_port, wait_for

BOUNDARY = "test-boundary-7f3a"
CONTENT_TYPE = f"multipart/form-data; boundary={BOUNDARY}"


def part(name: str, value: bytes, filename: str | None = None) -> bytes:
    disposition = f'form-data; name="{name}"' + (f'; filename="{filename}"' if filename else "")
    return f"--{BOUNDARY}\r\nContent-Disposition: {disposition}\r\n\r\n".encode() + value + b"\r\n"


def body(
    model: bytes = b"ply\nmodel bytes",
    curve: bytes = b"0,0,0\n",
    *,
    model_name: str = "m.ply",
    extra: bytes = b"",
    **fields: str,
) -> bytes:
    text = b"".join(part(k, v.encode()) for k, v in {**FIELDS, **fields}.items())
    files = part("model", model, model_name) + part("curve", curve, "c.csv")
    return text + files + extra + f"--{BOUNDARY}--\r\n".encode()


def post(api: Api, content: bytes | Iterator[bytes], **headers: str) -> httpx.Response:
    headers = {**api.mes, "content-type": CONTENT_TYPE, **headers}
    return api.client.post("/api/v1/jobs", content=content, headers=headers)


def stored_files(api: Api) -> list[Path]:
    """Every file under the artifact store, staged ones (.incoming) included."""
    return sorted(p for p in api.settings.artifacts_path.rglob("*") if p.is_file())


def test_the_stored_model_is_the_sent_bytes_however_the_body_is_split(api: Api) -> None:
    model = bytes(range(256)) * 230 + f"\r\n--{BOUNDARY[:-2]}".encode()  # a near-boundary tail
    sent = body(model)
    # 7-byte pieces: every boundary and header straddles two reads of the server.
    response = post(api, (sent[i : i + 7] for i in range(0, len(sent), 7)))
    assert response.status_code == 202, response.text
    job = response.json()
    assert job["model_sha256"] == hashlib.sha256(model).hexdigest()
    assert job["curve_sha256"] == hashlib.sha256(b"0,0,0\n").hexdigest()
    got = api.client.get(f"/api/v1/jobs/{job['id']}/artifacts/input_model.ply", headers=api.mes)
    assert got.content == model
    assert not list((api.settings.artifacts_path / ".incoming").iterdir())


def test_a_body_that_is_not_multipart_is_415(api: Api) -> None:
    response = api.client.post("/api/v1/jobs", json=FIELDS, headers=api.mes)
    assert_problem(response, 415, "must be multipart/form-data")
    assert job_count(api) == 0


def test_a_truncated_body_is_400_and_leaves_nothing(api: Api) -> None:
    sent = body(b"x" * 50_000)
    response = post(api, sent[: len(sent) // 2])
    assert_problem(response, 400, "ended before the closing multipart boundary")
    assert job_count(api) == 0 and stored_files(api) == []


def test_a_malformed_body_is_400(api: Api) -> None:
    response = post(api, f"--{BOUNDARY}\r\nno headers here at all".encode() + b"\x00" * 50)
    assert response.status_code == 400, response.text
    assert job_count(api) == 0 and stored_files(api) == []


@pytest.mark.parametrize(
    ("extra", "detail"),
    [
        (part("photo", b"jpeg", "x.jpg"), "unexpected file field 'photo'"),
        (part("model", b"again", "m2.ply"), "model file given twice"),
    ],
)
def test_unexpected_or_repeated_files_are_422_and_leave_nothing(
    api: Api, extra: bytes, detail: str
) -> None:
    assert_problem(post(api, body(extra=extra)), 422, detail)
    assert job_count(api) == 0 and stored_files(api) == []


def test_a_wrong_file_type_is_refused_before_its_bytes_are_read(api: Api) -> None:
    assert_problem(post(api, body(model_name="scan.docx")), 415, "model file 'scan.docx'")
    assert stored_files(api) == []


def test_an_oversize_file_without_content_length_stops_at_the_limit(api: Api) -> None:
    # A chunked body: no Content-Length to refuse it up front, the writer stops it.
    sent = body(b"0" * (api.settings.max_upload_bytes + 1))
    response = post(api, (sent[i : i + 8192] for i in range(0, len(sent), 8192)))
    assert_problem(response, 413, "model file is larger than the limit of 64000 bytes")
    assert job_count(api) == 0 and stored_files(api) == []


def test_field_errors_and_missing_files_are_named_in_one_422(api: Api) -> None:
    only_text = b"".join(part(k, v.encode()) for k, v in {**FIELDS, "stage": "x"}.items())
    response = post(api, only_text + f"--{BOUNDARY}--\r\n".encode())
    assert_problem(response, 422, "stage:")
    detail = response.json()["detail"]
    assert "model: field required" in detail and "curve: field required" in detail
    assert job_count(api) == 0


def test_a_client_that_goes_away_mid_upload_leaves_nothing(api: Api) -> None:
    # A real server and a raw socket: the client sends half of the body, then disconnects.
    port = free_port()
    server = uvicorn.Server(
        uvicorn.Config(create_app(api.settings), host="127.0.0.1", port=port, log_level="error")
    )
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    wait_for(lambda: server.started, 20, "uvicorn")
    try:
        sent = body(b"y" * 40_000)
        key = api.mes["Authorization"]
        head = (
            f"POST /api/v1/jobs HTTP/1.1\r\nHost: 127.0.0.1\r\nAuthorization: {key}\r\n"
            f"Content-Type: {CONTENT_TYPE}\r\nContent-Length: {len(sent)}\r\n\r\n"
        ).encode()
        with socket.create_connection(("127.0.0.1", port)) as sock:
            sock.sendall(head + sent[: len(sent) // 2])
            deadline = time.monotonic() + 10
            while not list(api.settings.artifacts_path.rglob(".tmp-*")):
                assert time.monotonic() < deadline, "the upload never started"
                time.sleep(0.02)
        wait_for(lambda: stored_files(api) == [], 10, "the staged upload to be discarded")
        assert job_count(api) == 0
    finally:
        server.should_exit = True
        thread.join(timeout=10)
