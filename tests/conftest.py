"""Fixtures shared by the whole suite: the team's real scans and the real local servers.

When the variable ``CI`` is set, a missing scan folder, PostgreSQL or Redis fails the run;
elsewhere the tests that need them skip with a message saying what is missing.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.support.processes import port_open

# The shared fixtures (databases, store, recording dispatch, Redis isolation) as a plugin.
pytest_plugins = ["tests.support.fixtures"]
# One OpenMP thread, as `aligner` and the image run the engine (before pykdtree loads it).
os.environ.setdefault("OMP_NUM_THREADS", "1")

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DIR = Path(os.environ.get("ALIGNER_SHARED_DIR", REPO_ROOT.parent / "shared"))
DENTAL_DIR = SHARED_DIR / "data" / "dental"

POSTGRES_URL = os.environ.get(
    "ALIGNER_TEST_POSTGRES_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test"
)
REDIS_URL = os.environ.get("ALIGNER_TEST_REDIS_URL", "redis://127.0.0.1:6379/0")


def missing(what: str) -> None:
    """Fail under CI, skip elsewhere: a silently skipped check would hide a broken set-up."""
    if os.environ.get("CI"):
        pytest.fail(f"{what} (required when CI is set)", pytrace=False)
    pytest.skip(what)


def scan_paths() -> list[Path]:
    """The 8 real scans, sorted by name (empty when ../shared is not there)."""
    return sorted(DENTAL_DIR.glob("iosseg_*_*.ply"))


@pytest.fixture(scope="session")
def dental_dir() -> Path:
    if len(scan_paths()) != 8:
        missing(f"the 8 real scans are not in {DENTAL_DIR}")
    return DENTAL_DIR


@pytest.fixture(scope="session")
def vendored_static() -> Path:
    """three.js and Swagger UI from the npm registry into services/api/static/vendor (no-op
    when done)."""
    vendor = REPO_ROOT / "services" / "api" / "static" / "vendor"
    if shutil.which("npm") is None and not vendor.exists():
        missing("npm is not installed (needed to vendor the browser libraries)")
    subprocess.run([str(REPO_ROOT / "scripts" / "vendor_static.sh")], check=True)
    return vendor


@pytest.fixture(scope="session")
def postgres_url() -> str:
    if not port_open("127.0.0.1", 5432):
        missing("PostgreSQL is not reachable on 127.0.0.1:5432")
    return POSTGRES_URL


@pytest.fixture(scope="session")
def redis_url() -> str:
    if not port_open("127.0.0.1", 6379):
        missing("Redis is not reachable on 127.0.0.1:6379")
    return REDIS_URL


@pytest.fixture(scope="session")
def s3_endpoint(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A real S3 API server process on loopback (moto's S3 service), spoken to over HTTP by
    the same boto3 code as production. Credentials go through the standard AWS variables, as
    in production (moto accepts any)."""
    import importlib.util

    from tests.support import s3_server

    for module in ("moto", "cheroot"):
        if importlib.util.find_spec(module) is None:
            missing(f"{module} is not installed (the dev dependencies include it)")
    for name, value in S3_TEST_ENV.items():
        os.environ.setdefault(name, value)
    with s3_server.running(tmp_path_factory.mktemp("s3") / "s3-server.log") as (endpoint, _):
        yield endpoint


# What a test process and the service processes it starts need to reach the S3 test server.
S3_TEST_ENV = {
    "AWS_ACCESS_KEY_ID": "aligner-test",
    "AWS_SECRET_ACCESS_KEY": "aligner-test-secret",
    "AWS_DEFAULT_REGION": "us-east-1",
}
