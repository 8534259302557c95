"""PostgreSQL stops: /readyz answers 503, submissions fail cleanly (503 problem, nothing
written), and everything works again once it is back. Runs a private PostgreSQL cluster of
its own (initdb in a temp dir, another port) so the shared server is never stopped."""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest
from sqlalchemy import func, select

from services.common.db import make_engine, make_session_factory, upgrade_to_head
from services.common.models import Artifact, Job
from tests.conftest import missing
from tests.services.api.test_jobs_api import FIELDS, assert_problem, files
from tests.services.api.test_keys_cells_health_api import workers_beat
from tests.support.api import make_api
from tests.support.processes import free_port

PG_BIN = sorted(Path("/usr/lib/postgresql").glob("*/bin"))


class PrivatePostgres:
    def __init__(self) -> None:
        self.dir = Path(tempfile.mkdtemp(prefix="aligner-pg-"))
        self.data = self.dir / "data"
        self.port = free_port()
        self.bin = PG_BIN[-1]
        shutil.chown(self.dir, "postgres")

    def _as_postgres(self, *argv: str) -> None:
        cmd = ["runuser", "-u", "postgres", "--", *argv] if os.geteuid() == 0 else list(argv)
        subprocess.run(cmd, check=True, capture_output=True, timeout=120)

    def init(self) -> None:
        self._as_postgres(
            str(self.bin / "initdb"), "-D", str(self.data), "-A", "trust", "-U", "postgres",
            "--no-sync",
        )  # fmt: skip

    def start(self) -> None:
        opts = f"-p {self.port} -k {self.dir} -c listen_addresses=127.0.0.1 -c fsync=off"
        self._as_postgres(
            str(self.bin / "pg_ctl"), "-D", str(self.data), "-o", opts,
            "-l", str(self.dir / "server.log"), "-w", "start",
        )  # fmt: skip

    def stop(self) -> None:
        self._as_postgres(
            str(self.bin / "pg_ctl"), "-D", str(self.data), "-m", "fast", "-w", "stop"
        )

    @property
    def url(self) -> str:
        return f"postgresql+psycopg://postgres@127.0.0.1:{self.port}/postgres"


@pytest.fixture
def private_postgres() -> Iterator[PrivatePostgres]:
    if not PG_BIN or shutil.which("runuser") is None:
        missing("PostgreSQL server binaries (initdb, pg_ctl) are not installed")
    pg = PrivatePostgres()
    try:
        pg.init()
        pg.start()
        yield pg
    finally:
        with contextlib.suppress(subprocess.CalledProcessError):  # already stopped
            pg.stop()
        shutil.rmtree(pg.dir, ignore_errors=True)


def rows(url: str) -> tuple[int, int]:
    engine = make_engine(url)
    with make_session_factory(engine)() as session:
        counted = (
            int(session.scalar(select(func.count()).select_from(Job)) or 0),
            int(session.scalar(select(func.count()).select_from(Artifact)) or 0),
        )
    engine.dispose()
    return counted


def test_database_outage_gives_503_and_no_half_written_job(
    private_postgres: PrivatePostgres, redis_db: str, tmp_path: Path
) -> None:
    upgrade_to_head(private_postgres.url)
    for api in make_api(private_postgres.url, redis_db, tmp_path / "data"):
        workers_beat(private_postgres.url, ("compute@t", ["compute"]), ("gw@t", ["upload"]))
        assert api.client.get("/readyz").status_code == 200
        private_postgres.stop()
        try:
            assert_problem(api.client.get("/readyz"), 503, "database unreachable")
            submitted = api.client.post("/api/v1/jobs", data=FIELDS, files=files(), headers=api.mes)
            assert_problem(submitted, 503, "nothing was stored")
            assert submitted.headers["retry-after"] == "5"
            assert api.client.get("/healthz").status_code == 200  # the process itself is up
        finally:
            private_postgres.start()
        assert rows(private_postgres.url) == (0, 0)
        workers_beat(private_postgres.url, ("compute@t", ["compute"]), ("gw@t", ["upload"]))
        assert api.client.get("/readyz").status_code == 200
        again = api.client.post("/api/v1/jobs", data=FIELDS, files=files(), headers=api.mes)
        assert again.status_code == 202, again.text
        assert rows(private_postgres.url) == (1, 2)
