"""Worker deaths do not wedge `aligner serve`: jobs run while the compute worker's pool and
main processes are SIGKILLed again and again, on the embedded service and on PostgreSQL +
Redis. Every job ends once, done or failed at the attempt cap with that reason; none is left
queued or running, and /readyz is 200 again afterwards. The long run is ``bench/chaos.py``."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.support.chaos import check_report, run_chaos, running_service
from tests.support.processes import write_case

MAX_ATTEMPTS = 3


@pytest.fixture(scope="module")
def case(dental_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    return write_case(dental_dir / "iosseg_003_upper.ply", tmp_path_factory.mktemp("case"), seed=3)


@pytest.mark.parametrize("backend", ["embedded", "postgres+redis"])
def test_repeated_sigkills_of_pool_and_main_worker_processes_leave_no_job_stuck(
    backend: str, case: tuple[Path, Path], tmp_path: Path, request: pytest.FixtureRequest
) -> None:
    env = {}
    if backend != "embedded":
        env["ALIGNER_DATABASE_URL"] = request.getfixturevalue("postgres_db")
        env["ALIGNER_BROKER_URL"] = request.getfixturevalue("redis_db")
        # Redis gives a killed worker's reserved messages back only after its visibility
        # timeout (the hard time limit + 5 min): the sweep re-sends those queued jobs sooner.
        # Embedded, the supervisor hands them out again at once.
        env["ALIGNER_REQUEUE_AFTER_S"] = "10"
    with running_service(tmp_path, max_attempts=MAX_ATTEMPTS, **env) as service:
        # Short (bench/chaos.py: 40 jobs, 30 kills); fewer than 6 jobs and 6 kills saved next
        # to nothing here, the service's start, stop and lease waits are most of the time.
        report = run_chaos(service, *case, jobs=6, kills=6, every_s=1.0, main_every=3, settle_s=150)
        problems = check_report(report, max_attempts=MAX_ATTEMPTS)
        assert problems == [], f"{problems}\nkills: {report.kills}\n{service.log(tail=6000)}"
        assert len(report.kills) == 6 and {k[1] for k in report.kills} == {"pool", "main"}
        # the kills landed on work in progress, which was taken over (else nothing was tested)
        assert report.hit(), f"no job was hit: kills {report.kills}, {report.redelivered}"
        assert "exited with signal 9" in service.log_path.read_text()  # the restart is logged
        assert service.ready() == 200
