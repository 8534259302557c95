"""The API on an S3 artifact store (a real S3 API server on loopback): submissions stream into
the bucket under their hashes, artifacts are served from it, a refused upload leaves no object
and no job, and readiness fails while the bucket cannot be used."""

from __future__ import annotations

import hashlib
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from services.common.storage import s3_client
from tests.services.api.test_jobs_api import FIELDS, assert_problem, job_count
from tests.support.api import Api, make_api


@pytest.fixture
def bucket(s3_endpoint: str) -> str:
    name = f"aligner-api-{uuid.uuid4().hex[:8]}"
    s3_client(s3_endpoint).create_bucket(Bucket=name)
    return name


@pytest.fixture
def s3_api(
    postgres_db: str, redis_db: str, tmp_path: Path, s3_endpoint: str, bucket: str
) -> Iterator[Api]:
    yield from make_api(
        postgres_db,
        redis_db,
        tmp_path / "data",
        max_upload_bytes=8_000_000,
        artifact_store=f"s3://{bucket}/factory-1",
        s3_endpoint_url=s3_endpoint,
    )


def objects(endpoint: str, bucket: str) -> list[str]:
    listed = s3_client(endpoint).list_objects_v2(Bucket=bucket)
    return sorted(o["Key"] for o in listed.get("Contents", []))


def test_submissions_land_in_the_bucket_and_are_served_from_it(
    s3_api: Api, s3_endpoint: str, bucket: str
) -> None:
    """A job's inputs, each within one part, are one object under the hash of both (one
    request to store, one to fetch); each is served back as it was sent, under its own hash."""
    model = b"ply\n" + bytes(range(256)) * 24_000  # ~6 MB, streamed in many pieces
    curve = b"1.0,2.0,3.0\n4.0,5.0,6.0\n"
    response = s3_api.client.post(
        "/api/v1/jobs",
        data=FIELDS,
        files={"model": ("m.ply", model, "application/octet-stream"), "curve": ("c.csv", curve)},
        headers=s3_api.mes,
    )
    assert response.status_code == 202, response.text
    job = response.json()
    assert (job["model_sha256"], job["curve_sha256"]) == (
        hashlib.sha256(model).hexdigest(),
        hashlib.sha256(curve).hexdigest(),
    )
    both = hashlib.sha256(model + curve).hexdigest()
    assert objects(s3_endpoint, bucket) == [f"factory-1/{both[:2]}/{both[2:4]}/{both}"]
    assert s3_client(s3_endpoint).list_multipart_uploads(Bucket=bucket).get("Uploads", []) == []
    for name, sent in (("input_model.ply", model), ("input_curve.csv", curve)):
        got = s3_api.client.get(f"/api/v1/jobs/{job['id']}/artifacts/{name}", headers=s3_api.mes)
        assert got.status_code == 200 and got.content == sent
        assert got.headers["content-length"] == str(len(sent))


def test_an_oversize_upload_leaves_no_object_and_no_job(
    s3_api: Api, s3_endpoint: str, bucket: str
) -> None:
    too_big = b"ply\n" + b"x" * 8_000_001
    response = s3_api.client.post(
        "/api/v1/jobs",
        data=FIELDS,
        files={"model": ("m.ply", too_big), "curve": ("c.csv", b"1,2,3\n")},
        headers=s3_api.mes,
    )
    assert_problem(response, 413, "limit")
    assert job_count(s3_api) == 0
    assert objects(s3_endpoint, bucket) == []
    assert s3_client(s3_endpoint).list_multipart_uploads(Bucket=bucket).get("Uploads", []) == []


def test_readiness_is_503_while_the_bucket_cannot_be_used(
    postgres_db: str, redis_db: str, tmp_path: Path, s3_endpoint: str
) -> None:
    for api in make_api(
        postgres_db,
        redis_db,
        tmp_path / "data",
        artifact_store="s3://no-such-bucket-here/x",
        s3_endpoint_url=s3_endpoint,
    ):
        assert_problem(api.client.get("/readyz"), 503, "artifact store unusable")
