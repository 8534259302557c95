"""The submission body streamed into the store: exact bytes however the body is split, and every
malformed, oversize, unexpected or abandoned body refused with nothing left behind: too many
points, a field given twice, a charset other than UTF-8, a file name with control characters."""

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
from tests.conftest import scan_paths
from tests.services.api.test_jobs_api import FIELDS, assert_problem, job_count
from tests.support.api import Api, make_api
from tests.support.processes import free_port, wait_for

BOUNDARY = "test-boundary-7f3a"
CONTENT_TYPE = f"multipart/form-data; boundary={BOUNDARY}"


def part(
    name: str, value: bytes, filename: str | None = None, content_type: str | None = None
) -> bytes:
    disposition = f'form-data; name="{name}"' + (f'; filename="{filename}"' if filename else "")
    head = f"--{BOUNDARY}\r\nContent-Disposition: {disposition}\r\n"
    if content_type is not None:
        head += f"Content-Type: {content_type}\r\n"
    return (head + "\r\n").encode() + value + b"\r\n"


def body(
    model: bytes = b"ply\nmodel bytes",
    curve: bytes = b"0,0,0\n",
    *,
    model_name: str = "m.ply",
    curve_name: str = "c.csv",
    extra: bytes = b"",
    **fields: str,
) -> bytes:
    text = b"".join(part(k, v.encode()) for k, v in {**FIELDS, **fields}.items())
    files = part("model", model, model_name) + part("curve", curve, curve_name)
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


# --- point limits ------------------------------------------------------------------------------


@pytest.fixture
def limited(postgres_db: str, redis_db: str, tmp_path: Path) -> Iterator[Api]:
    """The API with point limits just below or at the test inputs' sizes."""
    yield from make_api(
        postgres_db, redis_db, tmp_path / "data", max_curve_points=100, max_model_points=8000
    )


def csv_curve(n: int, newline: str = "\n") -> bytes:
    return ("x,y,z" + newline + "".join(f"{i}.5,{i % 7},1{newline}" for i in range(n))).encode()


@pytest.mark.parametrize(("piece", "newline"), [(7, "\r\n"), (1 << 20, "\n")])
def test_a_curve_over_the_point_limit_is_422_naming_its_count_and_the_limit(
    limited: Api, piece: int, newline: str
) -> None:
    sent = body(curve=csv_curve(101, newline))
    response = post(limited, (sent[i : i + piece] for i in range(0, len(sent), piece)))
    assert_problem(response, 422, "curve file c.csv: 101 curve points, over the limit of 100")
    assert response.json()["errors"] == [
        {
            "field": "curve",
            "message": "c.csv: 101 curve points, over the limit of 100",
            "type": "too_many_points",
        }
    ]
    assert job_count(limited) == 0 and stored_files(limited) == []
    assert post(limited, body(curve=csv_curve(100, newline))).status_code == 202


def test_a_real_scan_over_the_model_point_limit_is_422(limited: Api) -> None:
    scan = scan_paths()[0]  # 8186 vertices, declared in its binary PLY header
    response = post(limited, body(model=scan.read_bytes(), model_name=scan.name))
    assert_problem(
        response, 422, f"model file {scan.name}: 8186 model points, over the limit of 8000"
    )
    assert job_count(limited) == 0 and stored_files(limited) == []


# --- strict forms --------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("extra", "detail"),
    [
        (part("stage", b"3"), "stage given twice"),
        (part("order_id", b""), "order_id given twice"),  # even an empty second value
        (part("curve", b"1,2,3"), "curve must be sent as a file"),
    ],
)
def test_a_text_field_given_twice_is_422_naming_it(api: Api, extra: bytes, detail: str) -> None:
    assert_problem(post(api, body(extra=extra)), 422, detail)
    assert job_count(api) == 0 and stored_files(api) == []


@pytest.mark.parametrize("charset", ["utf-7", "UTF-16", "latin-1", "x-no-such-charset"])
def test_a_charset_other_than_utf8_is_415_naming_it(api: Api, charset: str) -> None:
    response = post(api, body(), **{"content-type": f"{CONTENT_TYPE}; charset={charset}"})
    assert_problem(response, 415, f"the body: charset {charset!r} is not supported")
    # The same on a text part ("+ADw-" is "<" in UTF-7).
    utf7 = part("order_id", b"+ADw-ORD", content_type=f"text/plain; charset={charset}")
    text = b"".join(part(k, v.encode()) for k, v in FIELDS.items() if k != "order_id")
    sent = utf7 + text + part("model", b"ply\n", "m.ply") + part("curve", b"0,0,0\n", "c.csv")
    response = post(api, sent + f"--{BOUNDARY}--\r\n".encode())
    assert_problem(response, 415, f"field order_id: charset {charset!r} is not supported")
    assert job_count(api) == 0 and stored_files(api) == []


@pytest.mark.parametrize("charset", ["utf-8", "UTF8", "us-ascii"])
def test_utf8_and_ascii_are_accepted(api: Api, charset: str) -> None:
    response = post(
        api,
        body(order_id=f"ORD-{charset}"),
        **{"content-type": f"{CONTENT_TYPE}; charset={charset}"},
    )
    assert response.status_code == 202, response.text


@pytest.mark.parametrize(
    ("filename", "detail"),
    [
        ("scan\x00.ply", "model file name holds the control character U+0000"),
        ("scan\x1b[31m.ply", "model file name holds the control character U+001B"),
        ("scan\u202eylp.ply", "model file name holds the invisible formatting character U+202E"),
        ("a" * 252 + ".ply", "model file name is longer than 255 characters"),
        ("C:\\scans\\", "model file has no name"),
    ],
)
def test_file_names_with_control_characters_are_422(api: Api, filename: str, detail: str) -> None:
    assert_problem(post(api, body(model_name=filename)), 422, detail)
    assert job_count(api) == 0 and stored_files(api) == []


@pytest.mark.parametrize(
    ("sent", "kept"),
    [
        ("C:\\scans\\upper.ply", "upper.ply"),  # a browser that sends the whole path
        ("../../etc/upper.ply", "upper.ply"),
        ("<img src=x onerror=alert(1)>.ply", "<img src=x onerror=alert(1)>.ply"),
    ],
)
def test_a_file_name_keeps_its_last_component_as_sent(api: Api, sent: str, kept: str) -> None:
    response = post(api, body(model_name=sent, order_id=f"ORD-{len(sent)}"))
    assert response.status_code == 202, response.text
    assert response.json()["model_filename"] == kept
